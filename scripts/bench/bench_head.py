"""Benchmark the Q-head's hidden layer, the arithmetic of every CEM sample: GMAC/s per number format.

One CEM iteration of the state recipe scores 64 states x (2 x 32 + 2) actions through the head; its
cost is the ``width x width`` dense layer on that many rows. This times that layer alone, no grad,
in float32, as int8 dynamic quantisation (fbgemm / x86: int8 weights, activations quantised per
call), float16 and bfloat16, so a faster number format shows before it is built into the learner.

Usage: .venv/bin/python scripts/bench/bench_head.py [--rows 4224] [--width 256 128] [--repeats 30]

Numbers only, no asserts.
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from torch import nn


def timed_ms(fn, repeats: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=64 * 66, help="scored actions per call (states x samples)")
    p.add_argument("--width", type=int, nargs="+", default=[256, 128])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"rows {args.rows}, torch threads {torch.get_num_threads()}, quantized engine {torch.backends.quantized.engine}"
    )
    print(f"{'width':>5} {'format':<12} {'ms':>8} {'GMAC/s':>7} {'rel. error':>10}")
    for width in args.width:
        layer = nn.Linear(width, width)
        x = torch.randn(args.rows, width)
        macs = args.rows * width * width
        with torch.no_grad():
            ref = layer(x)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.ao.quantization's deprecation notice
                int8 = torch.ao.quantization.quantize_dynamic(
                    nn.Sequential(layer), {nn.Linear}, dtype=torch.qint8
                )
            forms: list[tuple[str, nn.Module, torch.Tensor]] = [
                ("float32", layer, x),
                ("int8 dynamic", int8, x),
            ]
            for dtype in (torch.float16, torch.bfloat16):
                low = nn.Linear(width, width).to(dtype)
                low.load_state_dict({k: v.to(dtype) for k, v in layer.state_dict().items()})
                forms.append((str(dtype).split(".")[1], low, x.to(dtype)))
            for name, module, inp in forms:
                repeats = args.repeats if inp.dtype == torch.float32 else 3  # the slow ones, fewer times
                ms = timed_ms(lambda module=module, inp=inp: module(inp), repeats)
                err = float((module(inp).float() - ref).norm() / ref.norm())
                print(f"{width:>5} {name:<12} {ms:>8.2f} {macs / ms / 1e6:>7.1f} {err:>10.1e}", flush=True)


if __name__ == "__main__":
    main()
