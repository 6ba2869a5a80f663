"""``scripts/lab/greedy_diagnosis.py``'s milestone tracker on the real simulator: the oracle's solved Insertion
episode reaches every milestone in order, a do-nothing policy reaches none."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "lab"))

from greedy_diagnosis import ScriptedActor, first_missed, report, run_episode  # noqa: E402

SEED = 5_000_001
"""An Insertion seed the oracle solves (25 steps)."""


@pytest.fixture(scope="module")
def env():
    from mv_maniskill.envs import make_env

    e = make_env("MVInsertion-v1", obs_mode="state")
    yield e
    e.close()


def test_oracle_reaches_every_insertion_milestone_in_order(env):
    from mv_maniskill.scripted import make_policy

    policy = ScriptedActor(env, make_policy("MVInsertion-v1", "oracle"))
    e = run_episode(env, policy, lambda obs: obs, SEED)
    keys = [k for k, _ in e["milestones"]]
    assert e["success"] and first_missed(e) is None
    assert list(e["first"]) == keys  # every milestone, first reached in the listed order
    steps = [e["first"][k] for k in keys]
    assert steps == sorted(steps)
    assert e["align"] < 0.002  # the oracle reaches its waypoints to 2 mm
    assert "| success | 1/1 |" in report([e], "oracle")


class DoNothing:
    """Holds still with the gripper open until the time limit."""

    def act(self, obs):
        return np.array([[0, 0, 0, 1, 0, 0]], np.float32), np.zeros(1)


def test_do_nothing_reaches_no_milestone(env):
    e = run_episode(env, DoNothing(), lambda obs: obs, SEED)
    assert e["first"] == {} and not e["success"]
    assert first_missed(e) == "over_block" and e["ended"] == "time limit"
    assert e["length"] == env.unwrapped.max_episode_steps
