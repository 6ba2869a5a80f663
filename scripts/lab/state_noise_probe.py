"""How precisely must an image encoder localise? A privileged-state agent acting on noisy positions.

Evaluates a privileged-state run (any ``state_mlp*`` encoder, or an ensemble folder of them; trained
on the true state) while Gaussian noise of std ``sigma`` (m) per coordinate is added to 3-D positions
of its state observation (``--objects``: every position, or only the tool's, the blocks' or the
target's, the last one of the state: Insertion's fixture, Stacking's target block; the offsets from
the tool are recomputed from the noisy positions, so the state stays consistent), either drawn afresh
every step (``--mode step``: frame-to-frame jitter) or once per episode (``--mode episode``: a fixed
bias, as a camera-specific error would be). Prints the greedy success per ``sigma`` with its Wilson
95 % interval. The error an image encoder reaches (``scripts/lab/state_probe.py``) can be read against it.

``--policy oracle`` asks the same of the task itself, where no state agent solves it: the scripted
oracle (closed loop, 100 % on every task) acting on noisy estimates of one object at a time: the
block it moves (``--objects held``: its pick target and, while carrying, the in-hand offset it
corrects for), its target (``place``: the slot or the block to stack on) or both, each 3-D
position off by Gaussian noise of std ``sigma`` per coordinate, per episode or per step.

    python scripts/lab/state_noise_probe.py --run results/stack_large__state_mlp__offline_cql1 --sigmas 0 0.01 0.02
    python scripts/lab/state_noise_probe.py --run results/insertion__state_mlp_rel_sorted__recipe_ensemble5 --objects target --sigmas 0 0.002 0.004
    python scripts/lab/state_noise_probe.py --policy oracle --task MVInsertion-v1 --objects held --sigmas 0 0.002 0.004
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill.agents.collect import QPolicy, select_views
from mv_maniskill.agents.pretrain import state_positions
from mv_maniskill.agents.run import load_agent
from mv_maniskill.cli.evaluate import acting_cem, wilson_interval

RUN_OBJECTS = ("all", "tool", "blocks", "target")
"""What ``--policy run`` may make noisy: every position, the tool's (the first), the blocks' (those
between) or the target's (the last)."""


def noisy_rows(objects: str, n_pos: int) -> np.ndarray:
    """A (P, 1) mask of the positions of a P-position state that ``objects`` (:data:`RUN_OBJECTS`) names."""
    if n_pos < 3:
        raise ValueError(f"a state of {n_pos} positions has no tool, blocks and target to tell apart")
    rows = {
        "all": slice(0, n_pos),
        "tool": slice(0, 1),
        "blocks": slice(1, n_pos - 1),
        "target": slice(n_pos - 1, n_pos),
    }
    mask = np.zeros((n_pos, 1))
    mask[rows[objects]] = 1.0
    return mask


def noisy(state: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``state`` (1, D) with ``noise`` (P, 3) added to its P positions and the tool offsets recomputed."""
    pos = state_positions(state)[0] + noise
    return np.concatenate([state[0, :1], pos.reshape(-1), (pos[1:] - pos[0]).reshape(-1)])[None]


HEADER = "| sigma (mm) | success | Wilson 95 % | mean length |\n|---:|---:|---:|---:|"


def print_row(sigma: float, wins: int, lengths: list[int], t0: float) -> None:
    """One table row: ``wins`` of ``len(lengths)`` episodes at noise ``sigma`` (m), started at ``t0``."""
    n = len(lengths)
    lo, hi = wilson_interval(wins, n)
    print(
        f"| {1000 * sigma:g} | {100 * wins / n:.1f} % | {100 * lo:.1f}-{100 * hi:.1f} | "
        f"{np.mean(lengths):.1f} |  ({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )


class NoisySolution:
    """A task's :class:`~mv_maniskill.scripted.solutions.Solution` read through noisy estimates: what
    ``held`` and/or ``place`` return is off by Gaussian noise of std ``sigma`` (m) per coordinate,
    drawn at each episode's start (``mode="episode"``) or on every read (``"step"``)."""

    def __init__(self, inner, sigma: float, mode: str, objects: str, rng: np.random.Generator):
        self.inner, self.sigma, self.mode, self.rng = inner, sigma, mode, rng
        self.noisy = {"held": objects in ("held", "both"), "place": objects in ("place", "both")}
        self.bias = {k: np.zeros((1, 3)) for k in self.noisy}

    def begin(self, env, mask) -> None:
        self.inner.begin(env, mask)
        n = len(np.asarray(mask))
        self.bias = {k: self.rng.normal(0.0, self.sigma, (n, 3)) for k in self.noisy}

    def _read(self, key: str, value: torch.Tensor) -> torch.Tensor:
        if not self.noisy[key]:
            return value
        noise = self.bias[key] if self.mode == "episode" else self.rng.normal(0.0, self.sigma, value.shape)
        return value + torch.as_tensor(noise, dtype=value.dtype, device=value.device)

    def held(self, env) -> torch.Tensor:
        return self._read("held", self.inner.held(env))

    def place(self, env) -> torch.Tensor:
        return self._read("place", self.inner.place(env))


def oracle_rows(args) -> None:
    """The success of the scripted oracle reading noisy estimates, one row per ``sigma``."""
    from mv_maniskill.scripted import make_policy, run_episode
    from mv_maniskill.scripted.solutions import solution_for

    env = gym.make(args.task, obs_mode="state")
    print(
        f"{args.task}, the oracle with noisy {args.objects} estimates, noise per {args.mode}, "
        f"{args.episodes} episodes per sigma from seed {args.seed}"
    )
    print(HEADER)
    for sigma in args.sigmas:
        rng = np.random.default_rng(args.seed)
        wins, lengths, t0 = 0, [], time.perf_counter()
        for k in range(args.episodes):
            policy = make_policy(args.task, "oracle")
            policy.solution = NoisySolution(solution_for(env), sigma, args.mode, args.objects, rng)
            ep = run_episode(env, policy, args.seed + k)
            wins += int(ep.success)
            lengths.append(len(ep))
        print_row(sigma, wins, lengths, t0)
    env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", choices=["run", "oracle"], default="run")
    p.add_argument("--run", help="a state_mlp run folder (--policy run)")
    p.add_argument("--task", help="the task of --policy oracle")
    p.add_argument(
        "--objects",
        choices=["held", "place", "both", *RUN_OBJECTS],
        default=None,
        help="which estimates are noisy; --policy oracle: held, place or both (default both); "
        f"--policy run: {', '.join(RUN_OBJECTS)} (default all)",
    )
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.03])
    p.add_argument("--mode", choices=["step", "episode"], default="episode")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=6_000_000, help="first reset seed (one per episode)")
    p.add_argument("--cem-samples", type=int, default=64)
    p.add_argument(
        "--cem-iterations", type=int, default=None, help="acting CEM iterations (default: the run's)"
    )
    p.add_argument(
        "--cem-min-std", type=float, default=None, help="acting CEM std floor (default: the run's)"
    )
    args = p.parse_args()
    valid = ("held", "place", "both") if args.policy == "oracle" else RUN_OBJECTS
    args.objects = args.objects or valid[-1 if args.policy == "oracle" else 0]
    if args.objects not in valid:
        raise SystemExit(
            f"error: --policy {args.policy} takes --objects {', '.join(valid)}, not {args.objects}"
        )
    torch.set_num_threads(1)
    if args.policy == "oracle":
        if args.task is None:
            raise SystemExit("error: --policy oracle needs --task")
        return oracle_rows(args)
    if args.run is None:
        raise SystemExit("error: --policy run needs --run (a state_mlp run folder)")
    try:
        tcfg, qnet, _, _, members = load_agent(args.run)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    if not tcfg.encoder.startswith("state_mlp"):
        raise SystemExit(f"error: {args.run} is a {tcfg.encoder} run; this probe needs a state_mlp* run")
    cem = acting_cem(tcfg, args.cem_samples, args.cem_iterations, args.cem_min_std)
    env = gym.make(tcfg.task, obs_mode="state")
    c = cem.config
    print(
        f"{tcfg.task}, {args.run} ({len(members)} member{'s' * (len(members) > 1)}), noise on {args.objects} "
        f"per {args.mode}, {args.episodes} episodes per sigma from seed {args.seed}, "
        f"CEM {c.num_samples} x {c.iterations}, std floor {c.min_std:g}"
    )
    print(HEADER)
    for sigma in args.sigmas:
        rng = np.random.default_rng(args.seed)
        policy = QPolicy(qnet, cem, torch.Generator().manual_seed(0))
        wins, lengths, t0 = 0, [], time.perf_counter()
        for k in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + k)
            state = select_views(obs, [], False)["state"]
            n_pos = state_positions(state).shape[1]
            rows = noisy_rows(args.objects, n_pos)
            bias = rng.normal(0, sigma, (n_pos, 3))
            steps, done = 0, False
            while not done:
                noise = rows * (bias if args.mode == "episode" else rng.normal(0, sigma, (n_pos, 3)))
                s = noisy(state, noise).astype(np.float32)
                action, _ = policy.act({"state": s, "gripper": s[:, :1].copy()})
                obs, _, term, trunc, info = env.step(torch.as_tensor(action))
                state = select_views(obs, [], False)["state"]
                steps, done = steps + 1, bool(term) or bool(trunc)
            wins += int(bool(info["success"]))
            lengths.append(steps)
        print_row(sigma, wins, lengths, t0)
    env.close()


if __name__ == "__main__":
    main()
