"""``scripts/gpu_smoke.py`` on the CPU backend (one env): every check it can run there passes, on the
real simulator, so the script a GPU day depends on is known to work before a GPU is lent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.heavy
def test_gpu_smoke_checks_pass_on_the_cpu_backend(tmp_path):
    out = tmp_path / "smoke.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "gpu_smoke.py"), "--sim", "cpu", "--num-envs", "1"]
    cmd += ["--big-envs", "0", "--tasks", "MVStackLarge-v1", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    checks = {c["check"]: c for c in report["checks"]}
    ran = {k for k, c in checks.items() if c["ok"] is not None}
    assert {"backend", "obs", "colours", "tracking", "teleported_stack", "oracle", "final_frame"} <= ran
    assert all(c["ok"] for k, c in checks.items() if k in ran)
    assert checks["partial_reset"]["ok"] is None  # one env: nothing to compare with
    assert checks["backend"]["render_cuda"] is False
    # the CPU controller solves IK fully: 2 cm commands land within 1 mm per axis
    assert max(checks["tracking"]["max_error_m_per_axis"]) < 1e-3
    assert checks["teleported_stack"]["success_envs"] == [0]
    assert checks["colours"]["share"] >= 0.9 and checks["colours"]["samples"] == 6  # 2 blocks x 3 views
    assert checks["oracle"]["cpu"] >= 2 / 3


def test_colour_test_tells_a_block_from_the_bins_and_the_other_colour():
    sys.path.insert(0, str(ROOT / "scripts"))
    from gpu_smoke import shows_colour

    from mv_maniskill import scene as sc

    blue, orange = np.array([81, 133, 220]), np.array([230, 120, 20])
    tan, grey = np.array([176, 156, 133]), np.array([200, 200, 200])  # measured bin and floor pixels
    assert shows_colour(blue, sc.BLUE) and shows_colour(orange, sc.ORANGE)
    assert not shows_colour(blue, sc.ORANGE) and not shows_colour(orange, sc.BLUE)
    assert not any(shows_colour(p, c) for p in (tan, grey) for c in (sc.BLUE, sc.ORANGE))
