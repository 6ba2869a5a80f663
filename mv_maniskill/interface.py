"""The paper's agent interface, in one place.

Observation (a Gymnasium ``Dict``; with batched envs every array has the env dimension first):

- ``rgb``: uint8 ``(V, H, W, 3)``, the camera images in the order of :data:`CAMERAS` (or of the
  ``cameras`` option of the task);
- ``depth``: uint16 ``(V, H, W, 1)``, depth in millimetres (only for ``obs_mode="rgb+depth"``);
- ``gripper``: float32 ``(1,)``, 1.0 when the gripper is closed (commanded closed), 0.0 when open.

Nothing else about the state is observed: no joint angles, no object poses, no camera poses.

Action: float32 ``(6,)`` = ``[dx, dy, dz, open, close, terminate]``.
``dx, dy, dz`` in ``[-1, 1]`` are scaled by ``max_step`` metres (end-effector displacement in the
robot base frame), cut where it would leave the workspace box (``mv_maniskill.scene.WORKSPACE_LOW`` /
``WORKSPACE_HIGH``); ``open``, ``close`` and ``terminate`` in ``[0, 1]`` are binary commands, on when
``> 0.5``. Open and close both on (or both off) leaves the gripper as it is. ``terminate`` ends the
episode (``terminated=True``) and success is judged then; a terminating step does not move (its
displacement is ignored), the gripper command still applies.

Reward: ``-step_penalty`` every step, plus 1.0 on the last step of the episode (terminate command or
time limit) if the task is solved then.

The tasks themselves return ManiSkill's own observation layout (``agent`` / ``extra`` holding only the
gripper bit in the visual modes, ``sensor_param``, ``sensor_data`` per camera), so ManiSkill's
wrappers (``FlattenRGBDObservationWrapper``, ``RecordEpisode``) and baselines read them unchanged;
:class:`PaperObservationWrapper` turns that layout into the compact dict above, on CPU or GPU-batched
envs. ``mv_maniskill.envs.make_env`` / ``make_vec_env`` apply it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

CAMERAS: tuple[str, ...] = ("shoulder", "left", "right")
"""The three static, uncalibrated cameras, in observation order."""

ACTION_DIM = 6
ACTION_LOW = (-1.0, -1.0, -1.0, 0.0, 0.0, 0.0)
ACTION_HIGH = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
OPEN, CLOSE, TERMINATE = 3, 4, 5
"""Indices of the binary commands in the action vector."""

DEFAULT_STEP_PENALTY = 0.005
"""Reward paid every step. Chosen together with :data:`DEFAULT_GAMMA` (see there)."""
DEFAULT_GAMMA = 0.98
"""The learner's discount. The paper gives neither number; QT-Opt's grasping used gamma 0.9 and a
penalty of 0.05, which with targets clipped to [0, 1] carry value only about 10 steps back from a
success (``V_k = max(0, -p + gamma V_(k-1))`` is 0 from k = 11 on). The oracle needs 23-25 steps on
these tasks (36-38 at a 5 cm ``max_step``), so we take gamma 0.98 and p 0.005: the oracle's discounted
return from its first state is ``0.98^22 * 0.995 - 0.005 (1 - 0.98^22) / 0.02`` = 0.55 at 23 steps,
and ``tests/test_horizon.py`` checks it is at least 0.3 on every task so that neither number can
change without the other."""
TRAIN_EVAL_SEED = 1_000_000
"""First reset seed of the greedy evaluations during training (plus the run's seed); demonstrations
start at 0, so none of them is an evaluation scene."""
EVAL_SEED = 2_000_000
"""First reset seed of ``mv-eval`` (and ``scripts/lab/greedy_diagnosis.py``) by default: scenes no training
run evaluates on. The reported figures (docs/results.md) use 3,000,000+ (where settings were chosen) and
4,000,000+ (used once per report)."""
DEFAULT_MAX_STEP = 0.1
"""Metres of end-effector displacement per unit of action. 10 cm (it was 5 cm) brings the oracle from
36 to about 23 steps on Stacking I, so every step carries more of the value to learn; small moves stay
possible (the action is continuous), and the oracle's slow final approach is given in metres."""


def camera_indices(names: list[str] | tuple[str, ...], available: tuple[str, ...] = CAMERAS) -> list[int]:
    """Indices of ``names`` in ``available``; raises ``ValueError`` naming the valid cameras."""
    out = []
    for n in names:
        if n not in available:
            raise ValueError(f"unknown camera {n!r}; valid cameras are {', '.join(available)}")
        out.append(available.index(n))
    if len(set(out)) != len(out):
        raise ValueError(f"camera names repeat in {list(names)}")
    if not out:
        raise ValueError(f"no camera given; valid cameras are {', '.join(available)}")
    return out


class PaperObservationWrapper(gym.ObservationWrapper):
    """ManiSkill's visual observation layout -> the paper's ``rgb`` / ``depth`` / ``gripper`` dict.

    Wraps a (batched, torch) ManiSkill env of this package, before ``CPUGymWrapper`` or
    ``ManiSkillVectorEnv`` (as ManiSkill's own observation wrappers go). ``rgb`` stacks each camera's
    image in the task's camera order, ``depth`` (millimetres) becomes uint16 with the renderer's
    negative values cut to 0, ``gripper`` is ``agent/gripper``; ``sensor_param`` (the camera poses)
    and anything else are dropped. State observation modes pass through unchanged. The env's
    observation space is updated the ManiSkill way (``update_obs_space``), so wrappers above it agree.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        base = env.unwrapped
        self.visual = isinstance(base._init_raw_obs, dict) and "sensor_data" in base._init_raw_obs
        if self.visual:
            sensors = base._init_raw_obs["sensor_data"]
            self.cameras = tuple(getattr(base, "cameras", tuple(sensors)))
            base.update_obs_space(self.observation(base._init_raw_obs))
            base.single_observation_space["gripper"] = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
            del base.observation_space  # ManiSkill's cached batched space, rebuilt from the single one

    def observation(self, observation: Any) -> Any:
        if not self.visual:
            return observation
        import torch

        data = observation["sensor_data"]
        obs = dict(
            rgb=torch.stack([data[c]["rgb"] for c in self.cameras], dim=1),
            gripper=observation["agent"]["gripper"],
        )
        if "depth" in data[self.cameras[0]]:
            obs["depth"] = (
                torch.stack([data[c]["depth"] for c in self.cameras], dim=1).clamp(min=0).to(torch.uint16)
            )
        return obs
