"""Bad, damaged and hostile input: refused with one line naming it, nothing lost, no code run.

Each test hands the tools what a careless or hostile user would: a checkpoint whose pickle runs
code, a second writer on a folder in use, demonstrations of another task, settings out of range,
a folder that is not the run's, damaged checkpoints, episodes, config.json, meta.json and CSVs,
a killed writer's temporary file, and a local Ray asked to start without authentication.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mv_maniskill.agents.run import (
    RunFolder,
    load_run,
    plain_state,
    read_checkpoint,
    read_config_json,
)
from mv_maniskill.agents.trainer import TrainConfig, Trainer
from mv_maniskill.cli import collect
from mv_maniskill.cli.common import UsageError
from mv_maniskill.cli.drift import main as drift_main
from mv_maniskill.cli.evaluate import main as eval_main
from mv_maniskill.cli.evaluate import read_rows
from mv_maniskill.cli.table import main as table_main
from mv_maniskill.cli.table import read_run
from mv_maniskill.cli.train import main as train_main
from mv_maniskill.data import LOCK_FILE, EpisodeDir, FolderLock
from mv_maniskill.synthetic import record_demos

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from export_run import main as export_main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--task", "MVSynthetic-v0", "--encoder", "mv_dropout", "--num-envs", "2", "--embed-dim", "16",
    "--channels", "8", "--synthetic-demos", "20", "--eval-episodes", "4", "--torch-threads", "1",
    "--learner.batch-size", "16", "--learning-starts", "32", "--cem.num-samples", "16", "--cem.num-elites", "4",
    "--no-progress", "--no-tensorboard",
]  # fmt: skip


def tiny_config(tmp_path: Path, **kw) -> TrainConfig:
    """The TrainConfig of ``TINY`` (what mv-train builds from those flags): the synthetic-tiny recipe
    with mv_dropout, 40 env steps and no progress bar or TensorBoard, with ``kw`` set."""
    from mv_maniskill import recipes

    base = dict(
        encoder="mv_dropout", progress=False, tensorboard=False, output_dir=tmp_path, total_env_steps=40
    )
    return recipes.build("synthetic-tiny", **{**base, **kw})


def one_line_error(capsys, *expected: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    for e in expected:
        assert e in err, err
    return err


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``folder`` with its size and modification time (what "untouched" means)."""
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A tiny synthetic run with two checkpoints and a stored 4-episode evaluation."""
    out = tmp_path_factory.mktemp("runs")
    args = TINY + ["--output-dir", str(out), "--run-name", "r", "--total-env-steps", "80"]
    assert train_main(args + ["--eval-interval", "80", "--checkpoint-interval", "40"]) == 0
    assert eval_main(["--run", str(out / "r"), "--episodes", "4", "--no-progress"]) == 0
    return out / "r"


def copy_run(run_dir: Path, dst: Path) -> Path:
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns(LOCK_FILE))
    return dst


# -- 1. loading never executes code ----------------------------------------------------------------
class Hostile:
    """Unpickling it (with weights_only=False) runs ``touch`` on the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_hostile_pickle_is_refused_and_its_code_never_runs(run_dir, tmp_path, capsys):
    marker = tmp_path / "PWNED"
    evil = copy_run(run_dir, tmp_path / "evil")
    before = (evil / "config.json").read_bytes()
    ckpt = read_checkpoint(run_dir / "checkpoint.pt")
    ckpt["extra"] = Hostile(marker)
    torch.save(ckpt, evil / "checkpoint.pt")
    with pytest.raises(
        UsageError, match=f"{evil / 'checkpoint.pt'} is not a valid mv-train checkpoint.*posix.system"
    ):
        read_checkpoint(evil / "checkpoint.pt")
    with pytest.raises(UsageError, match="not a valid mv-train checkpoint"):
        load_run(evil)
    assert eval_main(["--run", str(evil), "--episodes", "1", "--no-progress"]) == 2
    one_line_error(capsys, "mv-eval: error:", str(evil / "checkpoint.pt"))
    assert train_main(TINY + ["--resume", str(evil), "--total-env-steps", "120"]) == 2
    one_line_error(capsys, "mv-train: error: resume:", "not a valid mv-train checkpoint")
    assert not marker.exists()
    assert (evil / "config.json").read_bytes() == before  # the refused resume wrote nothing
    assert not (evil / "demos" / "episode_000020.npz").exists()


def test_a_checkpoint_with_an_empty_config_does_not_pass_the_resume_check(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "empty_config")
    ckpt = read_checkpoint(run / "checkpoint.pt")
    ckpt["config"] = {}
    torch.save(ckpt, run / "checkpoint.pt")
    assert train_main(TINY + ["--resume", str(run), "--total-env-steps", "120"]) == 2
    one_line_error(capsys, "its config lacks task, encoder, views")


def test_checkpoints_hold_plain_data_and_every_shipped_one_loads_with_weights_only(run_dir):
    # what mv-train writes needs no allow-list at all: tensors, numbers, strings, lists, dicts
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert isinstance(ckpt["learner"]["numpy_rng"][1], list)
    assert plain_state({"a": (np.arange(3, dtype=np.uint32), np.float32(1.5))}) == {"a": ([0, 1, 2], 1.5)}
    # the shipped runs load unchanged (one, from before, holds a numpy RNG key array: allowed); their
    # count is the one the index of results/ states, so a checkpoint that goes missing (or one added
    # without its line in the index) fails here
    shipped = sorted(ROOT.glob("results/*/checkpoint.pt"))
    stated = re.search(r"counts them \((\d+)\)", (ROOT / "results" / "README.md").read_text())
    assert stated is not None and len(shipped) == int(stated.group(1))
    for path in shipped:
        ck = read_checkpoint(path)
        assert ck["learner"]["q"] and ck["config"]["task"]


def test_members_of_an_ensemble_store_their_common_weights_once_and_load_them_back(run_dir, tmp_path, capsys):
    # two members: the run, and a copy whose Q-head's last layer (its own weights) differs
    full = read_checkpoint(run_dir / "checkpoint.pt")["learner"]["q"]
    own = [k for k in full if k.startswith("heads.")][-2:]  # the last layer's weight and bias
    members = [copy_run(run_dir, tmp_path / "a"), copy_run(run_dir, tmp_path / "b")]
    ck = read_checkpoint(members[1] / "checkpoint.pt")
    for k in own:
        ck["learner"]["q"][k] = ck["learner"]["q"][k] + 1.0
    torch.save(ck, members[1] / "checkpoint.pt")
    expected = [read_checkpoint(m / "checkpoint.pt") for m in members]
    sizes = [(m / "checkpoint.pt").stat().st_size for m in members]
    ens = tmp_path / "ens"
    ens.mkdir()
    (ens / "ensemble.json").write_text(json.dumps({"members": ["../a", "../b"]}))
    assert export_main(["--share", str(ens)]) == 0
    (shared,) = ens.glob("q_shared_*.pt")
    held = torch.load(shared, weights_only=True)
    assert sorted(held) == sorted(k for k in full if k not in own)
    for m, size, exp in zip(members, sizes, expected):
        stored = torch.load(m / "checkpoint.pt", weights_only=True)
        assert sorted(stored["learner"]["q"]) == sorted(own)  # the member keeps only its own
        assert stored["learner"]["q_shared"]["file"] == "../ens/" + shared.name
        assert (m / "checkpoint.pt").stat().st_size < size
        back = read_checkpoint(m / "checkpoint.pt")
        assert back["learner"]["q"].keys() == exp["learner"]["q"].keys()
        assert all(torch.equal(back["learner"]["q"][k], v) for k, v in exp["learner"]["q"].items())
        assert back["env_steps"] == exp["env_steps"] and "q_shared" not in back["learner"]
    # sharing again finds the same weights: the same file, the members unchanged
    again = {m: (m / "checkpoint.pt").read_bytes() for m in members}
    assert export_main(["--share", str(ens)]) == 0
    assert [p.name for p in ens.glob("q_shared_*.pt")] == [shared.name]
    assert all((m / "checkpoint.pt").read_bytes() == b for m, b in again.items())
    # and mv-eval evaluates a member as before
    assert eval_main(["--run", str(members[0]), "--episodes", "4", "--no-progress"]) == 0
    # a shared file changed, or gone, is named in one line
    data = bytearray(shared.read_bytes())
    data[-100] ^= 0xFF
    shared.write_bytes(bytes(data))
    with pytest.raises(UsageError, match="sha256 differs"):
        read_checkpoint(members[0] / "checkpoint.pt")
    shared.unlink()
    with pytest.raises(UsageError, match="which is missing"):
        read_checkpoint(members[0] / "checkpoint.pt")
    # members that are copies of each other have nothing of their own to keep
    capsys.readouterr()
    copies = [copy_run(run_dir, tmp_path / "c"), copy_run(run_dir, tmp_path / "d")]
    (ens / "ensemble.json").write_text(json.dumps({"members": ["../c", "../d"]}))
    before = [snapshot(c) for c in copies]
    assert export_main(["--share", str(ens)]) == 2
    one_line_error(capsys, "holds no weights of its own")
    assert [snapshot(c) for c in copies] == before


# -- 2. one writer per folder ----------------------------------------------------------------------
def hold_lock(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s lock (until killed)."""
    code = (
        "import sys, time; from mv_maniskill.data import FolderLock; "
        "FolderLock(sys.argv[1]); print('held', flush=True); time.sleep(120)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True, env=env
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_resume_is_refused_while_the_first_goes_on_untouched(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "busy")
    resume = TINY + ["--resume", str(run), "--eval-interval", "80", "--checkpoint-interval", "40"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "mv_maniskill.cli.train", *resume, "--total-env-steps", "100000"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        seen = []
        for line in first.stderr:  # its first checkpoint after the resume: it is running
            seen.append(line)
            if "checkpoint: 1" in line:
                break
        assert first.poll() is None, "".join(seen[-10:])
        before = snapshot(run)
        assert train_main(resume + ["--total-env-steps", "200"]) == 2
        one_line_error(capsys, f"{run} is in use by process {first.pid}")
        # nothing of the first's folder was removed by the second's start, and the first goes on
        assert set(before) <= set(snapshot(run))
        for line in first.stderr:
            if "checkpoint:" in line:
                break
        assert first.poll() is None
    finally:
        first.kill()
        first.wait()
    # once it is gone (killed), its lock is stale and does not block
    assert train_main(resume + ["--total-env-steps", "40"]) == 0


def test_a_second_collection_into_a_folder_in_use_is_refused_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "demos"
    holder = hold_lock(out)
    try:
        argv = ["--task", "MVStackLarge-v1", "--state", "--episodes", "2", "--out", str(out), "--no-progress"]
        assert collect.main(argv) == 2
        one_line_error(capsys, f"{out} is in use by process {holder.pid}")
        assert [p.name for p in out.iterdir()] == [LOCK_FILE]
    finally:
        holder.kill()
        holder.wait()
    with FolderLock(out):  # the dead holder's lock file does not block
        pass


def test_evaluations_into_one_folder_in_use_are_refused(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "ev")
    holder = hold_lock(run)
    try:
        before = snapshot(run)
        assert eval_main(["--run", str(run), "--episodes", "1", "--no-progress"]) == 2
        one_line_error(capsys, f"is in use by process {holder.pid}")
        assert snapshot(run) == before
    finally:
        holder.kill()
        holder.wait()


# -- 3. inputs checked against the run -------------------------------------------------------------
@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return record_demos(tmp_path_factory.mktemp("demos") / "d", 3, seed=4).root


def edited_demos(demos: Path, dst: Path, **meta) -> Path:
    shutil.copytree(demos, dst, ignore=shutil.ignore_patterns(LOCK_FILE))
    m = json.loads((dst / "meta.json").read_text())
    m.update(meta)
    (dst / "meta.json").write_text(json.dumps(m))
    return dst


def test_demonstrations_must_be_the_runs(demos, tmp_path):
    cfg = tiny_config(tmp_path, demo_dir=demos)
    cfg.validate()  # the run's own: accepted
    cases = {
        "holds episodes of 'MVStackSmall-v1'; this run's task is MVSynthetic-v0": dict(
            task="MVStackSmall-v1"
        ),
        "holds 32 px images; this run's resolution is 16": dict(resolution=32),
        "holds the cameras shoulder, not this run's view(s) left, right": dict(cameras=["shoulder"]),
        "holds 'state' episodes; encoder mv_dropout reads 'rgb' ones": dict(obs_mode="state"),
    }
    for i, (message, meta) in enumerate(cases.items()):
        folder = edited_demos(demos, tmp_path / f"d{i}", **meta)
        with pytest.raises(
            UsageError, match=f"demo_dir: {folder} {message}".replace("(", r"\(").replace(")", r"\)")
        ):
            tiny_config(tmp_path, demo_dir=folder).validate()
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(demos / "meta.json", empty / "meta.json")
    with pytest.raises(UsageError, match=f"demo_dir: {empty} holds no episode"):
        tiny_config(tmp_path, demo_dir=empty).validate()


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--gamma", "2", "gamma must be in (0, 1], got 2.0"),
        ("--learner.gamma", "2", "gamma must be in (0, 1], got 2.0"),  # the flag before it moved
        ("--learner.batch-size", "0", "learner.batch_size must be at least 1, got 0"),
        ("--learner.lr", "nan", "learner.lr must be a finite number above 0, got nan"),
        ("--exploration.epsilon", "1.5", "exploration.epsilon must be a probability in [0, 1]"),
        ("--updates-per-step", "-1", "updates_per_step must be a finite number above 0 (fractions allowed)"),
        ("--updates-per-step", "0", "updates_per_step must be a finite number above 0"),
        ("--demo-fraction", "1.5", "demo_fraction is a share of the batch in [0, 1]"),
        ("--learning-starts", "0", "learning_starts must be at least 1"),
    ],
)
def test_settings_out_of_range_are_refused_with_their_range(flag, value, message, tmp_path, capsys):
    code = None
    try:
        code = train_main(TINY + ["--output-dir", str(tmp_path), flag, value])
    except SystemExit as e:  # nested settings are checked while tyro builds them
        code = e.code
    assert code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert message in err, err
    assert not any(tmp_path.iterdir())


def test_a_fractional_updates_per_step_is_valid(tmp_path):
    tiny_config(tmp_path, updates_per_step=0.25).validate()


# -- 4. nothing overwritten silently ---------------------------------------------------------------
def test_mv_train_refuses_a_folder_that_is_not_its_run(tmp_path, capsys):
    shipped = ROOT / "results" / "stack_large__mv_dropout__recipe300_ensemble5"
    ens = tmp_path / "ens"
    shutil.copytree(shipped, ens)
    before = snapshot(ens)
    assert (
        train_main(TINY + ["--output-dir", str(tmp_path), "--run-name", "ens", "--total-env-steps", "40"])
        == 2
    )
    one_line_error(capsys, f"{ens} exists and is not this run's folder", "--run-name")
    assert snapshot(ens) == before


def test_a_run_killed_before_its_first_checkpoint_starts_again_in_its_folder(tmp_path):
    cfg = tiny_config(tmp_path, run_name="k")
    trainer = Trainer(cfg)  # as a start killed (-9) before its first checkpoint leaves it
    trainer.close()
    assert (tmp_path / "k" / "config.json").exists() and not (tmp_path / "k" / "checkpoint.pt").exists()
    again = Trainer(tiny_config(tmp_path, run_name="k"))
    again.close()
    with pytest.raises(UsageError, match="its config.json differs: seed"):
        Trainer(tiny_config(tmp_path, run_name="k", seed=3))


def test_mv_eval_without_out_keeps_every_stored_row(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "rows")
    stored = read_rows(run / "eval_subsets.csv")
    assert {r["episodes"] for r in stored} == {"4"}
    assert eval_main(["--run", str(run), "--episodes", "1", "--no-progress"]) == 0
    rows = read_rows(run / "eval_subsets.csv")
    assert rows[: len(stored)] == stored  # kept, as they were
    assert [r["episodes"] for r in rows[len(stored) :]] == ["1"] * len(stored)
    # the table shows the evaluation with the most episodes
    _, _, cells = read_run(run)
    assert {c.episodes for c in cells.values()} == {4}
    # the same evaluation again reuses its own cells and writes no row twice
    assert eval_main(["--run", str(run), "--episodes", "1", "--no-progress"]) == 0
    assert "reusing" in capsys.readouterr().out
    assert read_rows(run / "eval_subsets.csv") == rows


# -- 5. damaged files named, not crashed on --------------------------------------------------------
def damage(path: Path, kind: str, good: bytes) -> None:
    path.write_bytes({"truncated": good[: len(good) // 3], "empty": b"", "garbage": os.urandom(3000)}[kind])


@pytest.mark.parametrize("kind", ["truncated", "empty", "garbage"])
def test_a_damaged_checkpoint_is_named(run_dir, tmp_path, kind, capsys):
    run = copy_run(run_dir, tmp_path / kind)
    damage(run / "checkpoint.pt", kind, (run_dir / "checkpoint.pt").read_bytes())
    with pytest.raises(UsageError, match=f"{run / 'checkpoint.pt'} is not a valid mv-train checkpoint"):
        read_checkpoint(run / "checkpoint.pt")
    assert eval_main(["--run", str(run), "--episodes", "1", "--no-progress"]) == 2
    one_line_error(capsys, str(run / "checkpoint.pt"))
    assert train_main(TINY + ["--resume", str(run), "--total-env-steps", "120"]) == 2
    one_line_error(capsys, "resume:", str(run / "checkpoint.pt"))
    new = TINY + ["--output-dir", str(tmp_path), "--run-name", "pf", "--pretrained-from", str(run)]
    assert train_main(new) == 2
    one_line_error(capsys, "pretrained_from:", str(run / "checkpoint.pt"))
    assert not (tmp_path / "pf").exists()


def test_a_damaged_checkpoint_in_a_cli_subprocess_is_exit_2_and_one_line(run_dir, tmp_path):
    run = copy_run(run_dir, tmp_path / "sub")
    damage(run / "checkpoint.pt", "truncated", (run_dir / "checkpoint.pt").read_bytes())
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-m", "mv_maniskill.cli.drift", str(run), "--camera-noise", "0.01", "--bin-noise", "1",
         "--episodes", "1", "--out", str(tmp_path / "drift"), "--no-progress"],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "Traceback" not in out.stderr
    assert f"mv-drift: error: {run / 'checkpoint.pt'} is not a valid mv-train checkpoint" in out.stderr


def test_a_damaged_episode_file_is_named(demos, tmp_path, capsys):
    folder = tmp_path / "bad"
    shutil.copytree(demos, folder)
    good = (folder / "episode_000001.npz").read_bytes()
    path = folder / "episode_000001.npz"
    for content in (good[:300], os.urandom(300), b""):
        path.write_bytes(content)
        with pytest.raises(ValueError, match=f"{path} is a damaged episode file"):
            EpisodeDir(folder).read(1)
    np.save(tmp_path / "x.npy", np.array([object()], dtype=object), allow_pickle=True)
    shutil.copy(tmp_path / "x.npy", path)  # pickled objects, which are never loaded
    with pytest.raises(ValueError, match=f"{path} is a damaged episode file"):
        EpisodeDir(folder).read(1)
    path.write_bytes(good[:300])
    assert (
        train_main(
            TINY + ["--output-dir", str(tmp_path), "--demo-dir", str(folder), "--synthetic-demos", "0"]
        )
        == 2
    )
    one_line_error(capsys, f"demo_dir: {path} is a damaged episode file")


def test_damaged_meta_config_and_csv_files_are_named(run_dir, tmp_path, capsys):
    # meta.json
    folder = tmp_path / "meta"
    folder.mkdir()
    for text, why in (("", "is empty"), ('{"task": ', "damaged JSON"), ('{"task": NaN}', "task is nan")):
        (folder / "meta.json").write_text(text)
        with pytest.raises(ValueError, match=f"{folder / 'meta.json'} .*{why}"):
            EpisodeDir(folder)
    # config.json: views and task NaN
    for key in ("views", "task"):
        run = copy_run(run_dir, tmp_path / f"nan_{key}")
        c = json.loads((run / "config.json").read_text())
        c[key] = float("nan")
        (run / "config.json").write_text(json.dumps(c))
        with pytest.raises(
            ValueError, match=f"{run / 'config.json'} is not a valid run's config.json: {key} is nan"
        ):
            read_config_json(run / "config.json")
        drift = ["--camera-noise", "0.01", "--bin-noise", "1", "--episodes", "1", "--no-progress"]
        assert drift_main([str(run), *drift, "--out", str(tmp_path / f"drift_{key}")]) == 2
        one_line_error(capsys, f"mv-drift: error: {run / 'config.json'}", f"{key} is nan")
        assert table_main([str(run), "--out", str(tmp_path / f"table_{key}")]) == 2
        one_line_error(capsys, "mv-table: error:", f"{key} is nan")
    # eval_subsets.csv cut short
    run = copy_run(run_dir, tmp_path / "cut")
    text = (run / "eval_subsets.csv").read_text()
    (run / "eval_subsets.csv").write_text(text[:-7])
    assert table_main([str(run), "--out", str(tmp_path / "table_cut")]) == 2
    one_line_error(capsys, f"{run / 'eval_subsets.csv'} is truncated")
    (run / "eval_subsets.csv").write_text(text.splitlines()[0] + "\n" + "shoulder,3\n")
    with pytest.raises(ValueError, match="is damaged: line 2 has 2 fields"):
        read_rows(run / "eval_subsets.csv")


def test_mv_collect_rewrites_a_damaged_episode_and_removes_leftover_temporaries(tmp_path, capsys):
    out = tmp_path / "c"
    argv = ["--task", "MVStackLarge-v1", "--state", "--episodes", "2", "--out", str(out), "--no-progress"]
    assert collect.main(argv) == 0
    folder = EpisodeDir(out)
    good = folder.read(1)
    folder.path(1).write_bytes(folder.path(1).read_bytes()[:200])  # damaged
    leftover = out / ".episode_000002.npz.abc123.tmp"  # a writer killed mid-write
    leftover.write_bytes(b"half")
    capsys.readouterr()
    assert collect.main(argv) == 0
    assert f"{folder.path(1)} is a damaged episode file" in capsys.readouterr().err
    again = folder.read(1)
    assert again.keys() == good.keys() and all(np.array_equal(again[k], good[k]) for k in good)
    assert not leftover.exists()


def test_a_start_that_fails_leaves_nothing_and_ctrl_c_says_start_again(demos, tmp_path, capsys, monkeypatch):
    # fails after the folder was made (the demonstrations are too few for the offline phase)
    args = TINY + ["--output-dir", str(tmp_path), "--run-name", "f", "--demo-dir", str(demos)]
    assert (
        train_main(args + ["--synthetic-demos", "0", "--offline-updates", "5", "--learning-starts", "1000"])
        == 2
    )
    one_line_error(capsys, "offline_updates needs at least learning_starts=1000")
    assert not (tmp_path / "f").exists()
    # and the corrected retry under the same name is not blocked
    assert (
        train_main(args + ["--synthetic-demos", "0", "--total-env-steps", "8", "--checkpoint-interval", "8"])
        == 0
    )
    capsys.readouterr()

    def interrupted(self):  # Ctrl-C while the run collects, before its first checkpoint
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "run", interrupted)
    assert train_main(TINY + ["--output-dir", str(tmp_path), "--run-name", "c"]) == 130
    one_line_error(capsys, "interrupted before the first checkpoint", "start again with the same command")
    assert not (tmp_path / "c").exists()


def test_an_exported_checkpoint_is_named_when_resumed(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "slim")
    ck = read_checkpoint(run / "checkpoint.pt")
    slim = {k: ck[k] for k in ("config", "env_steps", "episodes_written", "wall_s")}
    slim["learner"] = {"q": ck["learner"]["q"], "updates": ck["learner"]["updates"]}
    RunFolder(run).save_checkpoint(slim)
    assert train_main(TINY + ["--resume", str(run), "--total-env-steps", "120"]) == 2
    one_line_error(capsys, "holds the weights only (an exported run)")


# -- 6. Ray ----------------------------------------------------------------------------------------
def test_a_local_ray_starts_with_token_authentication_and_no_dashboard():
    from mv_maniskill.agents.distributed import RayUnavailable, local_ray_kwargs

    env: dict[str, str] = {}
    kw = local_ray_kwargs(3, env)
    assert env["RAY_AUTH_MODE"] == "token"
    assert kw["include_dashboard"] is False and kw["num_cpus"] == 3 and "address" not in kw
    with pytest.raises(
        RayUnavailable, match="RAY_AUTH_MODE=disabled would start a local Ray without authentication"
    ):
        local_ray_kwargs(3, {"RAY_AUTH_MODE": "disabled"})


def test_lock_is_reentrant_in_one_process_and_records_the_pid(tmp_path):
    a = FolderLock(tmp_path / "x")
    b = FolderLock(tmp_path / "x")
    assert (tmp_path / "x" / LOCK_FILE).read_text().strip() == str(os.getpid())
    b.release()
    a.release()
    t = time.time()
    with FolderLock(tmp_path / "x"):
        pass
    assert time.time() - t < 1
