"""The env's speed work changes no episode: the oracle's and the demonstrator's episodes on every task,
step by step (actions, rewards, terminations, state observations, every ``info`` entry, the camera
mounts' poses), equal those recorded from commit 61c05c6 (tests/data/episodes_61c05c6.npz;
tests/episode_record.py says how it was made). Flags and counts must be equal; numbers equal to
1e-6, since another CPU's torch kernels may round the last bit otherwise (on the AMD EPYC that
recorded them they are equal bit for bit)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from episode_record import record_task

from mv_maniskill import TASKS

REFERENCE = Path(__file__).parent / "data" / "episodes_61c05c6.npz"


@pytest.mark.parametrize("task", TASKS)
def test_episodes_equal_the_base_commits(task):
    with np.load(REFERENCE) as ref:
        want = {k: ref[k] for k in ref.files if k.startswith(f"{task}/")}
    got = record_task(task)
    assert sorted(got) == sorted(want)

    def same(a: np.ndarray, b: np.ndarray) -> bool:
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        if np.issubdtype(a.dtype, np.floating):
            return bool(np.allclose(a, b, rtol=1e-6, atol=1e-6, equal_nan=True))
        return a.tobytes() == b.tobytes()

    diff = [k for k in want if not same(got[k], want[k])]
    assert not diff, f"{len(diff)} arrays differ from the base commit's, first: {diff[:5]}"
