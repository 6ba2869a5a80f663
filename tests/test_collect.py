"""mv-collect and mv-scripted-eval, end to end on the real simulator (small images, few episodes)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import interface as itf
from mv_maniskill.cli import collect, scripted_eval
from mv_maniskill.data import EpisodeDir, validate_episode

TASK = "MVInsertion-v1"
SMALL = ["--task", TASK, "--resolution", "16", "--no-progress"]


def exit_code(main, argv) -> int:
    """Exit code of a CLI ``main``: its return value, or the code of the SystemExit that tyro raises for bad flags."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def run_collect(out: Path, *extra: str) -> None:
    collect.main([*SMALL, "--out", str(out), *extra])


@pytest.mark.heavy
def test_episode_file_loads_back_with_the_recorded_contents(tmp_path):
    written: dict[int, dict] = {}
    cfg = collect.CollectConfig(
        task=TASK, out=tmp_path / "d", episodes=2, seed=10, resolution=16, progress=False
    )
    summary = collect.collect(cfg, on_episode=lambda i, ep: written.update({i: ep}))
    assert summary["written"] == summary["held"] == 2
    folder = EpisodeDir(tmp_path / "d")
    assert folder.indices() == [0, 1] == sorted(written)
    for i in folder.indices():
        ep = folder.read(i)
        assert sorted(ep) == sorted(written[i])
        for k in ep:  # same shapes, dtypes and values as the arrays the collection produced
            assert ep[k].dtype == written[i][k].dtype and np.array_equal(ep[k], written[i][k]), k
        validate_episode(ep)
        t = len(ep["action"])
        assert ep["rgb"].shape == (t + 1, 3, 16, 16, 3) and ep["rgb"].dtype == np.uint8
        assert ep["depth"].shape == (t + 1, 3, 16, 16, 1) and ep["depth"].dtype == np.uint16
        assert ep["gripper"].shape == (t + 1, 1) and ep["gripper"].dtype == np.float32
        assert ep["action"].shape == (t, 6) and ep["action"].dtype == np.float32
        assert (
            ep["reward"].dtype == np.float32
            and ep["terminated"].dtype == bool
            and ep["truncated"].dtype == bool
        )
        assert int(ep["seed"]) == 10 + i and ep["success"].shape == ()
        assert ep["terminated"][-1] or ep["truncated"][-1]
        assert not (ep["terminated"][:-1] | ep["truncated"][:-1]).any()
        # reward: -step_penalty per step, +1 on the last step when solved
        expected = np.full(t, -itf.DEFAULT_STEP_PENALTY, np.float32)
        expected[-1] += float(ep["success"])
        np.testing.assert_allclose(ep["reward"], expected, atol=1e-6)
        assert ep["rgb"][0].std() > 0  # the cameras see a scene, not a blank image
    # the first frame is the seeded reset: a fresh env reset with the same seed renders the same images
    env = itf.PaperObservationWrapper(gym.make(TASK, obs_mode="rgb+depth", resolution=16))
    obs, _ = env.reset(seed=11)
    env.close()
    assert np.array_equal(obs["rgb"][0].numpy(), folder.read(1)["rgb"][0])
    meta = folder.meta
    assert (
        meta["task"] == TASK and meta["cameras"] == ["shoulder", "left", "right"] and meta["resolution"] == 16
    )
    assert meta["policy"]["kind"] == "demo" and meta["obs_mode"] == "rgb+depth"


@pytest.mark.heavy
def test_append_keeps_what_was_written_and_refuses_other_settings(tmp_path, capsys):
    out = tmp_path / "d"
    run_collect(out, "--episodes", "2", "--no-depth", "--cameras", "shoulder", "right")
    before = {p.name: p.read_bytes() for p in out.glob("episode_*.npz")}
    run_collect(out, "--episodes", "3", "--no-depth", "--cameras", "shoulder", "right")
    folder = EpisodeDir(out)
    assert folder.indices() == [0, 1, 2]
    assert all((out / name).read_bytes() == data for name, data in before.items())
    ep = folder.read(2)
    assert int(ep["seed"]) == 2 and "depth" not in ep and ep["rgb"].shape[1] == 2
    capsys.readouterr()
    # same folder, other resolution
    code = exit_code(
        collect.main, ["--task", TASK, "--resolution", "24", "--no-progress", "--out", str(out), "--no-depth"]
    )
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert "another configuration" in err and "resolution" in err and len(err.splitlines()) == 1
    assert EpisodeDir(out).indices() == [0, 1, 2]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "MVNope-v1"], "unknown task"),
        (["--cameras", "shoulder", "top"], "unknown camera"),
        (["--episodes", "-3"], "--episodes must be >= 0"),
        (["--resolution", "4"], "--resolution"),
        (["--noise.drop-prob", "2"], "drop_prob"),
    ],
)
def test_bad_input_is_one_line_on_stderr_and_exit_code_2(tmp_path, capsys, argv, message):
    assert exit_code(collect.main, ["--out", str(tmp_path / "d"), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "d").exists()


@pytest.mark.heavy
def test_interrupted_collection_keeps_finished_episodes_and_resumes(tmp_path):
    out = tmp_path / "d"
    cmd = [sys.executable, "-m", "mv_maniskill.cli.collect", *SMALL, "--out", str(out), "--episodes", "40"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy())
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("episode_*.npz"))) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, "the collection ended before it was interrupted"
            time.sleep(0.05)
    finally:
        proc.kill()  # SIGKILL: no chance to clean up
        proc.wait()
    folder = EpisodeDir(out)
    done = folder.indices()
    assert len(done) >= 3 and done == list(range(len(done)))
    kept = {i: folder.path(i).read_bytes() for i in done}
    for i in done:
        validate_episode(folder.read(i))
    # resume to the 40 asked for, in this process (no progress bar needed)
    n = len(done) + 2
    run_collect(out, "--episodes", str(n))
    assert EpisodeDir(out).indices() == list(range(n))
    assert all(folder.path(i).read_bytes() == b for i, b in kept.items())
    for i in range(len(done), n):
        ep = folder.read(i)
        validate_episode(ep)
        assert int(ep["seed"]) == i


def test_scripted_eval_prints_a_table(capsys):
    scripted_eval.main(
        ["--tasks", "MVStackLarge-v1", "--policies", "oracle", "--episodes", "3", "--no-progress"]
    )
    out = capsys.readouterr().out
    assert "| MVStackLarge-v1 | oracle | 3 | 100.0 % ± 0.0 (3/3) |" in out
    # two workers: 5 episodes, each counted once (the env left without a seed records nothing)
    scripted_eval.main(
        [
            "--tasks",
            "MVStackLarge-v1",
            "--policies",
            "oracle",
            "--episodes",
            "5",
            "--workers",
            "2",
            "--no-progress",
        ]
    )
    assert "| MVStackLarge-v1 | oracle | 5 | 100.0 % ± 0.0 (5/5) |" in capsys.readouterr().out
    assert exit_code(scripted_eval.main, ["--tasks", "MVNope-v1", "--episodes", "3"]) == 2


def test_atomic_writes_are_readable_by_others_as_open_would_make_them(tmp_path):
    from mv_maniskill.data import atomic_write_text

    umask = os.umask(0)
    os.umask(umask)
    atomic_write_text(tmp_path / "a.txt", "x")
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask
