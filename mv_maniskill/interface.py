"""The paper's agent interface, in one place.

Observation (a Gymnasium ``Dict``; with batched envs every array has the env dimension first):

- ``rgb``: uint8 ``(V, H, W, 3)``, the camera images in the order of :data:`CAMERAS` (or of the
  ``cameras`` option of the task);
- ``depth``: uint16 ``(V, H, W, 1)``, depth in millimetres (only for ``obs_mode="rgb+depth"``);
- ``gripper``: float32 ``(1,)``, 1.0 when the gripper is closed (commanded closed), 0.0 when open.

Nothing else about the state is observed: no joint angles, no object poses, no camera poses.

Action: float32 ``(6,)`` = ``[dx, dy, dz, open, close, terminate]``.
``dx, dy, dz`` in ``[-1, 1]`` are scaled by ``max_step`` metres (end-effector displacement in the
robot base frame); ``open``, ``close`` and ``terminate`` in ``[0, 1]`` are binary commands, on when
``> 0.5``. Open and close both on (or both off) leaves the gripper as it is. ``terminate`` ends the
episode (``terminated=True``) and success is judged then.

Reward: ``-step_penalty`` every step, plus 1.0 on the last step of the episode (terminate command or
time limit) if the task is solved then.
"""

from __future__ import annotations

CAMERAS: tuple[str, ...] = ("shoulder", "left", "right")
"""The three static, uncalibrated cameras, in observation order."""

ACTION_DIM = 6
ACTION_LOW = (-1.0, -1.0, -1.0, 0.0, 0.0, 0.0)
ACTION_HIGH = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
OPEN, CLOSE, TERMINATE = 3, 4, 5
"""Indices of the binary commands in the action vector."""

DEFAULT_STEP_PENALTY = 0.05
DEFAULT_MAX_STEP = 0.05
"""Metres of end-effector displacement per unit of action."""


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
