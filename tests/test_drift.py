"""Camera drift beyond training: the noise really moves the cameras, and mv-drift sweeps it."""

import csv

import numpy as np
import pytest

from mv_maniskill.agents.trainer import TrainConfig
from mv_maniskill.envs import make_envs
from mv_maniskill.framing import episode_cameras
from mv_maniskill.interface import CAMERAS

TASK = "MVStackLarge-v1"


def centres(extrinsics: np.ndarray) -> np.ndarray:
    """Camera centres (N, V, 3) in the world from OpenCV extrinsics (N, V, 3, 4): C = -R^T t."""
    r, t = extrinsics[..., :3], extrinsics[..., 3:]
    return -(np.swapaxes(r, -1, -2) @ t)[..., 0]


def test_camera_noise_moves_the_cameras_in_proportion_and_bins_do_not():
    seeds = range(12)
    c = {s: centres(episode_cameras(TASK, seeds, CAMERAS, 16, camera_noise=s)[1]) for s in (0.0, 0.04, 0.08)}
    # no noise: every episode sees the nominal rig
    assert np.abs(c[0.0] - c[0.0][:1]).max() < 1e-5
    # the same seeds draw the same uniform numbers: twice the std moves every eye exactly twice as far
    d4, d8 = c[0.04] - c[0.0], c[0.08] - c[0.0]
    np.testing.assert_allclose(d8, 2 * d4, atol=2e-5)
    # uniform noise of std 0.04 on each coordinate of the eye: per-coordinate spread near 0.04 (12 x 3 cameras)
    assert 0.025 < d4.reshape(-1, 3).std(0).mean() < 0.055
    # the evaluation envs get the settings (what mv-eval --camera-noise / mv-drift pass)
    envs = make_envs(
        TrainConfig(task=TASK, encoder="mv_towers", resolution=16), 1, camera_noise=0.08, bin_noise=2.0
    )
    try:
        assert (envs.get_attr("camera_noise"), envs.get_attr("bin_noise")) == ((0.08,), (2.0,))
    finally:
        envs.close()
    # the bins' noise scale leaves the cameras as they were
    moved = centres(episode_cameras(TASK, seeds, CAMERAS, 16, camera_noise=0.04, bin_noise=2.0)[1])
    np.testing.assert_allclose(moved, c[0.04], atol=1e-6)


@pytest.mark.heavy
def test_mv_drift_sweeps_cells_and_reuses_them(tmp_path, capsys):
    from mv_maniskill.cli.drift import main
    from mv_maniskill.cli.train import main as train_main

    tiny = [
        "--task", TASK, "--encoder", "mv_towers", "--resolution", "16", "--num-envs", "1", "--embed-dim", "16",
        "--channels", "8", "--eval-episodes", "1", "--no-progress", "--no-tensorboard", "--total-env-steps", "1",
        "--learning-starts", "100000", "--cem.num-samples", "8", "--cem.num-elites", "2", "--act-cem-samples", "8",
        "--output-dir", str(tmp_path), "--run-name", "r",
    ]  # fmt: skip
    assert train_main(tiny) == 0
    args = [str(tmp_path / "r"), "--camera-noise", "0", "0.08", "--bin-noise", "2", "--episodes", "1",
            "--num-envs", "1", "--out", str(tmp_path / "drift"), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    rows = list(csv.DictReader((tmp_path / "drift" / "drift.csv").open()))
    assert [(r["camera_noise"], r["bin_noise"], r["episodes"]) for r in rows] == [
        ("0.0", "2.0", "1"),
        ("0.08", "2.0", "1"),
    ]
    (cell,) = csv.DictReader((tmp_path / "drift" / "r" / "cam0.08_bin2" / "eval_subsets.csv").open())
    assert (cell["views"], cell["camera_noise"], cell["bin_noise"]) == ("shoulder+left+right", "0.08", "2.0")
    assert (tmp_path / "drift" / "drift.png").stat().st_size > 5000
    assert "| r | " in (tmp_path / "drift" / "drift.md").read_text()
    capsys.readouterr()
    assert main(args) == 0  # run again: every cell is reused
    assert capsys.readouterr().out.count("reusing 1 finished cell(s)") == 2
    assert main([str(tmp_path / "r"), "--camera-noise", "-1", "--out", str(tmp_path / "d2")]) == 2
    assert "noise must be at least 0" in capsys.readouterr().err
    # an ensemble folder (mv-eval --ensemble) is swept as one agent, its cells keyed on every member
    from mv_maniskill.cli.evaluate import main as eval_main

    ens = tmp_path / "ens"
    assert eval_main(["--run", str(tmp_path / "r"), "--ensemble", str(tmp_path / "r"), "--episodes", "1",
                      "--num-envs", "1", "--subsets", "left", "--out", str(ens), "--no-progress"]) == 0  # fmt: skip
    assert main([str(ens), *args[1:3], "--bin-noise", "1", "--episodes", "1", "--num-envs", "1",
                 "--out", str(tmp_path / "d3"), "--no-progress"]) == 0  # fmt: skip
    (cell,) = csv.DictReader((tmp_path / "d3" / "ens" / "cam0_bin1" / "eval_subsets.csv").open())
    first, second = cell["checkpoint"].split("+")
    assert first == second and cell["views"] == "shoulder+left+right"
