#!/usr/bin/env python3
"""Writes the fuzz targets' seed inputs (fuzz/seeds/<target>/) and the weights dictionary
(fuzz/dicts/weights.dict) from the committed fixtures, with the standard library only:
`python3 fuzz/make_seeds.py`. Every seed is small (at most 2 KiB): libFuzzer mutates small
inputs fastest, and the committed corpus stays reviewable."""

import json
import shutil
import struct
import zlib
from pathlib import Path

FUZZ = Path(__file__).resolve().parent
FIXTURES = FUZZ.parent / "crates/cstr-core/tests/fixtures"


def write(target, name, data):
    assert len(data) <= 2048, f"{target}/{name}: {len(data)} bytes, over the 2 KiB seed budget"
    folder = FUZZ / "seeds" / target
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(data)


def png(width, height, depth, colour, rows):
    """A PNG of `rows` (bytes per row, unfiltered); colour 0 = gray, 2 = RGB."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    raw = b"".join(b"\x00" + row for row in rows)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def gray16(width, values):
    rows = [values[i : i + width] for i in range(0, len(values), width)]
    return png(width, len(rows), 16, 0, [struct.pack(f">{width}H", *row) for row in rows])


def gray8(width, values):
    rows = [bytes(values[i : i + width]) for i in range(0, len(values), width)]
    return png(width, len(rows), 8, 0, rows)


def jpeg_gray_8x8():
    """A baseline JPEG of one 8x8 gray block (every coefficient 0: mid-gray), with one-symbol
    Huffman tables: DC category 0 and AC end-of-block, each coded `00`."""

    def segment(marker, body):
        return b"\xff" + bytes([marker]) + struct.pack(">H", len(body) + 2) + body

    dqt = b"\x00" + bytes([1] * 64)
    sof = struct.pack(">BHHB", 8, 8, 8, 1) + b"\x01\x11\x00"
    counts = bytes([0, 1] + [0] * 14)
    dht = b"\x00" + counts + b"\x00" + b"\x10" + counts + b"\x00"
    sos = b"\x01\x01\x00\x00\x3f\x00"
    return (
        b"\xff\xd8"
        + segment(0xE0, b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00")
        + segment(0xDB, dqt)
        + segment(0xC0, sof)
        + segment(0xC4, dht)
        + segment(0xDA, sos)
        + b"\x0f"
        + b"\xff\xd9"
    )


def pfm(header, values, fmt):
    return header + struct.pack(fmt[0] + fmt[1] * len(values), *values)


def npy(descr, shape, values, fmt):
    header = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}"
    padded = header + " " * ((-(10 + len(header) + 1)) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(padded)) + padded.encode() + struct.pack(fmt[0] + fmt[1] * len(values), *values)


def safetensors(tensors, metadata=None):
    """`tensors`: (name, dtype, shape, bytes)."""
    header, offset = {}, 0
    for name, dtype, shape, data in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(data)]}
        offset += len(data)
    if metadata:
        header["__metadata__"] = metadata
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + b"".join(t[3] for t in tensors)


def weights():
    f32 = lambda n: struct.pack(f"<{n}f", *(v * 0.5 for v in range(n)))
    f16 = lambda n: struct.pack(f"<{n}e", *range(n))
    bf16 = lambda n: b"".join(struct.pack("<f", v)[2:] for v in range(n))
    i64 = struct.pack("<q", 7)

    def batch_norm(dtype, data):
        names = ["weight", "bias", "running_mean", "running_var"]
        return [(f"backbone.in_conv.1.{n}", dtype, [16], data) for n in names] + [
            ("backbone.in_conv.1.num_batches_tracked", "I64", [], i64)
        ]

    marker = {"cstr_rs.random_weights": "fuzz seed"}
    write("weights", "batch_norm_f32.safetensors", safetensors(batch_norm("F32", f32(16)), marker))
    write("weights", "batch_norm_f16.safetensors", safetensors(batch_norm("F16", f16(16))))
    write("weights", "batch_norm_bf16.safetensors", safetensors(batch_norm("BF16", bf16(16))))
    layers = [
        ("transformer.self_attn_layers.0.norm1.weight", "F32", [2], f32(2)),
        ("transformer.self_attn_layers.1.norm1.bias", "F64", [1, 2], bytes(16)),
        ("transformer.norm.weight", "F32", [2], f32(2)),
        ("phi", "F32", [], f32(1)),
    ]
    write("weights", "layers.safetensors", safetensors(layers))

    # The dictionary: header keys, dtypes, then the fixture's official names (layers folded to 0).
    data = (FIXTURES / "syn-136x212-L2/weights.safetensors").read_bytes()
    (length,) = struct.unpack("<Q", data[:8])
    names = set()
    for name in json.loads(data[8 : 8 + length]):
        if name == "__metadata__":
            continue
        prefix = "transformer.self_attn_layers."
        if name.startswith(prefix):
            name = prefix + "0." + name[len(prefix) :].split(".", 1)[1]
        names.add(name)
    lines = ["# Safetensors header keys and dtypes, then CSTR's official tensor names."]
    lines += [f'"{t}"' for t in ["dtype", "shape", "data_offsets", "__metadata__", "cstr_rs.random_weights"]]
    lines += [f'"\\"{d}\\""' for d in ["F16", "BF16", "F32", "F64", "I64", "I32", "U8", "BOOL", "F8_E4M3"]]
    lines += [f'"{n}"' for n in sorted(names)]
    (FUZZ / "dicts/weights.dict").write_text("\n".join(lines) + "\n")


def images():
    rgb = [bytes((v * 5) % 256 for v in range(y * 24, y * 24 + 24)) for y in range(6)]
    # The image target's first byte picks the file name's extension (0: .png, 1: .jpg, 2: none).
    write("image", "rgb8.png", b"\x00" + png(8, 6, 8, 2, rgb))
    write("image", "gray8.png", b"\x02" + gray8(4, [v * 20 for v in range(12)]))
    write("image", "gray16.png", b"\x00" + gray16(3, [0, 256, 512, 1000, 30000, 65535]))
    write("image", "gray.jpg", b"\x01" + jpeg_gray_8x8())
    codes = [0, 384, 576, 25600, 0, 768, 1920, 2048, 2304, 2560, 2816, 3072]
    write("kitti_disparity", "disp_occ.png", gray16(4, codes))
    write("kitti_disparity", "gray8.png", gray8(2, [1, 2, 3, 4]))
    write("middlebury_mask", "mask0nocc.png", gray8(3, [255, 128, 0, 0, 255, 128]))
    write("middlebury_mask", "gray16.png", gray16(2, [255, 128]))


def texts():
    kitti = (FIXTURES / "kitti_calib_cam_to_cam.txt").read_bytes()
    write("calib", "kitti_calib_cam_to_cam.txt", kitti)
    rows = [l.replace("P_rect_0", "P", 1) for l in kitti.decode().splitlines() if l.startswith("P_rect_0")]
    write("calib", "kitti_object_calib.txt", ("\n".join(rows) + "\n").encode())
    middlebury = (
        "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\ncam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]\n"
        "doffs=32.778\nbaseline=193.001\nwidth=741\nheight=497\nndisp=70\nisint=0\nvmin=7\nvmax=65\n"
        "dyavg=0.23\ndymax=0.379\n"
    )
    write("calib", "middlebury_calib.txt", middlebury.encode())
    pairs = "# left right\na/l.png  b/r.png\n\n/abs/x.png /abs/y.png # comment\nimage_2/000000_10.png\timage_3/000000_10.png\n"
    write("pair_list", "pairs.txt", pairs.encode())
    write("pair_list", "duplicates.txt", b"a/x.png a/y.png\nb/x.png b/y.png\n")


def arrays():
    write("pfm", "gray_le.pfm", pfm(b"Pf\n5 3\n-1.0\n", [v * 0.5 for v in range(15)], "<f"))
    write("pfm", "rgb_be.pfm", pfm(b"PF\n2 2\n1.0\n", [v * 0.25 for v in range(12)], ">f"))
    write("npy", "f4.npy", npy("<f4", "(2, 3)", [1, 2, 3, 4, 5, 6], "<f"))
    write("npy", "f8_be.npy", npy(">f8", "(1, 2)", [1.5, -2.0], ">d"))


def checkpoints():
    for name in ["dtypes.pth", "not_cstr.pth", "malicious.pth.tar"]:
        data = (FIXTURES / "checkpoints" / name).read_bytes()
        write("checkpoint", name, data)


if __name__ == "__main__":
    shutil.rmtree(FUZZ / "seeds", ignore_errors=True)
    weights()
    images()
    texts()
    arrays()
    checkpoints()
