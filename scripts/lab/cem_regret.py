"""CEM's regret: does the maximiser find actions at least as good, under the run's own Q, as the
demonstrator's?

For demonstration states held out from training, compare ``Q(s, CEM(s))`` with ``Q(s, a_demo)``:
the share of states where CEM's action scores below the demonstration's, and the mean gap
``Q(s, a_demo) - Q(s, CEM(s))`` over those states, for several CEM settings, with each setting's
cost (ms per call on a batch of 64 states). ``to best`` is the mean of ``Q(s, best) - Q(s, CEM(s))``
with ``best`` the best action any setting found (a 2 x 256 x 8 x 5 search among them): what a cheaper
maximiser gives up. ``--distinct SxI ...`` replaces the default settings by ``binary="distinct"``
searches of S samples and I iterations. Numbers only, no asserts.

Usage: .venv/bin/python scripts/lab/cem_regret.py --run RUN --demos HELD_OUT_DEMOS [--states 512]
          [--distinct 32x3 16x2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.networks import obs_to_tensors
from mv_maniskill.agents.replay import select_episode_views
from mv_maniskill.agents.run import load_run
from mv_maniskill.data import EpisodeDir

SETTINGS = {
    "qtopt coins 64x6x2": CEMConfig(num_samples=64, num_elites=6, iterations=2, binary="sample"),
    "coins 128x6x3": CEMConfig(num_samples=128, num_elites=6, iterations=3, binary="sample"),
    "enumerate 8x16x4x3": CEMConfig(num_samples=16, binary="enumerate"),
    "enumerate 8x32x4x3": CEMConfig(num_samples=32, binary="enumerate"),
    "distinct 2x32x4x3 (default)": CEMConfig(),
    "distinct 2x64x4x3": CEMConfig(num_samples=64),
}
REFERENCE = ("reference 2x256x8x5", CEMConfig(num_samples=256, num_elites=8, iterations=5))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--demos", type=Path, required=True, help="episode folder the run never trained on")
    p.add_argument("--states", type=int, default=512)
    p.add_argument("--distinct", nargs="+", default=None, metavar="SxI", help="distinct searches instead")
    p.add_argument(
        "--propose-demo",
        action="store_true",
        help="also each setting with the demonstration's action proposed",
    )
    args = p.parse_args()
    settings = dict(SETTINGS)
    if args.distinct:
        settings = {}
        for text in args.distinct:
            n, _, it = text.partition("x")
            settings[f"distinct 2x{n}x4x{it}"] = CEMConfig(num_samples=int(n), iterations=int(it))
    settings = {(k, False): v for k, v in settings.items()}
    if args.propose_demo:
        settings.update({(k, True): v for (k, _), v in list(settings.items())})
    settings[REFERENCE[0], False] = REFERENCE[1]
    torch.set_num_threads(1)
    cfg, qnet, _, steps = load_run(args.run)
    qnet.eval()
    folder = EpisodeDir(args.demos)
    cams = folder.meta.get("cameras")
    obs, acts, last = [], [], []
    for ep in folder:
        ep = select_episode_views(ep, cams, cfg.views) if "rgb" in ep else ep
        key = "state" if "state" in ep else "rgb"
        t = len(ep["action"])
        for s in range(t):
            o = {key: ep[key][s], "gripper": ep["gripper"][s]}
            obs.append(o)
            acts.append(ep["action"][s])
            last.append(s == t - 1)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(obs), size=min(args.states, len(obs)), replace=False)
    keys = list(obs[0])
    batch = {k: np.stack([obs[i][k] for i in pick]) for k in keys}
    a_demo = torch.as_tensor(np.stack([acts[i] for i in pick]))
    is_last = np.array([last[i] for i in pick])
    with torch.no_grad():
        state = qnet.encode(obs_to_tensors(batch, "cpu", qnet.uses_depth))
        q_demo = torch.sigmoid(qnet.score(state, a_demo[:, None])[:, 0]).numpy()
        print(f"run {args.run} ({steps} env steps), {len(pick)} held-out demonstration states")
        print(
            f"{'CEM setting':<30} {'below demo':>11} {'mean gap':>9} {'last step':>10} {'to best':>8} "
            f"{'ms/64 states':>13}"
        )
        rows = []
        for (name, propose), c in settings.items():
            cem = CEMSampler(c)
            g = torch.Generator().manual_seed(0)
            proposals = a_demo[:, None] if propose else None
            a, s = cem.select(lambda x: qnet.score(state, x), len(pick), g, proposals=proposals)
            name = f"{name} + demo" if propose else name
            q_cem = torch.sigmoid(s).numpy()
            below = q_cem < q_demo - 1e-6
            gap = float((q_demo - q_cem)[below].mean()) if below.any() else 0.0
            sub = {k: torch.as_tensor(v[:64]) for k, v in batch.items()}
            st64 = qnet.encode(sub)
            t0 = time.perf_counter()
            for _ in range(5):
                cem.select(lambda x, st64=st64: qnet.score(st64, x), len(sub["gripper"]), g)
            ms = (time.perf_counter() - t0) / 5 * 1000
            rows.append((name, q_cem, below, gap, ms))
        best = np.max([r[1] for r in rows], axis=0)
        for name, q_cem, below, gap, ms in rows:
            print(
                f"{name:<30} {below.mean():>10.0%} {gap:>9.3f} {below[is_last].mean():>9.0%} "
                f"{float((best - q_cem).mean()):>8.4f} {ms:>13.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
