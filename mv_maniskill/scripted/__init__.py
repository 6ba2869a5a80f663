"""Scripted policies, kept apart from the tasks: the privileged pick-and-place oracle, the noisy
demonstrator built on it (:mod:`.oracle`), and what they do on each task (:mod:`.solutions`).

    policy = make_policy("MVStackLarge-v1", "demo", num_envs=1, seed=0)
    episode = run_episode(gym.make("MVStackLarge-v1", obs_mode="state"), policy, seed=0)
"""

from .oracle import (
    LIFT,
    PHASE_NAMES,
    TASK_ORACLE_CONFIGS,
    DemoConfig,
    DemoPolicy,
    Episode,
    OracleConfig,
    PickPlaceOracle,
    PolicyKind,
    make_policy,
    policy_settings,
    run_episode,
)
from .solutions import SOLUTIONS, Solution, freest_block, solution_for

__all__ = [
    "LIFT",
    "PHASE_NAMES",
    "SOLUTIONS",
    "TASK_ORACLE_CONFIGS",
    "DemoConfig",
    "DemoPolicy",
    "Episode",
    "OracleConfig",
    "PickPlaceOracle",
    "PolicyKind",
    "Solution",
    "freest_block",
    "make_policy",
    "policy_settings",
    "run_episode",
    "solution_for",
]
