"""Benchmark encoder pretraining: seconds per step of the image recipe's pretraining, per encoder.

Usage: .venv/bin/python scripts/bench/bench_pretrain.py [--encoders mv_dropout mv_qagg sv_shoulder sv_rgbd]
                                                  [--steps 20] [--threads 1] [--precision float32]

The recipe's settings (mv-recipe): 64 px images, deep spatial-softmax towers, embed 256, the
state read-out (view-MLP; per-view for mv_qagg) of Stacking I's 16 numbers, keypoint labels, batch 64.
Inputs are random uint8 images (uint16 depth for sv_rgbd) of 3 views (1 for sv_*), 20 episodes of 40
frames, random labels: the cost of a step does not depend on what the images show. The figure to
multiply by the recipe's steps (16,000; 32,000 for sv_*) for a pretraining's wall time. Numbers only,
no asserts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mv_maniskill.agents import ModelConfig, build_qnetwork
from mv_maniskill.agents.encoders import SINGLE_VIEW_ENCODERS
from mv_maniskill.agents.pretrain import KEYPOINT_SCALE, StatePretrainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--encoders", nargs="+", default=["mv_dropout", "mv_qagg", "sv_shoulder", "sv_rgbd"])
    ap.add_argument("--steps", type=int, default=20, help="timed steps per encoder (after 3 warm-up steps)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", default="float32", choices=["float32", "bfloat16"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.precision}")
    for name in args.encoders:
        views = 1 if name in SINGLE_VIEW_ENCODERS else 3
        qnet = build_qnetwork(
            ModelConfig(
                encoder=name,
                embed_dim=256,
                tower="deep_spatial_softmax",
                state_readout=True,
                readout_head="per_view" if name == "mv_qagg" else "view_mlp",
                layer_norm=True,
                head_merge="concat",
                action_features="canonical",
                dropout_all_views=0.5 if name == "mv_dropout" else None,
            ),
            views,
            64,
            state_dim=16,
        )
        rng = np.random.default_rng(0)
        shape = (40, views, 64, 64)
        frames = [rng.integers(0, 256, (*shape, 3), dtype=np.uint8) for _ in range(20)]
        depth = None
        if name == "sv_rgbd":
            depth = [rng.integers(300, 3000, (*shape, 1), dtype=np.uint16) for _ in range(20)]
        states = [rng.normal(size=(40, 16)).astype(np.float32) for _ in range(20)]
        keypoints = [rng.uniform(0, KEYPOINT_SCALE, (40, views, 3, 2)).astype(np.float32) for _ in range(20)]
        pt = StatePretrainer(
            qnet.encoder.image_encoder,
            frames,
            states,
            keypoints=keypoints,
            head=qnet.encoder.readout,
            total_steps=1000,
            depth=depth,
            precision=args.precision,
        )
        for _ in range(3):
            pt.step()
        t = time.perf_counter()
        for _ in range(args.steps):
            pt.step()
        dt = (time.perf_counter() - t) / args.steps
        steps = 32000 if name in SINGLE_VIEW_ENCODERS else 16000
        print(
            f"{name:12s} {views} view(s): {dt * 1000:6.0f} ms/step -> {steps:,} steps in {dt * steps / 60:5.0f} min"
        )


if __name__ == "__main__":
    main()
