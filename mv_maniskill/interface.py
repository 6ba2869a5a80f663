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
"""

from __future__ import annotations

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
"""First reset seed of ``mv-eval`` (and ``scripts/greedy_diagnosis.py``) by default: scenes no training
run evaluates on. The README's reported figures use 3,000,000+ (where settings were chosen) and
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
