#!/usr/bin/env python3
"""Times the official CSTR PyTorch forward pass (random weights, eval mode) on the CPU.

Usage: time_official.py OFFICIAL_CHECKOUT [--height 375] [--width 1242] [--threads 2] [--runs 3]

OFFICIAL_CHECKOUT is a checkout of github.com/guoweiyu/Context-Enhanced-Stereo-Transformer; nothing
of it is in this repository. Prints one line per run, in seconds, for side-by-side comparison with
`cargo run --release -p cstr-core --example time_forward`.
"""

import argparse
import sys
import time
import types


def main():
    p = argparse.ArgumentParser()
    p.add_argument("checkout")
    p.add_argument("--height", type=int, default=375)
    p.add_argument("--width", type=int, default=1242)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--layers", type=int, default=6)
    a = p.parse_args()

    import torch

    torch.set_num_threads(a.threads)
    sys.path.insert(0, a.checkout)
    # The official regression head imports pyplot for debugging plots it never draws here.
    if "matplotlib" not in sys.modules:
        try:
            import matplotlib.pyplot  # noqa: F401
        except ImportError:
            plotting = types.ModuleType("matplotlib")
            plotting.pyplot = types.ModuleType("matplotlib.pyplot")
            sys.modules.update({"matplotlib": plotting, "matplotlib.pyplot": plotting.pyplot})
    from module.cstr import CSTR
    from utilities.misc import NestedTensor

    # The official defaults (main.py's argument parser).
    args = types.SimpleNamespace(
        channel_dim=128, position_encoding="sine1d_rel", num_attn_layers=a.layers, nheads=4,
        regression_head="ot", context_adjustment_layer="cal", cal_num_blocks=8, cal_feat_dim=16,
        cal_expansion_ratio=4, downsample=3, device="cpu",
    )
    torch.manual_seed(0)
    model = CSTR(args).eval()
    left = torch.randn(1, 3, a.height, a.width)
    right = torch.randn(1, 3, a.height, a.width)
    with torch.inference_mode():
        for run in range(a.runs):
            start = time.perf_counter()
            model(NestedTensor(left, right))
            print(f"official forward {a.height}x{a.width}, {a.threads} threads, run {run}: "
                  f"{time.perf_counter() - start:.2f} s", flush=True)


if __name__ == "__main__":
    main()
