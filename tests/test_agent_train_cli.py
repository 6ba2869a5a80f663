"""End-to-end runs of mv-train on MVSynthetic-v0: a short run, resume, errors, kill and resume."""

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mv_maniskill.agents.config import ScheduleConfig, TrainConfig
from mv_maniskill.agents.distributed import CollectionConfig
from mv_maniskill.agents.model import ModelConfig
from mv_maniskill.agents.pretrain import PretrainConfig
from mv_maniskill.agents.replay import ReplayConfig
from mv_maniskill.agents.run import read_checkpoint
from mv_maniskill.cli.common import UsageError
from mv_maniskill.cli.train import main
from mv_maniskill.data import EpisodeDir
from mv_maniskill.synthetic import record_demos

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--task", "MVSynthetic-v0", "--encoder", "mv_dropout", "--num-envs", "2", "--embed-dim", "16",
    "--channels", "8", "--synthetic-demos", "20", "--eval-episodes", "4", "--torch-threads", "1",
    "--learner.batch-size", "16", "--learning-starts", "32", "--cem.num-samples", "16", "--cem.num-elites", "4", "--no-progress",
]  # fmt: skip


def ckpt(run: Path) -> dict:
    return read_checkpoint(run / "checkpoint.pt")


def check_folder(run: Path) -> int:
    """Episode files are contiguous and readable, and no temporary file is left; returns their count."""
    eps = EpisodeDir(run / "episodes")
    idx = eps.indices()
    assert idx == list(range(len(idx)))
    for ep in eps:
        assert ep["rgb"].shape[1:] == (3, 16, 16, 3)
    assert not list(run.rglob(".*.tmp"))
    return len(idx)


def test_train_resume_and_errors(tmp_path, capsys):
    record_demos(tmp_path / "demos", 10, seed=4)
    args = TINY + ["--output-dir", str(tmp_path), "--run-name", "r", "--total-env-steps", "200"]
    args += ["--demo-dir", str(tmp_path / "demos"), "--synthetic-demos", "0"]
    assert main(args + ["--eval-interval", "100", "--checkpoint-interval", "100"]) == 0
    run = tmp_path / "r"
    first = ckpt(run)
    assert first["env_steps"] >= 200 and first["learner"]["updates"] == first["env_steps"]
    assert (run / "learning_curve.png").stat().st_size > 0
    keys = {line.split(",")[2] for line in (run / "metrics.csv").read_text().splitlines()[1:]}
    assert {"losses/td", "q/mean", "eval/success", "time/env_steps_per_s"} <= keys
    assert json.loads((run / "config.json").read_text())["encoder"] == "mv_dropout"
    capsys.readouterr()

    resume = TINY + ["--eval-interval", "100", "--checkpoint-interval", "100", "--resume", str(run)]
    resume += ["--demo-dir", str(tmp_path / "demos"), "--synthetic-demos", "0"]
    assert main(resume + ["--total-env-steps", "300"]) == 0
    second = ckpt(run)
    assert second["env_steps"] >= 300 and second["learner"]["updates"] > first["learner"]["updates"]
    assert second["episodes_written"] == check_folder(run) > first["episodes_written"]
    steps = [int(line.split(",")[0]) for line in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] == second["env_steps"]
    # TensorBoard holds the CSV's scalars, stepped by updates, each step once across the two sessions
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = EventAccumulator(str(run / "tensorboard"))
    tb.Reload()
    csv_rows = [line.split(",") for line in (run / "metrics.csv").read_text().splitlines()[1:]]
    want = sorted(int(r[1]) for r in csv_rows if r[2] == "eval/success")
    got = [e.step for e in tb.Scalars("eval/success")]
    assert got == want and len(set(got)) == len(got) and got[-1] == second["learner"]["updates"]
    assert [e.value for e in tb.Scalars("progress/env_steps")][-1] == second["env_steps"]
    capsys.readouterr()

    assert main(TINY + ["--encoder", "mv_magic", "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown encoder 'mv_magic'" in err and "mv_qagg" in err

    assert main(TINY + ["--task", "NoSuchTask-v0", "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "NoSuchTask-v0" in err

    assert main(TINY + ["--views", "shoulder", "top", "--output-dir", str(tmp_path)]) == 2
    assert "unknown camera 'top'" in capsys.readouterr().err

    assert main(TINY + ["--action-features", "onehot", "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown action features 'onehot'" in err and "canonical, raw" in err

    assert main(resume + ["--seed", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not match" in err and "seed (checkpoint 0, now 3)" in err

    assert main(TINY + ["--resume", str(tmp_path / "nothing")]) == 2
    assert "no checkpoint" in capsys.readouterr().err

    # a start that fails on bad input leaves no run folder behind
    bad = tmp_path / "bad_runs"
    assert main(TINY + ["--demo-dir", str(tmp_path / "nope"), "--output-dir", str(bad)]) == 2
    assert "not an episode folder" in capsys.readouterr().err and not bad.exists()


def train_command(tmp_path: Path, name: str) -> list[str]:
    """mv-train of ``TINY`` as its own process, run ``tmp_path / name``, a checkpoint every 40 steps."""
    cmd = [sys.executable, "-m", "mv_maniskill.cli.train", *TINY, "--output-dir", str(tmp_path)]
    return cmd + ["--run-name", name, "--eval-interval", "100000", "--checkpoint-interval", "40"]


@pytest.mark.heavy
def test_kill_and_resume(tmp_path):
    run = tmp_path / "k"
    cmd = train_command(tmp_path, "k")
    proc = subprocess.Popen(
        [*cmd, "--total-env-steps", "100000"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    # the run says when each checkpoint is on disk; kill it right after the second one, 40 env steps
    # before the next: what it did since is lost and must be redone on resume
    saved, lines = 0, []
    try:
        for line in proc.stderr:  # ends when the process does
            lines.append(line)
            m = re.match(r"\[mv-train\] checkpoint: (\d+) env steps", line)
            if m and int(m.group(1)) >= 80:
                saved = int(m.group(1))
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert saved >= 80, "".join(lines[-20:])
    before = ckpt(run)
    assert before["env_steps"] == saved  # the line came after the file was whole
    target = before["env_steps"] + 60
    out = subprocess.run(
        [*cmd, "--resume", str(run), "--total-env-steps", str(target)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    after = ckpt(run)
    assert after["env_steps"] >= target and after["learner"]["updates"] >= before["learner"]["updates"] + 60
    assert after["episodes_written"] == check_folder(run)


@pytest.mark.heavy
def test_a_sigterm_takes_the_ctrl_c_path_and_the_run_resumes(tmp_path):
    """SIGTERM (``kill``, a scheduler's stop) during training: the same one-line message and exit
    status 130 as Ctrl-C, no traceback from the trainer or its env workers, and the last periodic
    checkpoint resumes (the hard kill above loses the work since it; this stop closes cleanly)."""
    run = tmp_path / "t"
    cmd = train_command(tmp_path, "t")
    job = subprocess.Popen(
        [*cmd, "--total-env-steps", "100000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 240
    while not (run / "checkpoint.pt").exists() and job.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert job.poll() is None, job.communicate()
    job.send_signal(signal.SIGTERM)
    _, err = job.communicate(timeout=120)
    assert job.returncode == 130, err
    assert "Traceback" not in err and "Error" not in err, err
    assert err.strip().splitlines()[-1] == (
        f"mv-train: interrupted; resume from the last checkpoint with --resume {run} (the same flags)"
    )
    steps = ckpt(run)["env_steps"]
    assert steps >= 40
    done = subprocess.run(
        [*cmd, "--resume", str(run), "--total-env-steps", str(steps + 8)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["env_steps"] >= steps + 8


def test_unknown_tower_is_one_line(tmp_path, capsys):
    assert main(TINY + ["--output-dir", str(tmp_path), "--tower", "resnet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown tower 'resnet'; valid towers are strided, spatial_softmax" in err and "\n" not in err


def test_settings_added_after_a_run_match_at_their_defaults():
    from mv_maniskill.agents.run import config_mismatch
    from mv_maniskill.agents.trainer import TrainConfig

    now = TrainConfig(task="MVSynthetic-v0").to_dict()
    defaults = TrainConfig(task="MVSynthetic-v0").to_dict()
    saved = {k: v for k, v in now.items() if k != "tower"}
    saved["learner"] = {k: v for k, v in now["learner"].items() if k != "cql_weight"}
    assert config_mismatch(saved, now, defaults) == []  # written before tower and cql_weight existed
    changed = {**now, "tower": "spatial_softmax", "learner": {**now["learner"], "cql_weight": 1.0}}
    assert config_mismatch(saved, changed, defaults) == [
        "learner.cql_weight (checkpoint None, now 1.0)",
        "tower (checkpoint None, now 'spatial_softmax')",
    ]
    assert config_mismatch(saved, now) != []  # without defaults every missing setting differs


def test_a_setting_that_moved_is_read_where_an_older_run_wrote_it():
    from mv_maniskill.agents.config import upgrade_config_dict
    from mv_maniskill.agents.run import config_mismatch

    now = TrainConfig(task="MVSynthetic-v0", gamma=0.9).to_dict()
    defaults = TrainConfig(task="MVSynthetic-v0").to_dict()
    saved = {k: v for k, v in now.items() if k != "gamma"}
    saved["learner"] = {**now["learner"], "gamma": 0.9}  # where runs before the move kept it
    assert TrainConfig.from_dict(saved).gamma == 0.9
    assert config_mismatch(upgrade_config_dict(saved), now, defaults) == []
    other = TrainConfig(task="MVSynthetic-v0", gamma=0.95).to_dict()
    assert config_mismatch(upgrade_config_dict(saved), other, defaults) == [
        "gamma (checkpoint 0.9, now 0.95)"
    ]
    assert saved["learner"]["gamma"] == 0.9 and "gamma" not in saved  # the dict read is left as it was
    shipped = json.loads(
        (ROOT / "results" / "insertion__state_mlp__offline_cql1" / "config.json").read_text()
    )
    assert TrainConfig.from_dict(shipped).gamma == shipped["learner"]["gamma"]


def test_sub_configs_are_set_and_read_by_their_settings_names():
    import dataclasses

    from mv_maniskill.cli.train import parse

    model = ModelConfig(channels=8)
    cfg = TrainConfig(embed_dim=16, model=model, total_env_steps=30)
    assert (cfg.model.embed_dim, cfg.model.channels, cfg.schedule.total_env_steps) == (16, 8, 30)
    assert model.embed_dim != 16 and cfg.model is not model  # the config's own copy
    cfg.embed_dim = 4  # a setting by its name is its sub-config's
    assert cfg.model.embed_dim == 4 == cfg.embed_dim
    other = dataclasses.replace(cfg, embed_dim=5, gamma=0.9)
    assert (other.model.embed_dim, other.replay.gamma, cfg.model.embed_dim, cfg.replay.gamma) == (
        5,
        0.9,
        4,
        0.98,
    )
    assert TrainConfig(embed_dim=4, channels=8, total_env_steps=30) == cfg
    with pytest.raises(TypeError, match="no setting 'embed_width'"):
        TrainConfig(embed_width=4)
    # the flags are the settings' names, without the sub-config's prefix; config.json is flat
    parsed = parse(["--embed-dim", "8", "--pretrain-updates", "3", "--num-envs", "2", "--gamma", "0.9"])
    assert (parsed.model.embed_dim, parsed.pretraining.pretrain_updates, parsed.collection.num_envs) == (
        8,
        3,
        2,
    )
    assert (
        parsed.replay.gamma == 0.9 and parsed.to_dict()["embed_dim"] == 8 and "model" not in parsed.to_dict()
    )


def test_every_kept_runs_config_json_reads_back_as_it_was_written():
    from mv_maniskill.agents.config import upgrade_config_dict

    paths = sorted((ROOT / "results").glob("*/config.json"))
    assert len(paths) > 20
    for path in paths:
        saved = upgrade_config_dict(json.loads(path.read_text()))
        again = TrainConfig.from_dict(saved).to_dict()
        for k, v in saved.items():
            if isinstance(v, dict):
                assert {n: again[k][n] for n in v} == v, (path, k)
            else:
                assert again[k] == v, (path, k)


@pytest.mark.parametrize(
    "group, sub, message",
    [
        ("model", ModelConfig(tower="resnet"), "unknown tower 'resnet'; valid towers are strided"),
        ("replay", ReplayConfig(gamma=0.0), "gamma must be in (0, 1], got 0.0"),
        (
            "schedule",
            ScheduleConfig(updates_per_step=math.nan),
            "updates_per_step must be a finite number above 0",
        ),
        (
            "pretraining",
            PretrainConfig(pretrain_keypoints=1.0),
            "pretrain_keypoints weighs labels of pretraining",
        ),
        (
            "collection",
            CollectionConfig(collectors="spark"),
            "unknown collectors 'spark'; valid are local, ray",
        ),
    ],
)
def test_each_sub_config_refuses_its_own_bad_setting_in_one_line(group, sub, message):
    with pytest.raises(UsageError) as raised:
        sub.validate()
    assert message in str(raised.value) and "\n" not in str(raised.value)
    with pytest.raises(UsageError, match=re.escape(message)):  # the run's check runs it
        TrainConfig(**{group: sub}).validate()


@pytest.mark.heavy
def test_two_seeded_runs_give_the_same_run(tmp_path):
    """The whole Trainer (demos, collection, exploration, updates, evaluation) is a function of its seed."""
    args = TINY + ["--total-env-steps", "120", "--eval-interval", "60", "--output-dir", str(tmp_path)]

    def metrics(name: str, seed: int) -> list[tuple[str, ...]]:
        assert main(args + ["--run-name", name, "--seed", str(seed)]) == 0
        rows = (tmp_path / name / "metrics.csv").read_text().splitlines()
        return [tuple(r.split(",")) for r in rows[1:] if ",time/" not in r]

    a, b, c = metrics("a", 3), metrics("b", 3), metrics("c", 4)
    assert len(a) > 20 and a == b
    assert a != c  # another seed: another run
    wa, wb = ckpt(tmp_path / "a")["learner"], ckpt(tmp_path / "b")["learner"]
    for k, v in wa["q"].items():
        assert torch.equal(v, wb["q"][k]), k


def test_config_json_round_trips_every_setting(tmp_path):
    import json

    from mv_maniskill.agents.cem import CEMConfig
    from mv_maniskill.agents.learner import LearnerConfig
    from mv_maniskill.agents.run import RunFolder
    from mv_maniskill.agents.trainer import TrainConfig

    cfg = TrainConfig(
        task="MVStackLarge-v1",
        encoder="sv_shoulder",
        demo_dir=Path("demos/x"),
        more_demo_dirs=(Path("demos/y"), Path("demos/z")),
        dropout_all_views=None,
        gamma=0.95,
        learner=LearnerConfig(n_step=3, precision="bfloat16"),
        cem=CEMConfig(num_samples=48),
        act_cem_samples=None,
    )
    run = RunFolder(tmp_path / "r")
    run.create()
    run.write_config(cfg)
    back = TrainConfig.from_dict(json.loads(run.config_path.read_text()))
    assert back == cfg and isinstance(back.demo_dir, Path) and back.views == ("shoulder",)
    assert back.more_demo_dirs == (Path("demos/y"), Path("demos/z"))
    # a run written before a setting existed keeps what it did then, not today's default
    old = cfg.to_dict()
    for k in ("layer_norm", "action_features", "act_cem_samples"):
        del old[k]
    legacy = TrainConfig.from_dict(old)
    assert (legacy.layer_norm, legacy.action_features, legacy.act_cem_samples) == (False, "raw", None)
    assert TrainConfig().layer_norm is True


def test_head_hidden_sets_the_heads_width_and_runs_before_it_keep_theirs():
    from mv_maniskill.agents.trainer import TrainConfig
    from mv_maniskill.cli.common import UsageError

    def width(cfg: TrainConfig) -> int:
        return cfg.build_qnetwork().heads[0].mlp[-1].in_features

    assert width(TrainConfig(task="MVSynthetic-v0", embed_dim=24)) == 24
    assert width(TrainConfig(task="MVSynthetic-v0", embed_dim=24, head_hidden=40)) == 40
    saved = TrainConfig(task="MVSynthetic-v0", embed_dim=24).to_dict()
    del saved["head_hidden"]  # a run written before the setting existed: its head was embed_dim wide
    assert width(TrainConfig.from_dict(saved)) == 24
    with pytest.raises(UsageError, match="head_hidden must be at least 1"):
        TrainConfig(task="MVSynthetic-v0", head_hidden=0).validate()


def test_critics_train_one_ensemble_that_loads_acts_and_resumes_only_as_it_was(tmp_path, capsys):
    from mv_maniskill.agents.networks import QEnsemble
    from mv_maniskill.agents.run import load_run
    from mv_maniskill.cli.evaluate import main as evaluate

    args = TINY + ["--output-dir", str(tmp_path), "--run-name", "e", "--eval-interval", "100000"]
    assert main(args + ["--critics", "2", "--total-env-steps", "60"]) == 0
    cfg, q, _, steps = load_run(tmp_path / "e")
    assert cfg.critics == 2 and steps >= 60
    assert isinstance(q, QEnsemble) and len(q.members) == 2
    saved = ckpt(tmp_path / "e")["learner"]["q"]
    for k, v in q.state_dict().items():
        assert torch.equal(v, saved[k]), k
    a, b = (m.state_dict()["heads.0.g.weight"] for m in q.members)
    assert not torch.equal(a, b)  # two networks, not one stored twice
    capsys.readouterr()
    assert (
        evaluate(
            [
                "--run",
                str(tmp_path / "e"),
                "--episodes",
                "2",
                "--subsets",
                "shoulder+left+right",
                "--no-progress",
            ]
        )
        == 0
    )
    capsys.readouterr()

    resume = TINY + ["--resume", str(tmp_path / "e"), "--total-env-steps", "80", "--eval-interval", "100000"]
    assert main(resume + ["--critics", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "critics (checkpoint 2, now 3)" in err
    assert main(TINY + ["--critics", "0", "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "critics must be at least 1" in err
    with pytest.raises(UsageError, match="critics 2 trains an ensemble of whole Q-networks from scratch"):
        TrainConfig(task="MVStackLarge-v1", critics=2, pretrain_updates=10, demo_dir=Path("x")).validate()
    with pytest.raises(UsageError, match="a pretrained state read-out is one network's"):
        ModelConfig(critics=2, state_readout=True).validate()
