"""Env speed on CPU: rendering steps/s against stock ManiSkill (default), or state-mode steps/s and
resets/s of every task (``--state``), optionally against another checkout and with a profile.

Rendering (default): a table of steps/s of MVStackLarge-v1 (rgb+depth) vs stock StackCube-v1 (rgbd),
one and two processes (zero-displacement actions; a single env is not reset, the two-worker vector
env auto-resets), timed by ``mv_maniskill.envs.steps_per_second``:

    .venv/bin/python scripts/bench/bench_env.py

State mode (``--state``): each task's zero-action state-mode steps (no reset, after 10 warm-up
steps) and seeded resets, each measured in a fresh process whose ``PYTHONPATH`` is this checkout,
and, with ``--compare DIR``, also one that imports ``mv_maniskill`` from checkout ``DIR`` (e.g. a
``git worktree`` of an older commit), the two alternating (ABBA) over ``--repeats``, medians
reported with the new/old ratio. Stock StackCube-v1 and PegInsertionSide-v1 run beside them.
``--profile`` adds a cProfile of each task's steps and resets (one repeat), split into its parts
(controller, physics, evaluate, observation, episode initialisation, ...). Run on one core:

    LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python scripts/bench/bench_env.py --state --compare /tmp/base --profile
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


def _make_stock(resolution: int):
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    env = gym.make(
        "StackCube-v1",
        obs_mode="rgbd",
        num_envs=1,
        sim_backend="physx_cpu",
        render_backend="cpu",
        sensor_configs=dict(width=resolution, height=resolution),
    )
    return CPUGymWrapper(env)


def _make_mv(resolution: int):
    from mv_maniskill.envs import make_env

    return make_env("MVStackLarge-v1", obs_mode="rgb+depth", resolution=resolution, single_thread=True)


def _make(name: str, resolution: int):
    import torch

    torch.set_num_threads(1)
    return _make_mv(resolution) if name == "mv" else _make_stock(resolution)


def _steps_per_s(env, steps: int, warmup: int = 10) -> float:
    """Env transitions per second over ``steps`` zero actions after ``warmup`` untimed ones; closes ``env``."""
    from mv_maniskill.envs import steps_per_second

    zeros = np.zeros(env.action_space.shape, np.float32)
    try:
        return steps_per_second(env, steps, actions=lambda rng: zeros, warmup=warmup, reset_on_end=False)
    finally:
        env.close()


def bench_single(name: str, resolution: int, steps: int) -> float:
    return _steps_per_s(_make(name, resolution), steps)


def bench_vector(name: str, resolution: int, steps: int, workers: int) -> float:
    from functools import partial

    fns = [partial(_make, name, resolution) for _ in range(workers)]
    return _steps_per_s(gym.vector.AsyncVectorEnv(fns, context="forkserver"), steps)


# --------------------------------------------------------------------------- state mode and resets
MV_TASKS = ("MVStackLarge-v1", "MVStackSmall-v1", "MVInsertion-v1")
STOCK_TASKS = ("StackCube-v1", "PegInsertionSide-v1")
REPO = Path(__file__).resolve().parents[2]

STEP_PARTS = (
    # (label, file suffix, function name): cumulative time of that function per step
    ("whole step (profiled)", "mani_skill/envs/sapien_env.py", "step"),
    ("  paper action -> controller action", "mv_maniskill/tasks/base.py", "_paper_to_controller"),
    ("  controller set_action (arm IK, gripper)", "mani_skill/agents/base_agent.py", "set_action"),
    ("  agent.before_simulation_step x10", "mani_skill/agents/base_agent.py", "before_simulation_step"),
    ("  physics: scene.step x10", "mani_skill/envs/scene.py", "step"),
    ("  get_info (evaluate)", "mani_skill/envs/sapien_env.py", "get_info"),
    ("    released_and_still", "mv_maniskill/tasks/base.py", "released_and_still"),
    ("  get_obs (state)", "mani_skill/envs/sapien_env.py", "get_obs"),
    ("  get_reward", "mani_skill/envs/sapien_env.py", "get_reward"),
)
RESET_PARTS = (
    ("whole reset (profiled)", "mani_skill/envs/sapien_env.py", "reset"),
    ("  main RNG (ManiSkill)", "mani_skill/envs/sapien_env.py", "_set_main_rng"),
    ("  episode RNGs (ManiSkill)", "mani_skill/envs/sapien_env.py", "_set_episode_rng"),
    ("  torch.manual_seed (ManiSkill)", "torch/random.py", "manual_seed"),
    ("  clear velocities (ManiSkill)", "mani_skill/envs/sapien_env.py", "_clear_sim_state"),
    ("  _initialize_episode", "mv_maniskill/tasks/base.py", "_initialize_episode"),
    ("    camera poses: look_at_pose", "mv_maniskill/scene.py", "look_at_pose"),
    ("    block colours: set_actor_color", "mv_maniskill/scene.py", "set_actor_color"),
    ("    _initialize_task", "mv_maniskill/tasks/", "_initialize_task"),
    ("      place_objects", "mv_maniskill/scene.py", "place_objects"),
    ("    torch.device context", "torch/utils/_device.py", "__torch_function__"),
    ("  controller reset (ManiSkill)", "mani_skill/agents/controllers/base_controller.py", "reset"),
    ("  get_info (evaluate)", "mani_skill/envs/sapien_env.py", "get_info"),
    ("  get_obs (state)", "mani_skill/envs/sapien_env.py", "get_obs"),
)


def _make_state(task: str):
    import torch

    torch.set_num_threads(1)
    if task in STOCK_TASKS:
        import mani_skill.envs  # noqa: F401
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        env = gym.make(task, obs_mode="state", num_envs=1, sim_backend="physx_cpu", render_backend="cpu")
        return CPUGymWrapper(env)
    from mv_maniskill.envs import make_env

    return make_env(task, obs_mode="state", single_thread=True)


def _parts(stats, parts, calls: int) -> dict[str, float]:
    """ms per call (``calls``) of each part: the summed cumulative time of the matching functions."""
    out = {}
    for label, suffix, name in parts:
        t = sum(
            v[3]
            for (fn, _, fname), v in stats.stats.items()
            if fname == name
            and fn.replace(os.sep, "/").endswith(suffix)
            or (suffix.endswith("/") and fname == name and suffix in fn.replace(os.sep, "/"))
        )
        out[label] = 1e3 * t / calls
    return out


def measure_state(task: str, steps: int, resets: int, profile: bool = False) -> dict:
    """ms per zero-action state-mode step (after 10 warm-up steps, no reset) and per seeded reset;
    with ``profile`` also the cProfile split of each (:data:`STEP_PARTS`, :data:`RESET_PARTS`)."""
    env = _make_state(task)
    zeros = np.zeros(env.action_space.shape, np.float32)
    out: dict = {}
    try:
        env.reset(seed=0)
        for _ in range(10):
            env.step(zeros)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            env.step(zeros)
        out["step_ms"] = 1e3 * (time.perf_counter() - t0) / steps
        out["step_cpu_ms"] = 1e3 * (time.process_time() - c0) / steps
        t0, c0 = time.perf_counter(), time.process_time()
        for s in range(resets):
            env.reset(seed=s)
        out["reset_ms"] = 1e3 * (time.perf_counter() - t0) / resets
        out["reset_cpu_ms"] = 1e3 * (time.process_time() - c0) / resets
        if profile:
            import cProfile
            import pstats

            env.reset(seed=0)
            pr = cProfile.Profile()
            pr.enable()
            for _ in range(steps):
                env.step(zeros)
            pr.disable()
            st = pstats.Stats(pr)
            out["step_parts"] = _parts(st, STEP_PARTS, steps)
            out["step_top"] = _top(st, steps)
            pr = cProfile.Profile()
            pr.enable()
            for s in range(resets):
                env.reset(seed=s)
            pr.disable()
            st = pstats.Stats(pr)
            out["reset_parts"] = _parts(st, RESET_PARTS, resets)
            out["reset_top"] = _top(st, resets)
    finally:
        env.close()
    return out


CONTROL_MODES = ("pd_ee_delta_pos", "pd_ee_target_delta_pos", "pd_joint_pos", "pd_joint_delta_pos")


def measure_control_modes(steps: int, task: str = "MVStackLarge-v1") -> dict[str, float]:
    """ms per state-mode step of ``task`` with the robot's own action (``paper_action=False``) in each
    of ManiSkill's control modes the arm offers: the end-effector delta (the paper action's, one
    Pinocchio IK a step), the same on the previous target, joint targets and joint moves (no IK). Still actions:
    zero displacement, or the home joint angles; the gripper open."""
    import torch
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from mv_maniskill.robots.kuka import KukaIiwa14Gripper

    torch.set_num_threads(1)
    out = {}
    for mode in CONTROL_MODES:
        env = CPUGymWrapper(gym.make(task, obs_mode="state", paper_action=False, control_mode=mode))
        a = np.zeros(env.action_space.shape, np.float32)
        if mode == "pd_joint_pos":
            a[:7] = KukaIiwa14Gripper.keyframes["home"].qpos[:7]
        a[-1] = 1.0
        try:
            env.reset(seed=0)
            for _ in range(10):
                env.step(a)
            t0 = time.perf_counter()
            for _ in range(steps):
                env.step(a)
            out[mode] = 1e3 * (time.perf_counter() - t0) / steps
        finally:
            env.close()
    return out


def _top(stats, calls: int, n: int = 12) -> list[tuple[str, float]]:
    """The ``n`` functions with the most own time, ms per ``calls``."""
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:n]
    return [(f"{Path(fn).name}:{line}({name})", 1e3 * v[2] / calls) for (fn, line, name), v in rows]


def _worker(args) -> None:
    if args.control_modes:
        print("RESULT " + json.dumps(measure_control_modes(args.steps)), flush=True)
        return
    res = {t: measure_state(t, args.steps, args.resets, args.profile) for t in args.tasks}
    print("RESULT " + json.dumps(res), flush=True)


def _run_worker(
    root: Path, tasks, steps: int, resets: int, profile: bool, control_modes: bool = False
) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), LP_NUM_THREADS="1")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--steps", str(steps)]
    cmd += (
        ["--resets", str(resets)]
        + (["--tasks", *tasks] if tasks else [])
        + (["--profile"] if profile else [])
    )
    cmd += ["--control-modes"] if control_modes else []
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode or not lines:
        raise RuntimeError(f"worker for {root} failed:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")
    return json.loads(lines[-1][len("RESULT ") :])


def bench_state(args) -> None:
    roots = [("new", REPO)] + ([("old", Path(args.compare).resolve())] if args.compare else [])
    runs: dict[str, list[dict]] = {label: [] for label, _ in roots}
    stock: list[dict] = []
    modes: list[dict] = []
    for r in range(args.repeats):
        order = roots if r % 2 == 0 else roots[::-1]  # ABBA: neither side always runs first
        for label, root in order:
            runs[label].append(_run_worker(root, MV_TASKS, args.steps, args.resets, False))
        if args.stock:
            stock.append(_run_worker(REPO, STOCK_TASKS, args.steps, args.resets, False))
        if args.control_modes:
            modes.append(_run_worker(REPO, (), args.steps, 0, False, control_modes=True))
        print(f"repeat {r + 1}/{args.repeats} done", file=sys.stderr, flush=True)

    def med(rs, task, key):
        return statistics.median(x[task][key] for x in rs)

    if args.json:
        Path(args.json).write_text(json.dumps(dict(runs=runs, stock=stock, modes=modes), indent=1))

    print(
        f"\nstate mode, one env, zero actions; medians of {args.repeats} runs ({args.steps} steps, {args.resets} resets each)"
    )
    if args.compare:
        print(f"old = {args.compare}, new = {REPO}\n")
        print("| task | old steps/s | new steps/s | ratio | old resets/s | new resets/s | ratio |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for clock, suffix in (("wall clock", "ms"), ("process CPU time", "cpu_ms")):
            if clock != "wall clock":
                print(
                    f"\nthe same runs by {clock} (what the process itself spent; less sensitive to other jobs)"
                )
                print("| task | old steps/s | new steps/s | ratio | old resets/s | new resets/s | ratio |")
                print("|---|---:|---:|---:|---:|---:|---:|")
            for t in MV_TASKS:
                so, sn = (1e3 / med(runs[k], t, f"step_{suffix}") for k in ("old", "new"))
                ro, rn = (1e3 / med(runs[k], t, f"reset_{suffix}") for k in ("old", "new"))
                print(f"| {t} | {so:.0f} | {sn:.0f} | {sn / so:.2f} | {ro:.0f} | {rn:.0f} | {rn / ro:.2f} |")
        print("\nnew/old of each pair of neighbouring runs (median, min-max), steps | resets, wall | CPU:")
        for t in MV_TASKS:
            cells = []
            for key in ("step_ms", "step_cpu_ms", "reset_ms", "reset_cpu_ms"):
                r = [o[t][key] / n[t][key] for o, n in zip(runs["old"], runs["new"])]
                cells.append(f"{statistics.median(r):.2f} ({min(r):.2f}-{max(r):.2f})")
            print(f"  {t}: " + " | ".join(cells))
    else:
        print("| task | steps/s | resets/s |\n|---|---:|---:|")
        for t in MV_TASKS:
            print(
                f"| {t} | {1e3 / med(runs['new'], t, 'step_ms'):.0f} | {1e3 / med(runs['new'], t, 'reset_ms'):.0f} |"
            )
    for t in STOCK_TASKS if stock else ():
        print(
            f"| {t} (stock) | {1e3 / med(stock, t, 'step_ms'):.0f} | | | {1e3 / med(stock, t, 'reset_ms'):.0f} |"
        )
    if modes:
        print(
            "\nMVStackLarge-v1 with the robot's own action in each control mode (this checkout, paper_action=False)"
        )
        print("| control mode | steps/s |\n|---|---:|")
        for m in CONTROL_MODES:
            print(f"| {m} | {1e3 / statistics.median(x[m] for x in modes):.0f} |")
    if args.profile:
        profs = {label: _run_worker(root, MV_TASKS, args.steps, args.resets, True) for label, root in roots}
        for t in MV_TASKS:
            for kind, parts in (("step", STEP_PARTS), ("reset", RESET_PARTS)):
                print(f"\nprofile of {t}, ms per {kind} (cProfile inflates many small calls)")
                labels = [label for label, _ in roots]
                print(f"{'part':44s}" + "".join(f"{lab:>9s}" for lab in labels))
                for label, _, _ in parts:
                    print(
                        f"{label:44s}"
                        + "".join(f"{profs[lab][t][kind + '_parts'][label]:9.3f}" for lab in labels)
                    )
                for lab in labels:
                    print(
                        f"  top own time ({lab}): "
                        + ", ".join(f"{n} {ms:.3f}" for n, ms in profs[lab][t][kind + "_top"][:8])
                    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=None, help="timed steps (default 1000; --state: 300)")
    p.add_argument("--resolutions", type=int, nargs="+", default=[64, 128])
    p.add_argument("--stock-steps", type=int, default=60, help="steps for the (slow) stock env")
    p.add_argument("--state", action="store_true", help="state-mode steps/s and resets/s of every task")
    p.add_argument("--resets", type=int, default=40, help="--state: seeded resets timed per run")
    p.add_argument("--repeats", type=int, default=5, help="--state: runs of each checkout, alternating")
    p.add_argument("--compare", metavar="DIR", help="--state: also time the mv_maniskill of checkout DIR")
    p.add_argument("--profile", action="store_true", help="--state: cProfile split of a step and a reset")
    p.add_argument(
        "--control-modes", action="store_true", help="--state: also time ManiSkill's other arm control modes"
    )
    p.add_argument("--json", metavar="OUT", help="--state: also write every run's figures to OUT")
    p.add_argument("--no-stock", dest="stock", action="store_false", help="--state: skip the stock envs")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--tasks", nargs="+", default=list(MV_TASKS), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        return _worker(args)
    if args.state:
        args.steps = args.steps or 300
        return bench_state(args)
    args.steps = args.steps or 1000
    rows = []
    for r in args.resolutions:
        for name, label, n in (
            ("mv", "MVStackLarge-v1 (3 cams, rgb+depth)", args.steps),
            ("stock", "StackCube-v1 (stock, rgbd)", args.stock_steps),
        ):
            one = bench_single(name, r, n)
            two = bench_vector(name, r, n // 2 if name == "stock" else n, 2)
            rows.append((label, f"{r}x{r}", one, two))
            print(f"{label:38s} {r:4d}px  1 proc {one:7.1f} steps/s   2 procs {two:7.1f} steps/s", flush=True)
    print("\n| env | resolution | 1 process (steps/s) | 2 worker processes (steps/s total) |")
    print("|---|---|---|---|")
    for label, res, one, two in rows:
        print(f"| {label} | {res} | {one:.0f} | {two:.0f} |")


if __name__ == "__main__":
    main()
