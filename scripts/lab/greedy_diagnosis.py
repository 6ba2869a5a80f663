"""Where do a policy's episodes fail? Each task's milestones, per episode, for a run's greedy agent or a
scripted policy (the oracle, the demonstrator) on the same seeds.

    python scripts/lab/greedy_diagnosis.py --run results/insertion__state_mlp__offline_cql1 --episodes 40 --seed 5000000
    python scripts/lab/greedy_diagnosis.py --run results/insertion__state_mlp__offline_cql1 --policy oracle demo --episodes 40 --seed 5000000
    python scripts/lab/greedy_diagnosis.py --task MVInsertion-v1 --policy oracle --episodes 5

Rolls episodes in one CPU env per policy (episode ``i`` resets with seed ``--seed + i``, a fresh env for
each policy so that every policy sees the same scenes in the same order) and reads the simulator
(privileged, for diagnosis only) at every step: the tool, the blocks that may be moved, their target
(on top of the left block; the fixture's middle slot). A milestone counts when any movable block
meets it, whichever block the policy went for. Each task has its list (:func:`tracker_for`, the
tolerances from the task modules):

- Stacking I and II: over a block, [II: over a block with room for the open fingers], closed at it,
  lifted, over the target, placed on the lower block within the success test's tolerances, released
  there, terminated, solved;
- Insertion: over a block, closed at it, lifted, over the fixture, aligned over the middle slot within
  the clearance, lowered into it, seated, released, terminated, solved.

Prints a table per policy: how many episodes reached each milestone, the median first step, and where
the failed episodes stopped (the first milestone they missed, split by how they ended: terminate
command or time limit); the closest alignment of a held block over its target; the tool's closest
approach to a block in the episodes that never got over one; one line per episode;
and a step-by-step trace of the first ``--trace`` episodes. ``--run`` gives the greedy agent (a run, or an
ensemble folder acting as ``mv-eval --ensemble`` does; CEM settings as mv-eval's, ``--cem-samples``,
``--cem-iterations`` and ``--cem-min-std`` override) and, for every policy, the env settings.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from mv_maniskill.interface import EVAL_SEED

OVER_XY = 0.02
"""Tool within this (m) of a block's centre in x-y, and at most ``OVER_Z`` above it: over it."""
OVER_Z = 0.10
"""... (m): below the carrying height (20 cm over the bin floors), so descending onto the block."""
AT_BLOCK = 0.03
"""Tool within this (m) of a block's grip point: at it (closing there grips it)."""
LIFT_Z = 0.04
"""A block this far (m) above where it started is lifted."""
OVER_TARGET_XY = 0.02
"""A lifted block within this (m) of its stacking target in x-y is over it."""
RELEASE_Z = 0.03
"""A block released within this (m) above its target (and over it) falls onto it."""
ALIGN_HEIGHT = 0.05
"""Insertion: a held block counts as aligned when within the clearance with its bottom at most this
(m) above the slot walls' tops; the closest alignment is measured in the same band, over the fixture
(stacking: a held block at most this above its target, within two half-edges of it in x and y)."""

STACK_Z_TOL = 0.012
"""Stacking's success test: the upper block 2 half-edges above the lower one to within this (m)."""


OVER_MEANING = (
    f"tool within {OVER_XY * 100:.0f} cm of a block's centre in x-y, at most {OVER_Z * 100:.0f} cm above it"
)


def over_blocks(tcp: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """(K,) bool: the tool ``tcp`` (3,) is over each block ``blocks`` (K, 3) (``OVER_XY``, ``OVER_Z``)."""
    xy = np.linalg.norm(tcp[:2] - blocks[:, :2], axis=1) < OVER_XY
    return xy & (tcp[2] - blocks[:, 2] < OVER_Z)


class Tracker:
    """The milestones of one task, read from the unwrapped env each step. ``begin(u)`` at the reset,
    ``update(u, t, closed, opened)`` before each step's action; ``first`` maps a milestone to its first
    step, ``align`` is the closest alignment (m, Chebyshev in x-y) of a held block over its target,
    ``reach`` the tool's closest approach (m, x-y) to a block's centre while at most ``OVER_Z`` above it."""

    milestones: tuple[tuple[str, str], ...] = ()
    grip_height = 0.0
    """Height (m) above a block's centre at which the scripted solution grips it."""

    def candidates(self, u) -> np.ndarray:
        """(K, 3) centres of the blocks that may be moved."""
        raise NotImplementedError

    def begin(self, u) -> None:
        self.start = self.candidates(u).copy()
        self.first: dict[str, int] = {}
        self.align = np.inf
        self.reach = np.inf

    def hit(self, key: str, value, t: int) -> None:
        if bool(np.any(value)) and key not in self.first:
            self.first[key] = t

    def pick(self, u, t: int, closed: bool) -> dict[str, np.ndarray]:
        """The pick milestones; returns the per-block arrays the place milestones read."""
        tcp = u.agent.tcp_pos[0].cpu().numpy()
        blocks = self.candidates(u)
        grip = blocks + np.array([0.0, 0.0, self.grip_height])
        over = over_blocks(tcp, blocks)
        low = tcp[2] - blocks[:, 2] < OVER_Z
        if low.any():
            self.reach = min(self.reach, float(np.linalg.norm(tcp[:2] - blocks[low, :2], axis=1).min()))
        at = np.linalg.norm(tcp - grip, axis=1) < AT_BLOCK
        lifted = blocks[:, 2] - self.start[:, 2] > LIFT_Z
        held = closed & at
        self.hit("over_block", over, t)
        self.hit("closed_at_block", held, t)
        self.hit("lifted", lifted, t)
        return dict(blocks=blocks, over=over, at=at, lifted=lifted, held=held)

    def update(self, u, t: int, closed: bool, opened: bool) -> None:
        raise NotImplementedError


class StackTracker(Tracker):
    """Stacking I and II: a right-bin block onto the left bin's block."""

    milestones = (
        ("over_block", OVER_MEANING),
        (
            "closed_at_block",
            f"gripper closed with the tool within {AT_BLOCK * 100:.0f} cm of a block's centre",
        ),
        ("lifted", f"a block {LIFT_Z * 100:.0f} cm above where it started"),
        (
            "over_target",
            f"a lifted block within {OVER_TARGET_XY * 100:.0f} cm of the top of the left block in x-y",
        ),
        (
            "placed",
            f"a block on the left block within the success test's tolerances (centre over its footprint, "
            f"{STACK_Z_TOL * 1000:.0f} mm in z)",
        ),
        (
            "released",
            f"gripper opened with a block within {OVER_TARGET_XY * 100:.0f} cm of the target in x-y and "
            f"{RELEASE_Z * 100:.0f} cm in z, or open with a block placed",
        ),
        ("terminated", "terminate command"),
        ("success", "task solved at the end of the episode"),
    )

    def candidates(self, u) -> np.ndarray:
        blocks = getattr(u, "right_blocks", None) or [u.right_block]
        return torch.stack([b.pose.p[0] for b in blocks]).cpu().numpy()

    def target(self, u) -> np.ndarray:
        return u.on_top_of(u.left_block, u.block_half)[0].cpu().numpy()

    def update(self, u, t: int, closed: bool, opened: bool) -> None:
        s = self.pick(u, t, closed)
        blocks, target = s["blocks"], self.target(u)
        d = blocks - target
        xy = np.linalg.norm(d[:, :2], axis=1)
        self.hit("over_target", s["lifted"] & (xy < OVER_TARGET_XY), t)
        placed = (np.abs(d[:, :2]).max(axis=1) < u.block_half) & (np.abs(d[:, 2]) < STACK_Z_TOL)
        self.hit("placed", placed, t)
        near = (xy < OVER_TARGET_XY) & (np.abs(d[:, 2]) < RELEASE_Z)
        self.hit("released", (opened & near) | (not closed and placed.any()), t)
        band = s["held"] & (d[:, 2] > -STACK_Z_TOL) & (d[:, 2] < ALIGN_HEIGHT)
        band &= np.abs(d[:, :2]).max(axis=1) < 2 * u.block_half  # over the lower block, or beside it
        if band.any():
            self.align = min(self.align, float(np.abs(d[band, :2]).max(axis=1).min()))


class StackSmallTracker(StackTracker):
    """Stacking II: six right-bin blocks, some too close to a neighbour for the open fingers."""

    milestones = (
        StackTracker.milestones[0],
        (
            "over_free_block",
            "tool over a block with room beside it for the open fingers (scene.grasp_room > "
            "scene.FINGER_REACH, the oracle's choice test): the block to pick chosen",
        ),
        *StackTracker.milestones[1:],
    )

    def update(self, u, t: int, closed: bool, opened: bool) -> None:
        from mv_maniskill.scene import FINGER_REACH, grasp_room

        super().update(u, t, closed, opened)
        blocks = self.candidates(u)
        room = grasp_room(torch.as_tensor(blocks)[None], u.block_half)[0].numpy() > FINGER_REACH
        self.hit("over_free_block", over_blocks(u.agent.tcp_pos[0].cpu().numpy(), blocks) & room, t)


class InsertionTracker(Tracker):
    """Insertion: a right-bin block into the fixture's middle slot (tolerances from tasks.insertion)."""

    def __init__(self):
        from mv_maniskill.tasks import insertion as ins

        self.ins = ins
        self.clearance = ins.SLOT / 2 - ins.HALF
        self.seat_z = ins.BASE + ins.HALF  # a seated block's centre, fixture frame
        self.wall_z = self.seat_z + ins.SLOT_DEPTH  # a block whose bottom is at the walls' tops
        from mv_maniskill.scripted.solutions import InsertionSolution

        self.grip_height = InsertionSolution.grip_height
        c, tol = self.clearance * 1000, ins.SEAT_TOL_XY * 1000
        self.milestones = (
            ("over_block", OVER_MEANING),
            (
                "closed_at_block",
                f"gripper closed with the tool within {AT_BLOCK * 100:.0f} cm of a block's grip point "
                f"({self.grip_height * 100:.1f} cm above its centre)",
            ),
            ("lifted", f"a block {LIFT_Z * 100:.0f} cm above where it started"),
            ("over_fixture", "a lifted block's centre over the fixture's footprint"),
            (
                "aligned",
                f"a held block within the clearance ({c:.1f} mm) of the middle slot's centre in x and y, its "
                f"bottom at most {ALIGN_HEIGHT * 100:.0f} cm above the walls",
            ),
            (
                "lowered",
                f"a block in the middle slot (within SEAT_TOL_XY, {tol:.1f} mm) with its bottom "
                f"{ins.SLOT_DEPTH / 2 * 1000:.0f} mm below the walls' tops",
            ),
            (
                "seated",
                f"a block seated as the success test says (SEAT_TOL_XY {tol:.1f} mm, SEAT_TOL_Z "
                f"{ins.SEAT_TOL_Z * 1000:.0f} mm)",
            ),
            ("released", "gripper open with a block seated"),
            ("terminated", "terminate command"),
            ("success", "task solved at the end of the episode (also needs the fixture in the left bin)"),
        )

    def candidates(self, u) -> np.ndarray:
        return torch.stack([b.pose.p[0] for b in u.blocks]).cpu().numpy()

    def update(self, u, t: int, closed: bool, opened: bool) -> None:
        ins = self.ins
        s = self.pick(u, t, closed)
        rel = u._in_fixture_frame(torch.as_tensor(s["blocks"], dtype=torch.float32)[None])[0].cpu().numpy()
        cheb = np.abs(rel[:, :2]).max(axis=1)  # x-y distance from the middle slot's centre
        fx, fy = ins.FIXTURE_HALF
        over = (np.abs(rel[:, 0]) < fx) & (np.abs(rel[:, 1]) < fy)
        self.hit("over_fixture", s["lifted"] & over, t)
        band = s["held"] & over & (rel[:, 2] < self.wall_z + ALIGN_HEIGHT)
        self.hit("aligned", band & (cheb < self.clearance), t)
        in_slot = cheb < ins.SEAT_TOL_XY
        self.hit("lowered", in_slot & (rel[:, 2] < self.wall_z - ins.SLOT_DEPTH / 2), t)
        seated = in_slot & (np.abs(rel[:, 2] - self.seat_z) < ins.SEAT_TOL_Z)
        self.hit("seated", seated, t)
        self.hit("released", (not closed) & seated, t)
        if band.any():
            self.align = min(self.align, float(cheb[band].min()))


def tracker_for(env) -> Tracker:
    """A fresh :class:`Tracker` for the task of ``env`` (any wrapper of it)."""
    from mv_maniskill.tasks import MVInsertionEnv, MVStackLargeEnv, MVStackSmallEnv

    u = env.unwrapped
    for cls, tracker in (
        (MVStackSmallEnv, StackSmallTracker),
        (MVStackLargeEnv, StackTracker),
        (MVInsertionEnv, InsertionTracker),
    ):
        if isinstance(u, cls):
            return tracker()
    raise ValueError(f"no milestones for {type(u).__name__}")


class ScriptedActor:
    """A scripted policy (``mv_maniskill.scripted``) behind the greedy agent's ``act(obs) -> (a, q)``
    (it reads the simulator, not ``obs``); ``reset(seed)`` as ``scripted.run_episode`` does."""

    def __init__(self, env, policy):
        self.env, self.policy = env, policy

    def reset(self, seed: int) -> None:
        self.policy.reset(seed=seed)

    def act(self, obs):
        return self.policy.act(self.env), np.zeros(1)


def run_episode(env, policy, select, seed: int, trace: bool = False, prefix=None) -> dict:
    """One episode of ``policy`` (``act(select(obs)) -> (actions, q)``, batched; an optional
    ``reset(seed)``) from the reset with ``seed``, its milestones tracked; ``prefix`` (T, 6): actions
    sent before the policy takes over (a demonstration's, replayed), tracked as the policy's steps."""
    from mv_maniskill.interface import TERMINATE

    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    tracker = tracker_for(env)
    tracker.begin(u)
    steps = []
    closed_prev = bool(u.gripper_closed()[0])
    info: dict = {}
    ended = "time limit"
    for t in range(1000):
        closed = bool(u.gripper_closed()[0])
        tracker.update(u, t, closed, closed_prev and not closed)
        closed_prev = closed
        if prefix is not None and t < len(prefix):
            a, q = np.asarray(prefix[t], np.float32), float("nan")
        else:
            a, q = policy.act(select(obs))
            a, q = np.asarray(a[0]), float(q[0])
        if trace:
            tcp = u.agent.tcp_pos[0].cpu().numpy()
            steps.append((t, tcp, tracker.candidates(u), a, q, closed))
        obs, reward, term, trunc, info = env.step(a)
        if a[TERMINATE] > 0.5:
            tracker.hit("terminated", True, t)
            ended = "terminate"
        if term or trunc:
            break
    closed = bool(u.gripper_closed()[0])
    tracker.update(u, t + 1, closed, closed_prev and not closed)  # the state the last step left
    success = bool(info.get("success", False))
    if success:
        tracker.first["success"] = t
    extra = {k: bool(v) for k, v in info.items() if k in ("fixture_in_left_bin", "block_seated")}
    return dict(
        seed=seed,
        first=tracker.first,
        success=success,
        length=t + 1,
        ended=ended,
        align=tracker.align,
        reach=tracker.reach,
        extra=extra,
        trace=steps,
        milestones=tracker.milestones,
    )


def first_missed(e: dict) -> str | None:
    """The first milestone an unsolved episode missed ("all" if it reached every one; None if solved)."""
    if e["success"]:
        return None
    keys = [k for k, _ in e["milestones"] if k != "success"]
    return next((k for k in keys if k not in e["first"]), "all")


def report(eps: list[dict], header: str) -> str:
    """The milestone table of ``eps`` (one policy), the closest alignments and one line per episode."""
    n = len(eps)
    ms = eps[0]["milestones"]
    wins = sum(e["success"] for e in eps)
    out = [f"\n### {header}: {wins}/{n} solved\n"]
    out.append(
        "| milestone | reached | first step (median) | failed episodes stopped here (terminate / time limit) | meaning |"
    )
    out.append("|---|---:|---:|---:|---|")
    stops = [(first_missed(e), e["ended"]) for e in eps]
    for key, meaning in ms:
        steps = [e["first"][key] for e in eps if key in e["first"]]
        med = f"{np.median(steps):.0f}" if steps else "-"
        here = [end for k, end in stops if k == key]
        st = f"{len(here)} ({here.count('terminate')} / {here.count('time limit')})" if here else ""
        out.append(f"| {key} | {len(steps)}/{n} | {med} | {st} | {meaning} |")
    rest = [end for k, end in stops if k == "all"]
    if rest:
        out.append(
            f"| (every milestone, not solved) | | | {len(rest)} ({rest.count('terminate')} / {rest.count('time limit')}) | |"
        )
    lengths = [e["length"] for e in eps]
    ended = sum(e["ended"] == "terminate" for e in eps)
    out.append(
        f"\nmean length {np.mean(lengths):.1f} steps; {ended}/{n} ended by the terminate command, {n - ended} by the time limit"
    )
    extra_keys = sorted({k for e in eps for k in e["extra"]})
    for k in extra_keys:
        out.append(f"{k} at the end: {sum(e['extra'].get(k, False) for e in eps)}/{n}")
    al = np.array([e["align"] for e in eps if np.isfinite(e["align"])]) * 1000
    if len(al):
        q = np.percentile(al, [25, 50, 75])
        out.append(
            f"closest alignment of a held block over its target (mm, max of |dx|, |dy|), {len(al)} episodes "
            f"that held one near it: median {q[1]:.1f} (quartiles {q[0]:.1f}, {q[2]:.1f}); "
            f"{int((al < 4.5).sum())} under 4.5 mm"
        )
    short = [e["reach"] * 100 for e in eps if first_missed(e) == "over_block"]
    if short:
        fin = [r for r in short if np.isfinite(r)]
        out.append(
            f"tool's closest approach to a block (cm, x-y, while at most {OVER_Z * 100:.0f} cm above it) in the "
            f"{len(short)} episodes that stopped before over_block: "
            + (f"median {np.median(fin):.1f} (range {min(fin):.1f}-{max(fin):.1f})" if fin else "-")
            + (f"; {len(short) - len(fin)} never came that low" if len(fin) < len(short) else "")
        )
    out.append(
        "\nseed | solved | steps | ended | first missed | closest alignment mm | closest approach cm"
        " | milestones (first step)"
    )
    for e in eps:
        miss = first_missed(e) or "-"
        a = f"{e['align'] * 1000:.1f}" if np.isfinite(e["align"]) else "-"
        r = f"{e['reach'] * 100:.1f}" if np.isfinite(e["reach"]) else "-"
        firsts = " ".join(f"{k}:{v}" for k, v in e["first"].items())
        out.append(
            f"{e['seed']} | {int(e['success'])} | {e['length']} | {e['ended']} | {miss} | {a} | {r} | {firsts}"
        )
    return "\n".join(out)


def trace_text(e: dict) -> str:
    np.set_printoptions(precision=3, suppress=True)
    out = [f"\nepisode {e['seed']} trace ({e['length']} steps, milestones {e['first']})"]
    out.append("step | tool xyz | blocks xyz | action dx dy dz open close term | Q | closed")
    for t, tcp, blocks, a, q, closed in e["trace"]:
        out.append(
            f"{t:3d} | {tcp} | {np.round(blocks.astype(float), 3).tolist()} | {a} | {q:.3f} | {int(closed)}"
        )
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run",
        type=Path,
        default=None,
        help="run folder (or results/ folder) with checkpoint.pt, or an ensemble folder (ensemble.json)",
    )
    p.add_argument("--task", default=None, help="task id when there is no --run")
    p.add_argument(
        "--policy",
        nargs="+",
        choices=("run", "oracle", "demo", "bc"),
        default=None,
        help="policies to diagnose, each on the same seeds (default: run with --run, else oracle)",
    )
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        help="first episode seed (default: mv-eval's, interface.EVAL_SEED)",
    )
    p.add_argument(
        "--start-back",
        type=int,
        default=None,
        help="start each episode this many steps before the end of a successful demonstration of --demo-dir "
        "(its seed, its actions replayed in a fresh scene), as the reverse curriculum does",
    )
    p.add_argument("--demo-dir", type=Path, default=None, help="demonstrations for --start-back")
    p.add_argument(
        "--cem-iterations", type=int, default=None, help="acting CEM iterations (default: the run's)"
    )
    p.add_argument(
        "--cem-min-std", type=float, default=None, help="acting CEM std floor (default: the run's)"
    )
    p.add_argument(
        "--bc",
        type=Path,
        default=None,
        help="a behaviour clone (scripts/lab/bc_probe.py's .bc.pt) for --policy bc",
    )
    p.add_argument("--trace", type=int, default=0, help="episodes per policy to print step by step")
    p.add_argument(
        "--cem-samples", type=int, default=None, help="acting CEM samples (default: the run's, as mv-eval)"
    )
    args = p.parse_args()
    policies = args.policy or (["run"] if args.run else ["oracle"])
    if (args.start_back is None) != (args.demo_dir is None):
        p.error("--start-back and --demo-dir go together")
    if args.start_back is not None and set(policies) - {"run", "bc"}:
        p.error("--start-back is for --policy run or bc (a scripted policy plans from the initial state)")
    if args.run is None and (args.task is None or "run" in policies):
        p.error("give --run, or --task with --policy oracle/demo")

    from mv_maniskill.envs import make_env
    from mv_maniskill.scripted import make_policy

    env_kwargs: dict = dict(obs_mode="state")
    task = args.task
    if args.run is not None:
        from mv_maniskill.agents.run import load_agent

        cfg, qnet, _, env_steps, _ = load_agent(args.run)
        if task is not None and task != cfg.task:
            p.error(f"--task {task} but the run is on {cfg.task}")
        task = cfg.task
        env_kwargs = dict(
            obs_mode=cfg.obs_mode, cameras=cfg.views, resolution=cfg.resolution, step_penalty=cfg.step_penalty
        )
    starts = None
    if args.start_back is not None:
        from mv_maniskill.data import EpisodeDir
        from mv_maniskill.envs import FRESH_SCENE

        demos = EpisodeDir(args.demo_dir)
        starts = []
        for i in demos.indices():
            ep = demos.read(i, ("action", "seed", "success"))
            if bool(ep["success"]) and len(ep["action"]) > args.start_back:
                starts.append((int(ep["seed"]), ep["action"][: len(ep["action"]) - args.start_back]))
            if len(starts) == args.episodes:
                break
        env_kwargs.update(FRESH_SCENE)  # a replayed prefix matches its recording only in a fresh scene
        print(
            f"starting {args.start_back} steps before the end of {len(starts)} successful demonstrations of {args.demo_dir}"
        )
    print(f"{task}, {args.episodes} episodes from seed {args.seed}, env {env_kwargs}")
    for kind in policies:
        env = make_env(task, **env_kwargs)
        t0 = time.perf_counter()
        if kind == "run":
            from mv_maniskill.agents.collect import QPolicy, select_views
            from mv_maniskill.cli.evaluate import acting_cem

            cem = acting_cem(cfg, args.cem_samples, args.cem_iterations, args.cem_min_std)
            policy = QPolicy(qnet, cem, torch.Generator().manual_seed(0))

            def select(obs):
                batched = {k: v[None] for k, v in obs.items()} if isinstance(obs, dict) else obs[None]
                return select_views(batched, list(range(len(cfg.views))), cfg.uses_depth)

            header = (
                f"{task}, greedy agent {args.run} (encoder {cfg.encoder}, {env_steps} env steps, "
                f"CEM {policy.cem.config.num_samples} samples x {policy.cem.config.iterations} iterations, "
                f"std floor {policy.cem.config.min_std})"
            )
        elif kind == "bc":
            from mv_maniskill.agents.bc import BCPolicy, load_bc
            from mv_maniskill.agents.collect import select_views

            if args.bc is None:
                p.error("--policy bc needs --bc FILE")
            policy = BCPolicy(load_bc(args.bc))

            def select(obs):
                return select_views(obs[None], [0], False)

            header = f"{task}, behaviour clone {args.bc}"
        else:
            policy = ScriptedActor(env, make_policy(task, kind, 1, seed=args.seed))
            header = f"{task}, scripted {kind}"

            def select(obs):
                return obs

        if starts is None:
            eps = [
                run_episode(env, policy, select, args.seed + i, trace=i < args.trace)
                for i in range(args.episodes)
            ]
        else:
            eps = [
                run_episode(env, policy, select, seed, trace=i < args.trace, prefix=prefix)
                for i, (seed, prefix) in enumerate(starts)
            ]
        env.close()
        wall = time.perf_counter() - t0
        where = (
            f"seed {args.seed}"
            if starts is None
            else f"{args.start_back} steps before the end of demonstrations"
        )
        print(report(eps, f"{header}, {len(eps)} episodes from {where}, {wall:.0f} s"), flush=True)
        for e in eps[: args.trace]:
            print(trace_text(e))


if __name__ == "__main__":
    main()
