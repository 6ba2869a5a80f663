"""Can an image encoder see what the task needs? A supervised probe of the vision towers.

Trains an image encoder of the Q-network (``mv_towers`` / ``mv_dropout`` / ... with a chosen
tower) plus one linear layer to regress the privileged state (tool and block positions) from the
images alone (:class:`mv_maniskill.agents.pretrain.StatePretrainer`, what ``mv-train
--pretrain-updates`` runs), on image demonstrations paired with the state demonstrations of the same
seeds, and prints the held-out error per quantity in millimetres. No RL: this separates "the towers
cannot localise the blocks at 64x64" from "the TD loss does not teach them to".

    python scripts/lab/state_probe.py --rgb-dir runs/demos_stack_large_1k --state-dir runs/demos_state_1k

Prints, every ``--eval-every`` steps, the RMSE and the median error (mm) of each 3-D position in the state (the last 15
numbers: for Stacking I the tool, right block, left block and both blocks relative to the tool) on
held-out episodes and on as many training frames, beside the error of predicting the training mean.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mv_maniskill.agents.encoders import ENCODERS, PRIVILEGED_ENCODERS, make_encoder
from mv_maniskill.agents.networks import TOWERS, bf16_supported
from mv_maniskill.agents.pretrain import StatePretrainer, paired_keypoints, paired_states
from mv_maniskill.data import EpisodeDir, atomic_write_bytes

NAMES = {"MVStackLarge-v1": ["tcp", "right_block", "left_block", "right-tcp", "left-tcp"]}


def per_position_mm(err: torch.Tensor, median: bool = False) -> np.ndarray:
    """RMSE (or median error norm) in mm of each of the last five 3-D positions of the state."""
    norms = err[:, -15:].reshape(len(err), 5, 3).norm(dim=-1)
    if median:
        return norms.median(0).values.numpy() * 1000
    return norms.pow(2).mean(0).sqrt().numpy() * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rgb-dir", required=True)
    p.add_argument("--state-dir", required=True)
    p.add_argument("--episodes", type=int, default=600, help="episodes used (the last 10%% held out)")
    p.add_argument("--encoder", default="mv_towers", choices=sorted(set(ENCODERS) - PRIVILEGED_ENCODERS))
    p.add_argument("--tower", default="strided", choices=list(TOWERS))
    p.add_argument("--embed-dim", type=int, default=128)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--shift", type=int, default=4, help="DrQ random shift in pixels (0: none)")
    p.add_argument("--precision", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--keypoints",
        type=float,
        default=0.0,
        help="weight of per-view 2-D keypoint supervision (0: none); prints each view's median pixel error",
    )
    p.add_argument(
        "--constant-lr", action="store_true", help="no cosine annealing of the learning rate over --steps"
    )
    p.add_argument(
        "--from-run",
        default=None,
        help="measure the pretrained image encoder and state read-out of this mv-train --state-readout run "
        "instead of training one (its --demo-dir and --episodes, so the held-out episodes are its own)",
    )
    p.add_argument("--save", default=None, help="write the trained encoder's state_dict here (torch.save)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    precision = args.precision if bf16_supported(torch.device("cpu")) else "float32"

    rgb, state = EpisodeDir(args.rgb_dir), EpisodeDir(args.state_dir)
    try:
        states = paired_states(rgb, state)[: args.episodes]
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    keypoints = None
    if args.keypoints > 0:
        try:
            keypoints = paired_keypoints(rgb, states)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
    frames = [rgb.read(i)["rgb"] for i in rgb.indices()[: len(states)]]
    task = rgb.meta["task"]
    head = None
    if args.from_run:
        from pathlib import Path

        from mv_maniskill.agents.run import load_run

        tcfg, qnet, _, _ = load_run(Path(args.from_run))
        if not getattr(tcfg, "state_readout", False):
            raise SystemExit(f"error: {args.from_run} has no state read-out (mv-train --state-readout)")
        enc, head = qnet.encoder.image_encoder, qnet.encoder.readout
        trained_mean = head.mean.clone()
        args.encoder, args.tower, args.embed_dim, args.steps = tcfg.encoder, tcfg.tower, tcfg.embed_dim, 0
    else:
        enc = make_encoder(
            args.encoder, frames[0].shape[1], frames[0].shape[2], args.embed_dim, tower=args.tower
        )
    pt = StatePretrainer(
        enc,
        frames,
        states,
        args.batch_size,
        args.lr,
        args.shift,
        precision,
        args.seed,
        heldout=0.1,
        keypoints=keypoints,
        keypoint_weight=args.keypoints,
        total_steps=None if args.constant_lr or args.steps == 0 else args.steps,
        head=head,
    )
    if head is not None:
        head.mean.copy_(trained_mean)  # the run's own read-out, offset included
    del frames
    names = NAMES.get(task, [f"pos{k}" for k in range(5)])
    print(
        f"{task}: {len(pt.train_rows)} training frames, {len(pt.test_rows)} held-out ({len(states)} episodes); "
        f"{args.encoder}/{args.tower}, embed {args.embed_dim}, batch {args.batch_size}, {precision}, shift {args.shift}"
    )
    print(f"{'RMSE (mm) of 3-D position':>30}", "  ".join(f"{n:>11}" for n in names))
    floor = per_position_mm((pt.head.mean - pt.target[torch.from_numpy(pt.test_rows)]) / 10.0)
    print(f"{'mean predictor, held-out':>30}", "  ".join(f"{v:11.1f}" for v in floor))
    t0 = time.perf_counter()
    for step in range(0 if args.from_run else 1, args.steps + 1):
        if step > 0:
            pt.step()
        if step % args.eval_every == 0 or step == args.steps:
            rate = step / (time.perf_counter() - t0)
            for label, rows, med in (
                ("held-out", pt.test_rows, False),
                ("held-out median", pt.test_rows, True),
                ("train", pt.train_probe, False),
            ):
                mm = per_position_mm(pt.errors(rows), med)
                print(f"{f'step {step} ({rate:.0f}/s) {label}':>30}", "  ".join(f"{v:11.1f}" for v in mm))
            if keypoints is not None:
                px = pt.keypoint_errors(pt.test_rows)  # (N, V, P)
                med = [
                    [float(px[:, v, q].nanmedian()) for q in range(px.shape[2])] for v in range(px.shape[1])
                ]
                cams = rgb.meta["cameras"]
                print(
                    f"{'keypoint median px, held-out':>30}",
                    "  ".join(f"{c}: " + "/".join(f"{m:.2f}" for m in row) for c, row in zip(cams, med)),
                )
            print(flush=True)
            if args.save:
                atomic_write_bytes(args.save, lambda f: torch.save(enc.state_dict(), f))


if __name__ == "__main__":
    main()
