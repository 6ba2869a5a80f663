"""Scripted policies that act only through the paper's action interface.

:class:`PickPlaceOracle` reads privileged state (object poses, the tool position) from the unwrapped
env and runs a pick-and-place state machine per env, batched with numpy: move above the object,
descend, close, lift, carry above the target, descend, open, back off, terminate. A task tells the
oracle what to pick and where to put it through ``env.oracle_targets()``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import interface as itf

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


class PickPlaceOracle:
    """Batched privileged pick-and-place policy for the MV tasks (CPU or GPU envs).

    ``act(env)`` returns a (num_envs, 6) float32 paper action; call ``reset(env_mask)`` when envs reset.
    """

    def __init__(self, num_envs: int, config: OracleConfig | None = None):
        self.cfg = config or OracleConfig()
        self.n = num_envs
        self.phase = np.zeros(num_envs, dtype=np.int64)
        self.timer = np.zeros(num_envs, dtype=np.int64)
        self.pick = np.zeros((num_envs, 3))
        self.place = np.zeros((num_envs, 3))
        self.fresh = np.ones(num_envs, dtype=bool)

    def reset(self, mask: np.ndarray | None = None) -> None:
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.phase[mask] = ABOVE_PICK
        self.timer[mask] = 0
        self.fresh[mask] = True

    def _targets(self, env) -> None:
        pick, place = (
            np.asarray(t.cpu().numpy() if hasattr(t, "cpu") else t, dtype=np.float64)
            for t in env.oracle_targets()
        )
        # the pick target is re-read only while approaching, so a block that moves as it is grasped is not chased
        upd = self.phase <= DESCEND_PICK
        self.pick[upd] = pick[upd]
        self.place[:] = place
        self.fresh[:] = False

    def waypoint(self, env) -> np.ndarray:
        """(N, 3) the tool position each env is heading to in its current phase."""
        safe = float(max(env.bin_poses[n][:, 2].max().item() for n in env.bins)) + self.cfg.clearance
        wp = np.empty((self.n, 3))
        wp[:] = self.pick
        above_pick = self.pick.copy()
        above_pick[:, 2] = safe
        above_place = self.place.copy()
        above_place[:, 2] = safe
        place_lo = self.place + np.array([0, 0, self.cfg.place_drop])
        ph = self.phase
        wp[ph == ABOVE_PICK] = above_pick[ph == ABOVE_PICK]
        wp[(ph == DESCEND_PICK) | (ph == CLOSE)] = self.pick[(ph == DESCEND_PICK) | (ph == CLOSE)]
        wp[ph == LIFT] = above_pick[ph == LIFT]
        wp[ph == ABOVE_PLACE] = above_place[ph == ABOVE_PLACE]
        wp[(ph == DESCEND_PLACE) | (ph == OPEN)] = place_lo[(ph == DESCEND_PLACE) | (ph == OPEN)]
        wp[ph >= RETREAT] = above_place[ph >= RETREAT]
        return wp

    def act(self, env) -> np.ndarray:
        env = env.unwrapped
        self._targets(env)
        tcp = env.agent.tcp_pos.cpu().numpy().astype(np.float64)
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
        a[:, :3] = np.clip((wp - tcp) / env.max_step, -1.0, 1.0)
        closing = (self.phase >= CLOSE) & (self.phase < OPEN)
        a[:, itf.CLOSE] = closing
        a[:, itf.OPEN] = ~closing
        a[:, itf.TERMINATE] = self.phase == DONE
        return a
