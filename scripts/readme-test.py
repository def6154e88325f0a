#!/usr/bin/env python3
"""Runs every command block of README.md as it is written, so that a command that fails as
written fails the suite.

Usage: scripts/readme-test.py   (with the python of a venv that has the wheel installed with
its ray extra: scripts/python-test.sh runs it so, after `cargo test
--release` has built target/release/cstr-cli and the README examples)

- ```sh / ```bash blocks run in bash (`set -euo pipefail`) from the repository root, with the
  venv's bin/ first on PATH (so `pip`, `maturin`, `ray` are the venv's); the files they name
  after --disparity, --occlusion, --color, --depth, --ply, --json, --output-dir must exist after.
- ```python blocks run with this interpreter from the repository root.
- ```rust blocks must appear verbatim (between `// README begin` and `// README end`) in one
  of crates/cstr-core/examples/readme_*.rs, whose binaries (built by `cargo test --release`)
  are then run.
- Any other block fails the test.

A block that needs what users bring (the official checkpoint, KITTI, a second machine) is
marked by an HTML comment on the line right before it, of `;`-separated clauses:
    <!-- readme-test: stand-ins NAME=VALUE ... (why) ; not-run "LINE PREFIX" (why) ; run-by-ci "LINE" -->
- stand-ins: NAME is replaced by VALUE in the block before it runs. VALUE is @weights (the
  committed fixture's weights), @checkpoint (a training checkpoint of the fixture's tensors,
  written without torch), @kitti (a KITTI `training` folder of the fixture pair with ground
  truth), @scratch/PATH (a fresh scratch path, which must exist and be non-empty afterwards) or
  a literal.
- not-run: the lines starting with PREFIX are left out (there must be one; a reason is needed).
- run-by-ci: the line is left out because CI runs it: it must be a line of .ci/run.
Files the blocks write into the repository root are removed afterwards.
"""

import json
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "crates/cstr-core/tests/fixtures/syn-136x212-L2"
EXAMPLES = REPO / "crates/cstr-core/examples"
DIRECTIVE = re.compile(r"<!--\s*readme-test:(.*?)-->\s*$")
OUTPUT_OPTIONS = re.compile(r"--(?:disparity|occlusion|color|depth|ply|json|output-dir)\s+(\S+)")


class ReadmeError(Exception):
    pass


class Block:
    def __init__(self, lang, text, line, directive):
        self.lang, self.text, self.line, self.directive = lang, text, line, directive

    def __str__(self):
        return f"README.md:{self.line} ({self.lang or 'no language'})"


def parse_blocks(readme):
    """The fenced blocks, each with the directive of the line right before it (or None)."""
    lines = readme.split("\n")
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].startswith("```"):
            lang, start, body = lines[i][3:].strip(), i, []
            i += 1
            while i < len(lines) and not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
            if i == len(lines):
                raise ReadmeError(f"README.md:{start + 1}: unclosed block")
            match = DIRECTIVE.match(lines[start - 1].strip()) if start > 0 else None
            blocks.append(Block(lang, "\n".join(body) + "\n", start + 1, match.group(1) if match else None))
        elif "readme-test:" in lines[i] and not (i + 1 < len(lines) and lines[i + 1].startswith("```")):
            raise ReadmeError(f"README.md:{i + 1}: a readme-test comment must be right before its block")
        i += 1
    return blocks


def parse_directive(text):
    """{'stand-ins': {name: value}, 'not-run': [prefix], 'run-by-ci': [line]}."""
    parsed = {"stand-ins": {}, "not-run": [], "run-by-ci": []}
    for clause in filter(None, (c.strip() for c in (text or "").split(";"))):
        kind, _, rest = clause.partition(" ")
        if kind == "stand-ins":
            pairs = re.sub(r"\(.*\)", "", rest).split()
            for pair in pairs:
                name, eq, value = pair.partition("=")
                if not eq or not name or not value:
                    raise ReadmeError(f"stand-ins: `{pair}` is not NAME=VALUE")
                parsed["stand-ins"][name] = value
        elif kind in ("not-run", "run-by-ci"):
            match = re.fullmatch(r'"([^"]+)"\s*(\((.+)\))?', rest.strip())
            if not match:
                raise ReadmeError(f'{kind}: expected "LINE" (reason), got `{rest}`')
            if kind == "not-run" and not match.group(3):
                raise ReadmeError(f'not-run "{match.group(1)}": give the reason in parentheses')
            parsed[kind].append(match.group(1))
        else:
            raise ReadmeError(f"unknown readme-test clause `{kind}`")
    return parsed


class StandIns:
    """The fixture-based stand-ins, made on first use in one scratch folder."""

    def __init__(self, scratch):
        self.scratch, self.made = scratch, {}

    def resolve(self, value):
        if not value.startswith("@"):
            return value
        if value.startswith("@scratch/"):
            path = self.scratch / "outputs" / value[len("@scratch/") :]
            shutil.rmtree(path, ignore_errors=True)
            return str(path)
        if value not in self.made:
            maker = {"@weights": self.weights, "@checkpoint": self.checkpoint, "@kitti": self.kitti}.get(value)
            if maker is None:
                raise ReadmeError(f"unknown stand-in {value}")
            self.made[value] = str(maker())
        return self.made[value]

    def weights(self):
        return FIXTURE / "weights.safetensors"

    def checkpoint(self):
        """A torch-format training checkpoint ({'state_dict', 'optimizer', 'epoch'}) of the
        fixture's tensors, written by the converter tests' torch-free writer."""
        out = self.scratch / "checkpoint" / "kitti_finetuned.pth.tar"
        out.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-c", CHECKPOINT_WRITER, str(FIXTURE.parent / "checkpoints"),
                        str(FIXTURE / "weights.safetensors"), str(out)], check=True)
        return out

    def kitti(self):
        """KITTI 2015's training layout holding the fixture pair as 000000_10, its ground truth
        the official reference disparity plus 1 px (occ and noc alike)."""
        import numpy as np

        import cstr_rs

        root = self.scratch / "KITTI_2015" / "training"
        for sub, name in (("image_2", "left.png"), ("image_3", "right.png")):
            (root / sub).mkdir(parents=True, exist_ok=True)
            shutil.copy(FIXTURE / name, root / sub / "000000_10.png")
        truth = read_safetensors(FIXTURE / "io.safetensors")["disp_pred_f64"].astype(np.float32) + 1.0
        for sub in ("disp_occ_0", "disp_noc_0"):
            (root / sub).mkdir(parents=True, exist_ok=True)
            cstr_rs.write_kitti_disparity(str(root / sub / "000000_10.png"), truth.reshape(truth.shape[-2:]))
        return root


CHECKPOINT_WRITER = r"""
import collections, json, struct, sys
sys.path.insert(0, sys.argv[1])
import make_checkpoints as mc
data = open(sys.argv[2], "rb").read()
(n,) = struct.unpack("<Q", data[:8])
header = json.loads(data[8 : 8 + n])
header.pop("__metadata__", None)
state, storages = collections.OrderedDict(), []
for key, (name, info) in enumerate(sorted(header.items())):
    start, end = info["data_offsets"]
    kind, letter, size = {"F32": ("FloatStorage", "f", 4), "I64": ("LongStorage", "q", 8)}[info["dtype"]]
    raw = data[8 + n + start : 8 + n + end]
    storage = mc.Storage(str(key), kind, struct.unpack("<%d%s" % (len(raw) // size, letter), raw))
    storages.append(storage)
    state[name] = mc.Tensor(storage, info["shape"])
mc.save(sys.argv[3], {"epoch": 0, "state_dict": state, "optimizer": {"state": {}}}, storages)
"""


def read_safetensors(path):
    import numpy as np

    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    dtypes = {"F32": "<f4", "F64": "<f8", "I64": "<i8"}
    return {
        name: np.frombuffer(data[8 + n + info["data_offsets"][0] : 8 + n + info["data_offsets"][1]],
                            dtypes[info["dtype"]]).reshape(info["shape"])
        for name, info in header.items()
        if name != "__metadata__"
    }


def prepare_shell(block, directive, stand_ins):
    """The block's text with its stand-ins put in and its not-run lines taken out, and the
    scratch outputs it must leave."""
    text, scratch_outputs = block.text, []
    for name, value in sorted(directive["stand-ins"].items(), key=lambda kv: -len(kv[0])):
        if name not in text:
            raise ReadmeError(f"{block}: stand-in `{name}` is not in the block")
        resolved = stand_ins.resolve(value)
        if value.startswith("@scratch/"):
            scratch_outputs.append(Path(resolved))
        text = text.replace(name, resolved)
    ci_lines = (REPO / ".ci/run").read_text().splitlines()
    for line in directive["run-by-ci"]:
        if line not in [l.strip() for l in ci_lines]:
            raise ReadmeError(f"{block}: run-by-ci `{line}` is not a line of .ci/run")
    kept = []
    for line in text.split("\n"):
        stripped = line.strip()
        left_out = [p for p in directive["not-run"] + directive["run-by-ci"] if stripped.startswith(p)]
        if left_out and stripped.endswith("\\"):
            raise ReadmeError(f"{block}: a left-out line cannot continue onto the next: `{stripped}`")
        kept.append("# (left out by the README test) " + line if left_out else line)
    for prefix in directive["not-run"] + directive["run-by-ci"]:
        if not any(l.strip().startswith(prefix) for l in text.split("\n")):
            raise ReadmeError(f"{block}: no line starts with `{prefix}`")
    return "\n".join(kept), scratch_outputs


def expected_outputs(text):
    """Files and folders the block's commands name as outputs (templates excluded)."""
    joined = text.replace("\\\n", " ")
    paths = []
    for line in joined.split("\n"):
        if line.lstrip().startswith("#"):
            continue
        for match in OUTPUT_OPTIONS.finditer(line.split(" #")[0]):
            path = match.group(1).strip("'\"")
            if "{name}" not in path:
                paths.append(path)
    return paths


def run(command, block, env, cwd=REPO):
    print(f"== {block}", flush=True)
    result = subprocess.run(command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    print(result.stdout, end="", flush=True)
    if result.returncode != 0:
        raise ReadmeError(f"{block}: exit status {result.returncode} (output above)")
    return result.stdout


def check_outputs(block, paths, scratch_outputs):
    for path in paths:
        full = REPO / path
        if not full.exists() or (full.is_dir() and not any(full.iterdir())):
            raise ReadmeError(f"{block}: `{path}` was not written")
    for path in scratch_outputs:
        if not path.exists() or (path.is_dir() and not any(path.iterdir())):
            raise ReadmeError(f"{block}: the stand-in output `{path}` was not written")


def rust_block(block):
    """The example that holds the block verbatim; its binary is run."""
    want = [line.strip() for line in block.text.strip().split("\n")]
    for example in sorted(EXAMPLES.glob("readme_*.rs")):
        source = example.read_text()
        if "// README begin" not in source:
            continue
        body = source.split("// README begin", 1)[1].split("// README end", 1)[0]
        if [line.strip() for line in body.strip().split("\n")] == want:
            return example
    raise ReadmeError(f"{block}: no crates/cstr-core/examples/readme_*.rs holds this block verbatim")


def run_all(blocks, env, stand_ins, scratch):
    ran = {"sh": 0, "python": 0, "rust": 0}
    for block in blocks:
        directive = parse_directive(block.directive)
        if block.lang in ("sh", "bash"):
            text, scratch_outputs = prepare_shell(block, directive, stand_ins)
            run(["bash", "-c", "set -euo pipefail\n" + text], block, env)
            check_outputs(block, expected_outputs(text), scratch_outputs)
            ran["sh"] += 1
        elif block.lang == "python":
            text, scratch_outputs = prepare_shell(block, directive, stand_ins)
            script = scratch / f"block_{block.line}.py"
            script.write_text(text)
            run([sys.executable, str(script)], block, env)
            check_outputs(block, [], scratch_outputs)
            ran["python"] += 1
        elif block.lang == "rust":
            if block.directive:
                raise ReadmeError(f"{block}: rust blocks run as written, in their example")
            example = rust_block(block)
            binary = REPO / "target/release/examples" / example.stem
            if not binary.is_file():
                raise ReadmeError(f"{block}: {binary} is not built (cargo test --release builds the examples)")
            run([str(binary)], block, env)
            ran["rust"] += 1
        else:
            raise ReadmeError(f"{block}: a `{block.lang or 'plain'}` block is neither run nor allowed")
    return ran


def main():
    blocks = parse_blocks((REPO / "README.md").read_text())
    if not (REPO / "target/release/cstr-cli").is_file():
        raise ReadmeError("target/release/cstr-cli is not built: run `cargo build --release -p cstr-cli` first")
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    before = set(os.listdir(REPO))
    scratch = Path(tempfile.mkdtemp(prefix="cstr-readme-test-"))
    ray_started = any("ray start" in b.text for b in blocks)
    try:
        ran = run_all(blocks, env, StandIns(scratch), scratch)
    finally:
        if ray_started and shutil.which("ray", path=env["PATH"]):
            subprocess.run(["ray", "stop", "--force"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for name in set(os.listdir(REPO)) - before:
            path = REPO / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        shutil.rmtree(scratch, ignore_errors=True)
    print(f"readme-test: ran {ran['sh']} shell, {ran['python']} Python and {ran['rust']} Rust blocks "
          f"of {len(blocks)}, each as written (stand-ins where marked)")


if __name__ == "__main__":
    try:
        main()
    except ReadmeError as err:
        print(f"readme-test: {err}", file=sys.stderr)
        sys.exit(1)
