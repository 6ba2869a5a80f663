"""Filtered behaviour cloning from privileged state, and a trained QT-Opt state agent acting with the clone
as CEM's proposer (IBRL's acting rule), on the same seeds.

    python scripts/lab/bc_probe.py --demo-dir runs/demos_state_ins_1k --task MVInsertion-v1 \
        --episodes 100 --seed 3100000 [--run results/insertion__state_mlp__offline_cql1] --out F.csv

Rows: ``policy`` (bc, qtopt, qtopt+bc), episodes, success with its Wilson interval, mean length, wall
time. The clone is fitted on the folder's successful episodes (``mv_maniskill.agents.bc``) and saved
beside the CSV (``F.bc.pt``) with its settings.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo-dir", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=3_100_000)
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--updates", type=int, default=3000)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--all-demos", action="store_true", help="clone every episode, not only the successes")
    ap.add_argument("--run", default=None, help="a QT-Opt state run to act with and without the clone")
    ap.add_argument("--cem-samples", type=int, default=None)
    ap.add_argument("--cem-iterations", type=int, default=None)
    ap.add_argument("--cem-min-std", type=float, default=None, help="the acting CEM's floor on its std")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)

    import mv_maniskill  # noqa: F401
    from mv_maniskill.agents.bc import BCConfig, BCPolicy, demo_transitions, fit_bc, save_bc
    from mv_maniskill.agents.collect import QPolicy, evaluate
    from mv_maniskill.cli.evaluate import wilson_interval
    from mv_maniskill.data import EpisodeDir, atomic_write_csv

    t0 = time.perf_counter()
    folder = EpisodeDir(args.demo_dir)
    eps = [folder.read(i, ("state", "action", "success")) for i in folder.indices()]
    s, a = demo_transitions(eps, successes_only=not args.all_demos)
    n_succ = sum(bool(e["success"]) for e in eps)
    cfg = BCConfig(hidden=args.hidden, updates=args.updates)
    net, losses = fit_bc(s, a, cfg, progress=lambda k, loss: print(f"bc {k}: {loss}", flush=True))
    fit_s = time.perf_counter() - t0
    print(
        f"cloned {len(s)} transitions of {n_succ}/{len(eps)} successful episodes in {fit_s:.0f} s: {losses}"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_bc(net, cfg, out.with_suffix(".bc.pt"))

    policies = [("bc", BCPolicy(net), None)]
    if args.run:
        from mv_maniskill.agents.run import load_run
        from mv_maniskill.cli.evaluate import acting_cem

        tcfg, qnet, _, _ = load_run(args.run)
        if tcfg.task != args.task or tcfg.obs_mode != "state":
            raise SystemExit(
                f"{args.run} is a {tcfg.task} {tcfg.obs_mode} run; this probe needs a {args.task} state run"
            )
        cem = acting_cem(tcfg, args.cem_samples, args.cem_iterations, args.cem_min_std)
        gen = lambda: torch.Generator().manual_seed(args.seed)  # noqa: E731
        policies += [
            ("qtopt", QPolicy(qnet, cem, gen()), cem),
            ("qtopt+bc", QPolicy(qnet, cem, gen(), proposer=net.act), cem),
        ]

    from mv_maniskill.envs import make_vec_env

    envs = make_vec_env(args.task, args.num_envs, obs_mode="state")
    rows = []
    try:
        for name, pol, cem in policies:
            t = time.perf_counter()
            m = evaluate(envs, pol, [0], args.episodes, seed=args.seed)
            n = int(m["eval/episodes"])
            k = round(m["eval/success"] * n)
            lo, hi = wilson_interval(k, n)
            rows.append(
                dict(
                    policy=name,
                    task=args.task,
                    episodes=n,
                    successes=k,
                    success=k / n,
                    wilson_low=round(lo, 4),
                    wilson_high=round(hi, 4),
                    mean_length=round(m["eval/length"], 2),
                    cem_samples="" if cem is None else cem.config.num_samples,
                    cem_iterations="" if cem is None else cem.config.iterations,
                    cem_min_std="" if cem is None else cem.config.min_std,
                    seed=args.seed,
                    wall_s=round(time.perf_counter() - t, 1),
                )
            )
            print(rows[-1], flush=True)
            atomic_write_csv(out, rows)
    finally:
        envs.close()
    print(f"wrote {out} ({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
