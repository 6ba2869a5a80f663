"""Does a state agent's Q-function tell a demonstration that will succeed from one that will fail, in
its last steps, and does its greedy action there do what the successful ones do?

For each episode of a state-demonstration folder (best one the run never trained on) and each of the
last ``--back`` steps (``k`` steps before the end), it compares, split by the episode's outcome:
the Monte-Carlo return from that step (the run's gamma), the run's ``Q(s, a_demo)`` (the sigmoid of
its score, as the TD targets read it), ``Q(s, CEM(s))`` with the run's acting maximiser, how often the
greedy action opens, closes or terminates against the demonstration, the greedy and demonstrated
vertical moves, and the held block's alignment over the middle slot (Insertion: the block nearest the
tool against the fixture's centre, max of |dx|, |dy|, mm). ``AUC`` is the probability that
``Q(s, a_demo)`` of a successful episode's step ranks above a failed one's at the same ``k`` (all
failures, and those with the block within 30 mm of the slot then): 0.5 is no discrimination.
Numbers only.

Usage: .venv/bin/python scripts/lab/value_at_seat.py --run RUN --demos HELD_OUT_STATE_DEMOS [--back 12]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mv_maniskill import interface
from mv_maniskill.agents.networks import obs_to_tensors
from mv_maniskill.agents.run import load_run
from mv_maniskill.agents.targets import returns_to_go
from mv_maniskill.cli.evaluate import acting_cem
from mv_maniskill.data import EpisodeDir

NEAR_MM = 30.0
"""Failed episodes whose nearest block is within this of the slot centre (mm) at a step: the contrast
that tests the value's precision (most failures are elsewhere: a missed grasp, a drop)."""


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a positive ranks above a negative), ties half (the Mann-Whitney statistic)."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    d = pos[:, None] - neg[None, :]
    return float((d > 0).mean() + 0.5 * (d == 0).mean())


def alignment_mm(state: np.ndarray) -> np.ndarray:
    """(T,) Insertion: the block nearest the tool against the fixture's centre in x-y, max(|dx|, |dy|)
    in mm. Layout (``state_mlp_fine``'s): gripper bit, tool (3), 3 blocks (9), fixture (3), offsets."""
    tcp = state[:, 1:4]
    blocks = state[:, 4:13].reshape(-1, 3, 3)
    fixture = state[:, 13:16]
    near = np.argmin(np.linalg.norm(blocks - tcp[:, None], axis=2), axis=1)
    held = blocks[np.arange(len(state)), near]
    return np.abs(held[:, :2] - fixture[:, :2]).max(axis=1) * 1000


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--demos", type=Path, required=True, help="state episode folder the run never trained on")
    p.add_argument("--back", type=int, default=12, help="steps before the end to report")
    p.add_argument("--cem-samples", type=int, default=None)
    p.add_argument("--cem-iterations", type=int, default=None)
    p.add_argument("--cem-min-std", type=float, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg, qnet, _, steps = load_run(args.run)
    qnet.eval()
    cem = acting_cem(cfg, args.cem_samples, args.cem_iterations, args.cem_min_std)
    gamma = cfg.gamma
    rows: dict[int, list[dict]] = {k: [] for k in range(1, args.back + 1)}
    g = torch.Generator().manual_seed(0)
    episodes = list(EpisodeDir(args.demos))
    for ep in episodes:
        t_end = len(ep["action"])
        ks = [k for k in range(1, args.back + 1) if k <= t_end]
        ts = [t_end - k for k in ks]
        ret = returns_to_go(ep["reward"], gamma)
        align = alignment_mm(ep["state"])
        obs = {"state": ep["state"][ts], "gripper": ep["gripper"][ts]}
        a_demo = torch.as_tensor(ep["action"][ts])
        with torch.no_grad():
            state = qnet.encode(obs_to_tensors(obs, "cpu", False))
            q_demo = torch.sigmoid(qnet.score(state, a_demo[:, None])[:, 0]).numpy()
            a_cem, s_cem = cem.select(lambda x, state=state: qnet.score(state, x), len(ts), g)
        q_cem = torch.sigmoid(s_cem).numpy()
        a_cem = a_cem.numpy()
        for i, (k, t) in enumerate(zip(ks, ts)):
            rows[k].append(
                dict(
                    success=bool(ep["success"]),
                    ret=float(ret[t]),
                    q_demo=float(q_demo[i]),
                    q_cem=float(q_cem[i]),
                    dz_demo=float(a_demo[i, 2]),
                    dz_cem=float(a_cem[i, 2]),
                    **{
                        f"{name}_{who}": bool(a[interface_index] > 0.5)
                        for name, interface_index in (
                            ("open", interface.OPEN),
                            ("close", interface.CLOSE),
                            ("term", interface.TERMINATE),
                        )
                        for who, a in (("demo", ep["action"][t]), ("cem", a_cem[i]))
                    },
                    align=float(align[t]),
                )
            )
    n_ok = sum(bool(e["success"]) for e in episodes)
    print(
        f"run {args.run} ({steps} env steps), {len(episodes)} episodes of {args.demos} ({n_ok} successful), "
        f"gamma {gamma}, acting CEM {cem.config.num_samples}x{cem.config.iterations} std floor {cem.config.min_std}"
    )
    head = (
        "k | outcome | n | return | Q(s,a_demo) | Q(s,CEM) | AUC | align mm (median) | dz demo/CEM | "
        "open demo/CEM | close demo/CEM | terminate demo/CEM"
    )
    print(head)
    print("|".join(["---"] * head.count("|")) + "|---")
    for k, rs in rows.items():
        ok = np.array([r["q_demo"] for r in rs if r["success"]])
        groups = {
            "success": [r for r in rs if r["success"]],
            "failure": [r for r in rs if not r["success"]],
            f"failure, held within {NEAR_MM:.0f} mm": [
                r for r in rs if not r["success"] and r["align"] < NEAR_MM
            ],
        }
        for label, rr in groups.items():
            if not rr:
                continue
            a = auc(ok, np.array([r["q_demo"] for r in rr])) if label != "success" else float("nan")

            def m(key: str, rr=rr) -> float:
                return float(np.mean([r[key] for r in rr]))

            print(
                f"{k} | {label} | {len(rr)} | {m('ret'):.3f} | {m('q_demo'):.3f} | {m('q_cem'):.3f} | "
                f"{a:.2f} | {np.median([r['align'] for r in rr]):.1f} | {m('dz_demo'):+.2f}/{m('dz_cem'):+.2f} | "
                f"{m('open_demo'):.2f}/{m('open_cem'):.2f} | {m('close_demo'):.2f}/{m('close_cem'):.2f} | "
                f"{m('term_demo'):.2f}/{m('term_cem'):.2f}"
            )


if __name__ == "__main__":
    main()
