"""mv-train's offline phase: updates on the demonstrations before any online step."""

from mv_maniskill.agents.run import read_checkpoint
from mv_maniskill.cli.train import main
from mv_maniskill.synthetic import record_demos

TINY = [
    "--task", "MVSynthetic-v0", "--encoder", "mv_towers", "--num-envs", "2", "--embed-dim", "16",
    "--channels", "8", "--eval-episodes", "4", "--torch-threads", "1", "--learner.batch-size", "16",
    "--learning-starts", "32", "--cem.num-samples", "16", "--cem.num-elites", "4", "--no-progress",
    "--eval-interval", "100", "--checkpoint-interval", "100", "--synthetic-demos", "0",
]  # fmt: skip


def test_offline_updates_come_first_and_add_to_online_ones(tmp_path, capsys):
    record_demos(tmp_path / "demos", 60, seed=1)
    args = TINY + ["--demo-dir", str(tmp_path / "demos"), "--output-dir", str(tmp_path), "--run-name", "r"]
    assert main(args + ["--offline-updates", "60", "--total-env-steps", "100"]) == 0
    ck = read_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert ck["learner"]["updates"] == 60 + ck["env_steps"]  # updates_per_step = 1 on top of the offline 60
    rows = (tmp_path / "r" / "metrics.csv").read_text().splitlines()[1:]
    first = [r for r in rows if r.startswith("0,")]
    assert first and all(r.split(",")[1] == "60" for r in first)  # logged at env step 0 after 60 updates
    assert any(",time/offline_s," in r for r in first)


def test_offline_updates_without_demos_is_a_clear_error(tmp_path, capsys):
    args = TINY + ["--output-dir", str(tmp_path), "--run-name", "r", "--offline-updates", "10"]
    assert main(args + ["--total-env-steps", "50"]) == 2
    assert "offline_updates needs at least learning_starts=32" in capsys.readouterr().err


def test_offline_phase_evaluates_every_interval(tmp_path, capsys):
    record_demos(tmp_path / "demos", 60, seed=1)
    args = TINY + ["--demo-dir", str(tmp_path / "demos"), "--output-dir", str(tmp_path), "--run-name", "r"]
    args += ["--offline-updates", "60", "--offline-eval-interval", "20", "--total-env-steps", "2"]
    assert main(args) == 0
    rows = [r.split(",") for r in (tmp_path / "r" / "metrics.csv").read_text().splitlines()[1:]]
    at = sorted({int(r[1]) for r in rows if r[2] == "offline/success"})
    assert at == [20, 40]  # the phase's end (60) is the curve's first eval/ point, as without the interval
    assert all(0 <= float(r[3]) <= 1 for r in rows if r[2] == "offline/success")
    assert any(r[1] == "60" and r[2] == "eval/success" for r in rows)
    state = read_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert state["learner"]["updates"] == 62  # the phase's 60 and one per online transition
    # the interval may change on resume; the length of the phase may not
    assert main(args + ["--offline-eval-interval", "30", "--resume", str(tmp_path / "r")]) == 0
    assert main(args + ["--offline-updates", "80", "--resume", str(tmp_path / "r")]) == 2
    assert "offline_updates" in capsys.readouterr().err
