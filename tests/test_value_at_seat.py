"""``scripts/lab/value_at_seat.py``: its ranking statistic and alignment worked out by hand, and the whole
table on a real Insertion episode read by the shipped Insertion state agent."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "lab"))

from value_at_seat import alignment_mm, auc, main  # noqa: E402

SEED = 5_000_001
"""An Insertion seed the oracle solves (25 steps)."""


def test_auc_is_the_share_of_pairs_a_success_ranks_above_ties_half():
    assert auc(np.array([0.9, 0.2]), np.array([0.5])) == 0.5  # one pair above, one below
    assert auc(np.array([0.9, 0.5]), np.array([0.5])) == 0.75  # one above, one tie
    assert auc(np.array([1.0]), np.array([0.0, 0.1])) == 1.0
    assert np.isnan(auc(np.array([]), np.array([0.3])))


def test_alignment_is_the_block_nearest_the_tool_against_the_fixture_centre():
    state = np.zeros((1, 28), np.float32)
    state[0, 1:4] = [0.0, 0.0, 0.30]  # the tool
    state[0, 4:13] = [0.10, 0.10, 0.05, 0.50, 0.50, 0.05, 0.010, 0.003, 0.25]  # the last block is held
    state[0, 13:16] = [0.004, 0.0, 0.0]  # the fixture
    assert alignment_mm(state)[0] == pytest.approx(6.0, abs=1e-3)  # max(10 - 4, 3 - 0) mm


def test_the_table_reads_a_real_oracle_episode(tmp_path, capsys):
    from mv_maniskill.cli import collect

    demos = tmp_path / "demos"
    collect.main(
        ["--task", "MVInsertion-v1", "--policy", "oracle", "--state", "--episodes", "1"]
        + ["--seed", str(SEED), "--out", str(demos), "--no-progress"]
    )
    capsys.readouterr()
    main(
        ["--run", str(ROOT / "results" / "insertion__state_mlp__offline_cql1"), "--demos", str(demos)]
        + ["--back", "3", "--cem-samples", "16", "--cem-iterations", "2"]
    )
    rows = [r.split(" | ") for r in capsys.readouterr().out.splitlines() if r[:2] in ("1 ", "2 ", "3 ")]
    assert [(r[0], r[1], r[2]) for r in rows] == [(k, "success", "1") for k in "123"]
    # the returns from the last steps: the success reward less the step penalty, then discounted
    # by gamma 0.98 with the penalty for each step before it
    assert [r[3] for r in rows] == [
        "0.995",
        f"{-0.005 + 0.98 * 0.995:.3f}",
        f"{-0.005 + 0.98 * (-0.005 + 0.98 * 0.995):.3f}",
    ]
    # the oracle's block sits in the slot at the end: within the seat's 6.5 mm
    assert float(rows[0][7]) < 6.5
