"""Where a frozen state read-out's error comes from: per episode or per frame, by phase, and what a
better read-out or test-time averaging would buy (no RL, no new pretraining).

For a run trained with ``--state-readout``, on the held-out demonstrations (the last 10 % of the
episodes, as in pretraining), prints in millimetres for the tool, both blocks and both blocks
relative to the tool:

1. the median error of the run's own read-out, split into the per-episode bias (the episode's mean
   error vector: what a camera pose noise the towers did not undo would give) and the per-frame
   residual around it;
2. percentiles while the block is held and lifted (the carry, where placement is decided) and
   otherwise;
3. the estimate averaged over ``--tta`` random shifts of the images (test-time augmentation);
4. read-outs fitted afresh on the frozen towers' per-view embeddings (Adam, ``--fit-steps`` steps):
   linear on the views' mean (what the run has), and a 2-layer MLP on the concatenated views (what
   ``--readout-head view_mlp`` trains jointly), on training frames only, measured on held-out ones.

    python scripts/lab/estimate_errors.py --run results/stack_large__mv_towers__readout_2k_ss \\
        --rgb-dir runs/demos_sl_64_2k --state-dir runs/demos_sl_state_2k
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mv_maniskill.agents.augment import random_shift
from mv_maniskill.agents.pretrain import paired_states
from mv_maniskill.agents.run import load_run
from mv_maniskill.data import EpisodeDir

NAMES = ["tool", "pick block", "target block", "pick - tool", "target - tool"]


def row(label: str, values) -> None:
    print(f"{label:>34}", " ".join(f"{float(v):13.1f}" for v in values), flush=True)


def distances(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(N, 5) distances in mm between estimated and true positions (decimetre states, gripper left out)."""
    return (pred - truth).reshape(len(pred), 5, 3).norm(dim=-1) * 100


def fit(x: torch.Tensor, y: torch.Tensor, train: torch.Tensor, hidden: int, steps: int) -> torch.Tensor:
    """Predictions for every row of ``x`` from a read-out fitted on the ``train`` rows (standardised)."""
    g = torch.Generator().manual_seed(0)
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
    ym, ys = y[train].mean(0), y[train].std(0) + 1e-6
    xn, yn = (x - mu) / sd, (y - ym) / ys
    d = x.shape[1]
    if hidden:
        net = torch.nn.Sequential(
            torch.nn.Linear(d, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
            torch.nn.Linear(hidden, y.shape[1]),
        )  # fmt: skip
    else:
        net = torch.nn.Linear(d, y.shape[1])
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    rows = torch.nonzero(train).squeeze(1)
    for _ in range(steps):
        b = rows[torch.randint(len(rows), (256,), generator=g)]
        loss = ((net(xn[b]) - yn[b]) * ys).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return net(xn) * ys + ym


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run", type=Path, required=True, help="a run (or results) folder trained with --state-readout"
    )
    p.add_argument(
        "--rgb-dir", type=Path, required=True, help="the image demonstrations it was pretrained on"
    )
    p.add_argument("--state-dir", type=Path, required=True, help="their state recordings (same seeds)")
    p.add_argument("--tta", type=int, default=8, help="random shifts averaged in item 3 (0: skip)")
    p.add_argument(
        "--fit-steps", type=int, default=6000, help="Adam steps of each fitted read-out (0: skip item 4)"
    )
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg, qnet, _, _ = load_run(args.run)
    if not cfg.state_readout:
        raise SystemExit(f"error: {args.run} has no state read-out (mv-train --state-readout)")
    enc = qnet.encoder.eval()
    rgb = EpisodeDir(args.rgb_dir)
    states = paired_states(rgb, EpisodeDir(args.state_dir))
    if states[0].shape[1] != 16:
        raise SystemExit("error: this probe reads Stacking I's 16-number state (tool and two blocks)")
    n_train = int(round(0.9 * len(states)))
    idx = rgb.indices()
    frames, eps = [], []
    embeds = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for j, i in enumerate(idx):
            x = torch.from_numpy(rgb.read(i, ("rgb",))["rgb"])
            embeds.append(enc.image_encoder.view_embeddings(x).float())
            if j >= n_train:
                frames.append(x)
            eps.append(torch.full((len(x),), j))
    emb, ep = torch.cat(embeds), torch.cat(eps)
    s = torch.from_numpy(np.concatenate(states))
    truth = s[:, 1:] * 10  # decimetres, as the read-out estimates
    test = ep >= n_train
    x_test = torch.cat(frames)

    def estimate(x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            return torch.cat([enc.estimate(x[k : k + 512]).float() for k in range(0, len(x), 512)])[:, 1:]

    print(
        f"{args.run}: {int(test.sum())} held-out frames of {len(states) - n_train} episodes; median mm unless said"
    )
    print(f"{'':>34}", " ".join(f"{n:>13}" for n in NAMES))
    pred = estimate(x_test)
    err = (pred - truth[test]).reshape(-1, 5, 3) * 100
    row("the run's read-out", err.norm(dim=-1).median(0).values)
    bias = torch.zeros_like(err)
    for e in ep[test].unique():
        m = ep[test] == e
        bias[m] = err[m].mean(0)
    row("  per-episode bias", bias.norm(dim=-1).median(0).values)
    row("  per-frame residual", (err - bias).norm(dim=-1).median(0).values)
    z0 = torch.cat([torch.full((len(st),), float(st[0, 6])) for st in states])[test]
    carried = (s[test, 6] - z0 > 0.03) & (s[test, 0] > 0.5)
    d = err.norm(dim=-1)
    for label, m in (("carried (held, lifted > 3 cm)", carried), ("other frames", ~carried)):
        for q in (0.5, 0.9):
            row(f"  {label} p{int(100 * q)} (n={int(m.sum())})", d[m].quantile(q, dim=0))
    if args.tta > 0:
        g = torch.Generator().manual_seed(0)
        avg = torch.stack([estimate(random_shift([x_test], 4, g)[0]) for _ in range(args.tta)]).mean(0)
        row(f"mean of {args.tta} shifted estimates", distances(avg, truth[test]).median(0).values)
    if args.fit_steps > 0:
        train = ~test
        row(
            "fitted: linear, mean of views",
            distances(fit(emb.mean(1).relu(), truth, train, 0, args.fit_steps)[test], truth[test])
            .median(0)
            .values,
        )
        row(
            "fitted: MLP 512, views concatenated",
            distances(fit(emb.flatten(1).relu(), truth, train, 512, args.fit_steps)[test], truth[test])
            .median(0)
            .values,
        )


if __name__ == "__main__":
    main()
