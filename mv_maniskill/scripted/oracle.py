"""Scripted policies that act only through the paper's action interface.

:class:`PickPlaceOracle` reads privileged state (object poses, the tool position) from the unwrapped
env and runs a pick-and-place state machine per env, batched with numpy: move above the object,
descend, close, lift, carry above the target, descend, open, back off, terminate. What to pick and
where to put it on each task is the task's :class:`~mv_maniskill.scripted.solutions.Solution`
(chosen from the env on the first step, or given); the grip point it reports while carrying lets the
oracle correct the place target for where the object sits in the hand.

:class:`DemoPolicy` is the oracle with the errors of a sub-optimal demonstrator (a place error fixed
per episode, a pick error, missed grasps, drops on the way, early releases, per-step action noise).
Its default setting solves about a fifth of the Insertion episodes (the paper's demonstration level)
and about two fifths of the stacking episodes. :func:`make_policy` builds
either for a task, and :func:`run_episode` rolls one out.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from .. import interface as itf
from ..data import episode_arrays
from .solutions import Solution, solution_for

# phases
ABOVE_PICK, DESCEND_PICK, CLOSE, LIFT, ABOVE_PLACE, DESCEND_PLACE, OPEN, RETREAT, DONE = range(9)
PHASE_NAMES = (
    "above_pick",
    "descend_pick",
    "close",
    "lift",
    "above_place",
    "descend_place",
    "open",
    "retreat",
    "done",
)
MAX_HELD_OFFSET = 0.02
"""Largest in-hand offset (m) the oracle corrects for; a bigger one means the object is not in the hand."""


@dataclass
class OracleConfig:
    """Settings of the scripted pick-and-place policy."""

    tol: float = 0.004
    """Distance (m) at which a waypoint counts as reached."""
    clearance: float = 0.20
    """Height (m) above the higher bin floor for carrying moves."""
    grip_wait: int = 2
    """Steps to hold still after closing or opening the gripper."""
    place_drop: float = 0.003
    """The object is released this far (m) above its target position."""
    max_phase_steps: int = 25
    """A phase that has not reached its waypoint after this many steps moves on anyway."""
    final_height: float = 0.03
    """Height (m) above a pick or place target within which the descent slows down."""
    final_speed: float = 0.015
    """Largest displacement (m per step) in that last part of a descent: a fast
    stop there overshoots, and a block gripped off-centre swings in the fingers."""


TASK_ORACLE_CONFIGS: dict[str, OracleConfig] = {
    # 4.5 mm of clearance a side: reach the waypoints to 2 mm before moving on
    "MVInsertion-v1": OracleConfig(tol=0.002),
}
"""Oracle settings that differ from :class:`OracleConfig`'s defaults, per task."""


def _np(t) -> np.ndarray:
    return np.asarray(t.cpu().numpy() if hasattr(t, "cpu") else t, dtype=np.float64)


class PickPlaceOracle:
    """Batched privileged pick-and-place policy for the MV tasks (CPU or GPU envs).

    ``act(env)`` returns a (num_envs, 6) float32 paper action; call ``reset(env_mask)`` when envs reset.
    ``solution``: the task's :class:`~mv_maniskill.scripted.solutions.Solution`; default the one of the
    env it first acts on.
    """

    def __init__(self, num_envs: int, config: OracleConfig | None = None, solution: Solution | None = None):
        self.cfg = config or OracleConfig()
        self.solution = solution
        self.n = num_envs
        self.phase = np.zeros(num_envs, dtype=np.int64)
        self.timer = np.zeros(num_envs, dtype=np.int64)
        self.pick = np.zeros((num_envs, 3))
        self.place = np.zeros((num_envs, 3))
        self.held_offset = np.zeros((num_envs, 3))
        self.fresh = np.ones(num_envs, dtype=bool)

    def reset(self, mask: np.ndarray | None = None, seed: int | None = None) -> None:
        """Start new episodes in the envs of ``mask`` (all by default); ``seed`` is for noisy subclasses."""
        mask = self._mask(mask)
        self.phase[mask] = ABOVE_PICK
        self.timer[mask] = 0
        self.held_offset[mask] = 0.0
        self.fresh[mask] = True

    def _mask(self, mask) -> np.ndarray:
        return np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)

    def _targets(self, env, tcp: np.ndarray) -> None:
        if self.solution is None:
            self.solution = solution_for(env)
        if self.fresh.any():
            self.solution.begin(env, self.fresh)
        held = _np(self.solution.held(env))
        # the pick target is re-read only while approaching, so a block that moves as it is grasped is not chased
        upd = self.phase <= DESCEND_PICK
        self.pick[upd] = held[upd]
        self.place[:] = _np(self.solution.place(env))
        # while carrying, aim the held object (not the tool) at the target
        carrying = (self.phase >= LIFT) & (self.phase <= DESCEND_PLACE)
        off = tcp - held
        off[:, 2] = 0.0
        ok = carrying & (np.abs(off).max(axis=1) < MAX_HELD_OFFSET)
        self.held_offset[ok] = off[ok]
        self.place += self.held_offset
        self.fresh[:] = False

    def waypoint(self, env) -> np.ndarray:
        """(N, 3) the tool position each env is heading to in its current phase."""
        safe = float(max(env.bin_poses[n][:, 2].max().item() for n in env.bins)) + self.cfg.clearance
        wp = np.empty((self.n, 3))
        wp[:] = self.pick
        above_pick = self.pick.copy()
        above_pick[:, 2] = safe
        above_place = self.place.copy()
        above_place[:, 2] = np.maximum(safe, self.place[:, 2])
        place_lo = self.place + np.array([0, 0, self.cfg.place_drop])
        ph = self.phase
        wp[ph == ABOVE_PICK] = above_pick[ph == ABOVE_PICK]
        wp[(ph == DESCEND_PICK) | (ph == CLOSE)] = self.pick[(ph == DESCEND_PICK) | (ph == CLOSE)]
        wp[ph == LIFT] = above_pick[ph == LIFT]
        wp[ph == ABOVE_PLACE] = above_place[ph == ABOVE_PLACE]
        wp[(ph == DESCEND_PLACE) | (ph == OPEN)] = place_lo[(ph == DESCEND_PLACE) | (ph == OPEN)]
        wp[ph >= RETREAT] = above_place[ph >= RETREAT]
        return wp

    def _displacement(self, wp: np.ndarray, tcp: np.ndarray, max_step: float) -> np.ndarray:
        d = np.clip((wp - tcp) / max_step, -1.0, 1.0)
        descending = np.isin(self.phase, (DESCEND_PICK, DESCEND_PLACE))
        slow = descending & (tcp[:, 2] - wp[:, 2] < self.cfg.final_height + max_step)
        # the step that would enter the last final_height metres is cut to end at its top
        room = np.maximum(tcp[:, 2] - wp[:, 2] - self.cfg.final_height, 0.0) / max_step
        lim = np.where(slow, np.maximum(self.cfg.final_speed / max_step, room), 1.0)[:, None]
        return np.clip(d, -lim, lim)

    def act(self, env) -> np.ndarray:
        env = env.unwrapped
        tcp = _np(env.agent.tcp_pos)
        self._targets(env, tcp)
        wp = self.waypoint(env)
        err = wp - tcp
        dist = np.linalg.norm(err, axis=1)
        reached = dist < self.cfg.tol
        self.timer += 1
        waiting = (self.phase == CLOSE) | (self.phase == OPEN)
        advance = np.where(
            waiting, self.timer > self.cfg.grip_wait, reached | (self.timer > self.cfg.max_phase_steps)
        )
        # the retreat only needs to clear the released object
        advance |= (self.phase == RETREAT) & (tcp[:, 2] > self.place[:, 2] + 0.06)
        self.phase = np.where(advance & (self.phase < DONE), self.phase + 1, self.phase)
        self.timer[advance] = 0
        wp = self.waypoint(env)
        a = np.zeros((self.n, itf.ACTION_DIM), dtype=np.float32)
        a[:, :3] = self._displacement(wp, tcp, env.max_step)
        closing = (self.phase >= CLOSE) & (self.phase < OPEN)
        a[:, itf.CLOSE] = closing
        a[:, itf.OPEN] = ~closing
        a[:, itf.TERMINATE] = self.phase == DONE
        return a


@dataclass
class DemoConfig:
    """Errors the demonstration policy adds to the oracle (all zero = the oracle)."""

    place_xy_std: float = 0.004
    """Std (m) of a place error in x and y, drawn once per episode: the demonstrator misjudges where the
    target is (Insertion leaves 4.5 mm a side)."""
    pick_xy_std: float = 0.003
    """Std (m) of a pick error in x and y, drawn once per episode."""
    miss_grasp_prob: float = 0.25
    """Chance per episode that the gripper closes above the object instead of around it."""
    miss_grasp_height: tuple[float, float] = (0.05, 0.08)
    """Range (m) of the height above the grip point at which a missed grasp closes (uniform)."""
    drop_prob: float = 0.5
    """Chance per episode that the object slips out on the way: the gripper opens at a uniformly random
    point of the carry between the bins."""
    early_release_prob: float = 0.2
    """Chance per episode that the object is let go above its target instead of on it."""
    early_release_height: tuple[float, float] = (0.04, 0.12)
    """Range (m) of the height above the target at which an early release happens (uniform)."""
    action_noise: float = 0.05
    """Std of Gaussian noise added to each displacement action (in action units; 1 = ``max_step``),
    scaled down with the move near a waypoint (by ``max(|move|, 0.1)``) so that waypoints stay reachable."""
    place_rejudge_prob: float = 0.0
    """Chance per episode that the demonstrator judges the target again as it starts to descend onto it:
    a fresh place error (x and y, the same std) replaces the first one, so the episode moves the held
    object sideways over the target by the difference. The error it places with has the same
    distribution either way, so the demonstrator succeeds as often; its data then hold corrections over
    the target (DART's point: a learner sees recoveries only where the demonstrator makes them). 0 draws
    nothing, so earlier seeds give the same episodes."""

    def check(self) -> None:
        """Raise ``ValueError`` (one line) for settings that make no sense; :class:`DemoPolicy` calls it."""
        for name in ("place_xy_std", "pick_xy_std", "action_noise"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("miss_grasp_prob", "drop_prob", "early_release_prob", "place_rejudge_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        for name in ("miss_grasp", "early_release"):
            lo, hi = getattr(self, f"{name}_height")
            if not 0.0 <= lo <= hi:
                raise ValueError(f"{name}_height must be (low, high) with 0 <= low <= high, got {(lo, hi)!r}")


class DemoPolicy(PickPlaceOracle):
    """The oracle with a sub-optimal demonstrator's errors (:class:`DemoConfig`), drawn from a seeded
    numpy Generator; ``reset(mask, seed=s)`` re-seeds it so an episode's errors depend on ``s`` only."""

    def __init__(
        self,
        num_envs: int,
        noise: DemoConfig | None = None,
        config: OracleConfig | None = None,
        seed: int | None = None,
    ):
        super().__init__(num_envs, config)
        self.noise = noise or DemoConfig()
        self.noise.check()
        self.rng = np.random.default_rng(seed)
        self.pick_err = np.zeros((num_envs, 3))
        self.place_err = np.zeros((num_envs, 3))
        self.rejudged_err = np.full((num_envs, 2), np.nan)
        """The place error (x, y) from the descent's second step on (its first step still aims by the first
        error), NaN where the episode keeps its first one."""
        self.drop_at = np.full(num_envs, np.inf)
        self.carry_from = np.zeros((num_envs, 2))

    def reset(self, mask: np.ndarray | None = None, seed: int | None = None) -> None:
        super().reset(mask)
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        mask = self._mask(mask)
        b, nz = int(mask.sum()), self.noise
        self.pick_err[mask] = 0.0
        self.place_err[mask] = 0.0
        self.pick_err[mask, :2] = self.rng.normal(0.0, 1.0, (b, 2)) * nz.pick_xy_std
        self.place_err[mask, :2] = self.rng.normal(0.0, 1.0, (b, 2)) * nz.place_xy_std
        miss = self.rng.random(b) < nz.miss_grasp_prob
        self.pick_err[mask, 2] = np.where(miss, self.rng.uniform(*nz.miss_grasp_height, b), 0.0)
        early = self.rng.random(b) < nz.early_release_prob
        self.place_err[mask, 2] = np.where(early, self.rng.uniform(*nz.early_release_height, b), 0.0)
        drop = self.rng.random(b) < nz.drop_prob
        self.drop_at[mask] = np.where(drop, self.rng.uniform(0.0, 1.0, b), np.inf)
        self.rejudged_err[mask] = np.nan
        if nz.place_rejudge_prob > 0:  # drawn last and only then, so the draws above keep their values
            again = self.rng.random(b) < nz.place_rejudge_prob
            err = self.rng.normal(0.0, 1.0, (b, 2)) * nz.place_xy_std
            self.rejudged_err[mask] = np.where(again[:, None], err, np.nan)

    def _targets(self, env, tcp: np.ndarray) -> None:
        super()._targets(env, tcp)
        approaching = self.phase <= DESCEND_PICK  # the oracle re-read these pick targets just now
        self.pick[approaching] += self.pick_err[approaching]
        err = self.place_err.copy()
        again = (self.phase >= DESCEND_PLACE) & ~np.isnan(self.rejudged_err[:, 0])
        err[again, :2] = self.rejudged_err[again]
        self.place += err

    def act(self, env) -> np.ndarray:
        a = super().act(env)
        tcp = _np(env.unwrapped.agent.tcp_pos)[:, :2]
        lifting = self.phase <= LIFT
        self.carry_from[lifting] = tcp[lifting]
        # fraction of the way from where the carry started to above the place target
        total = np.linalg.norm(self.place[:, :2] - self.carry_from, axis=1)
        done = 1.0 - np.linalg.norm(self.place[:, :2] - tcp, axis=1) / np.maximum(total, 1e-6)
        drop = (self.phase == ABOVE_PLACE) & (done >= self.drop_at)
        self.phase[drop] = OPEN
        self.timer[drop] = 0
        a[drop, :3] = 0.0
        a[drop, itf.OPEN] = 1.0
        a[drop, itf.CLOSE] = 0.0
        return a

    def _displacement(self, wp: np.ndarray, tcp: np.ndarray, max_step: float) -> np.ndarray:
        d = super()._displacement(wp, tcp, max_step)
        scale = np.maximum(np.abs(d), 0.1) * self.noise.action_noise
        return np.clip(d + self.rng.normal(0.0, 1.0, wp.shape) * scale, -1.0, 1.0)


PolicyKind = Literal["oracle", "demo"]

LATER_NOISE_SETTINGS: dict[str, Any] = {"place_rejudge_prob": 0.0}
""":class:`DemoConfig` settings that episode folders recorded before them do not name, with the value
that changes nothing."""


def make_policy(
    task: str,
    kind: PolicyKind = "oracle",
    num_envs: int = 1,
    noise: DemoConfig | None = None,
    seed: int | None = None,
    oracle: OracleConfig | None = None,
) -> PickPlaceOracle:
    """The scripted policy ``kind`` for ``task`` (oracle settings from :data:`TASK_ORACLE_CONFIGS`
    unless ``oracle`` is given; ``noise`` and ``seed`` are for ``kind="demo"``)."""
    from ..tasks import check_task

    check_task(task)
    cfg = replace(oracle or TASK_ORACLE_CONFIGS.get(task, OracleConfig()))
    if kind == "oracle":
        return PickPlaceOracle(num_envs, cfg)
    if kind == "demo":
        return DemoPolicy(num_envs, noise, cfg, seed)
    raise ValueError(f"unknown policy kind {kind!r}; choose oracle or demo")


def policy_settings(policy: PickPlaceOracle) -> dict[str, Any]:
    """JSON-able description of a scripted policy (for dataset metadata). A setting added after folders
    were recorded (:data:`LATER_NOISE_SETTINGS`) is left out at its default value, which records no
    change, so those folders' metadata still match and they can be resumed."""
    out: dict[str, Any] = {"kind": "demo" if isinstance(policy, DemoPolicy) else "oracle"}
    out["oracle"] = asdict(policy.cfg)
    if isinstance(policy, DemoPolicy):
        noise = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(policy.noise).items()}
        out["noise"] = {k: v for k, v in noise.items() if LATER_NOISE_SETTINGS.get(k, object()) != v}
    return out


def _first(x) -> np.ndarray:
    """Drop the env dimension of a batched ManiSkill tensor; numpy values (from ``CPUGymWrapper``) are
    already unbatched."""
    if hasattr(x, "cpu"):
        a = x.cpu().numpy()
        return a[0] if a.ndim else a
    return np.asarray(x)


def _keep_obs(obs) -> dict[str, np.ndarray]:
    """One env's observation as numpy; a flat state observation (gripper bit first) becomes a dict."""
    if isinstance(obs, dict):
        return {k: _first(v) for k, v in obs.items()}
    state = _first(obs).astype(np.float32)
    return {"state": state, "gripper": state[:1].copy()}


@dataclass
class Episode:
    """One rolled-out episode: per-step arrays (numpy, env dimension removed) and its outcome."""

    observations: list[dict[str, np.ndarray]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    success: bool = False
    seed: int = 0
    wall_s: float = 0.0

    def __len__(self) -> int:
        return len(self.actions)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The episode in the :mod:`mv_maniskill.data` format (recorded with ``record=True``; state
        episodes, ``obs_mode="state"``, for the state_mlp diagnosis)."""
        return episode_arrays(
            self.observations,
            self.actions,
            self.rewards,
            self.terminated,
            self.truncated,
            self.success,
            self.seed,
        )


def run_episode(
    env, policy: PickPlaceOracle, seed: int, record: bool = False, max_steps: int = 1000
) -> Episode:
    """Reset ``env`` (a single ManiSkill env from ``gym.make``) with ``seed``, run ``policy`` until the
    episode ends, and return it (observations only when ``record``)."""
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    ep = Episode(seed=seed)
    keep = _keep_obs if record else (lambda o: {})
    if record:
        ep.observations.append(keep(obs))
    info: dict = {}
    for _ in range(max_steps):
        a = policy.act(env)[0]
        obs, r, te, tr, info = env.step(a)
        ep.actions.append(a)
        ep.rewards.append(float(_first(r)))
        ep.terminated.append(bool(_first(te)))
        ep.truncated.append(bool(_first(tr)))
        if record:
            ep.observations.append(keep(obs))
        if ep.terminated[-1] or ep.truncated[-1]:
            break
    ep.success = bool(_first(info["success"]))
    ep.wall_s = time.perf_counter() - t0
    return ep
