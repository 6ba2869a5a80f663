"""mv-eval: a trained run evaluated on every subset of its views."""

import csv
import json

import pytest

from mv_maniskill.agents.run import read_checkpoint
from mv_maniskill.cli.drift import main as drift_main
from mv_maniskill.cli.evaluate import all_subsets, main, parse_subsets
from mv_maniskill.cli.train import main as train_main

TINY = [
    "--task", "MVSynthetic-v0", "--encoder", "mv_dropout", "--num-envs", "2", "--embed-dim", "16",
    "--channels", "8", "--synthetic-demos", "20", "--eval-episodes", "4", "--torch-threads", "1",
    "--learner.batch-size", "16", "--learning-starts", "32", "--cem.num-samples", "16", "--cem.num-elites", "4",
    "--no-progress", "--total-env-steps", "100", "--eval-interval", "100", "--checkpoint-interval", "100",
]  # fmt: skip


def test_subsets_are_table_one_columns():
    subs = all_subsets(("shoulder", "left", "right"))
    assert subs == [
        ("shoulder", "left", "right"),
        ("shoulder", "left"),
        ("shoulder", "right"),
        ("left", "right"),
        ("shoulder",),
        ("left",),
        ("right",),
    ]
    assert parse_subsets(("right+shoulder",), ("shoulder", "left", "right")) == [("shoulder", "right")]
    with pytest.raises(ValueError, match="'top' .* the agent's views are shoulder, left, right"):
        parse_subsets(("top",), ("shoulder", "left", "right"))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    assert train_main(TINY + ["--output-dir", str(out), "--run-name", "r"]) == 0
    return out / "r"


def test_eval_writes_one_row_per_subset(run_dir, capsys):
    assert main(["--run", str(run_dir), "--episodes", "4", "--no-progress"]) == 0
    rows = list(csv.DictReader((run_dir / "eval_subsets.csv").open()))
    assert [r["views"] for r in rows] == ["+".join(s) for s in all_subsets(("shoulder", "left", "right"))]
    for r in rows:
        assert int(r["episodes"]) == 4  # success itself: test_eval_of_a_hand_built_q_...
        assert 1 <= float(r["mean_length"]) <= 4  # the synthetic task allows at most 4 steps
        # the run's acting maximiser: act_cem_samples (default 64), not its targets' 16 samples
        assert (int(r["cem_samples"]), int(r["cem_iterations"])) == (64, 3)
    assert (run_dir / "eval_subsets.png").stat().st_size > 1000
    assert "| shoulder+left+right |" in capsys.readouterr().out


def test_eval_cem_can_be_overridden_and_bad_values_are_one_line(run_dir, tmp_path, capsys):
    args = ["--run", str(run_dir), "--episodes", "2", "--subsets", "left", "--no-progress"]
    args += ["--out", str(tmp_path)]
    coarse = args + ["--cem-samples", "8", "--cem-iterations", "2"]
    assert main(coarse) == 0
    (row,) = csv.DictReader((tmp_path / "eval_subsets.csv").open())
    assert (row["cem_samples"], row["cem_iterations"], row["cem_min_std"]) == ("8", "2", "0.05")
    # a finer std floor is another cell beside it; the same one again is reused, not re-evaluated
    assert main(coarse + ["--cem-min-std", "0.005"]) == 0
    rows = list(csv.DictReader((tmp_path / "eval_subsets.csv").open()))
    assert sorted(r["cem_min_std"] for r in rows) == ["0.005", "0.05"]
    capsys.readouterr()
    assert main(coarse + ["--cem-min-std", "0.005"]) == 0
    assert "reusing 1 finished cell" in capsys.readouterr().out
    # a row written before the column existed was evaluated with the floor of 0.05: it is reused
    old = [r for r in rows if r["cem_min_std"] == "0.05"]
    del old[0]["cem_min_std"]
    with (tmp_path / "eval_subsets.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(old[0]))
        w.writeheader()
        w.writerows(old)
    assert main(coarse) == 0
    assert "reusing 1 finished cell" in capsys.readouterr().out
    assert main(args + ["--cem-samples", "2"]) == 2  # fewer than the 4 elites
    err = capsys.readouterr().err.strip()
    assert "num_elites <= num_samples" in err and "\n" not in err
    assert main(args + ["--cem-min-std", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "CEM min_std must be in (0, 1]" in err and "\n" not in err


def test_eval_errors_are_one_line(run_dir, tmp_path, capsys):
    assert main(["--run", str(tmp_path / "nope"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mv-eval: error: no checkpoint at") and "\n" not in err
    assert main(["--run", str(run_dir), "--subsets", "shoulder+top", "--no-progress"]) == 2
    assert "was not seen in training" in capsys.readouterr().err


def test_wilson_interval_by_hand():
    from mv_maniskill.cli.evaluate import wilson_interval

    # 5 of 10: centre 0.5, half width 1.96 sqrt(0.025 + 1.96^2/400) / (1 + 1.96^2/10) = 0.2634
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    # 0 of 10: (0, 2 * 0.1388) -- never an empty interval at 0 as p +- 2 SE would give
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3


def test_a_run_acting_with_its_own_cem_samples_is_evaluated_with_them(tmp_path, capsys):
    args = TINY + ["--output-dir", str(tmp_path), "--run-name", "a", "--total-env-steps", "40"]
    acting = ["--act-cem-samples", "8", "--act-cem-iterations", "2", "--act-cem-min-std", "0.01"]
    assert train_main(args + acting) == 0
    run = tmp_path / "a"
    assert main(["--run", str(run), "--episodes", "2", "--subsets", "left", "--no-progress"]) == 0
    (row,) = csv.DictReader((run / "eval_subsets.csv").open())
    # the run trained its targets with 16 samples x 3 iterations and acted with 8 x 2
    assert (row["cem_samples"], row["cem_iterations"]) == ("8", "2")
    from mv_maniskill.agents.run import load_run

    cfg = load_run(run)[0]
    assert (cfg.cem.num_samples, cfg.cem.iterations, cfg.cem.min_std) == (16, 3, 0.05)
    c = cfg.act_cem().config
    assert (c.num_samples, c.iterations, c.min_std) == (8, 2, 0.01)
    assert train_main(TINY + ["--output-dir", str(tmp_path), "--act-cem-samples", "2"]) == 2
    assert "act_cem_samples must be at least cem.num_elites=4" in capsys.readouterr().err
    assert train_main(TINY + ["--output-dir", str(tmp_path), "--act-cem-min-std", "0"]) == 2
    assert "act_cem_min_std must be in (0, 1]" in capsys.readouterr().err
    assert train_main(TINY + ["--output-dir", str(tmp_path), "--act-cem-iterations", "0"]) == 2
    assert "act_cem_iterations must be at least 1" in capsys.readouterr().err


def test_an_interrupted_evaluation_redoes_only_its_unfinished_cells(run_dir, tmp_path, capsys):
    args = ["--run", str(run_dir), "--episodes", "3", "--subsets", "left", "right", "--no-progress"]
    assert main(args + ["--out", str(tmp_path)]) == 0
    path = tmp_path / "eval_subsets.csv"
    full = list(csv.DictReader(path.open()))
    assert [r["views"] for r in full] == ["left", "right"] and len({r["checkpoint"] for r in full}) == 1
    # killed after its first cell: the CSV holds that cell only
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n")
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path)]) == 0
    assert "reusing 1 finished cell(s)" in capsys.readouterr().out
    again = list(csv.DictReader(path.open()))
    assert again[0] == full[0]  # the very row, wall time included: not evaluated again
    assert (
        again[1]["views"] == "right" and again[1]["success"] == full[1]["success"]
    )  # seeded: the same result
    assert again[1]["wall_s"] != full[1]["wall_s"]  # this one ran again
    # another episode count (or seed, CEM, checkpoint) is another cell, written beside the others
    assert (
        main(
            [
                "--run",
                str(run_dir),
                "--episodes",
                "2",
                "--subsets",
                "left",
                "--no-progress",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    rows = list(csv.DictReader(path.open()))
    assert rows[:2] == again  # the rows of the other settings stay as they were
    (row,) = rows[2:]
    assert row["episodes"] == "2" and row["wall_s"] != full[0]["wall_s"]


def test_video_decodes_to_one_frame_per_observation_with_masked_views_grey(run_dir, tmp_path):
    import imageio.v3 as iio

    args = ["--run", str(run_dir), "--episodes", "1", "--subsets", "shoulder+right", "--no-progress"]
    assert main(args + ["--video", "1", "--out", str(tmp_path)]) == 0
    (row,) = csv.DictReader((tmp_path / "eval_subsets.csv").open())
    frames = iio.imread(tmp_path / "videos" / "shoulder+right_0.mp4")
    # one frame per observation (steps + 1); three 16-px views at 4x side by side (192 px, too narrow
    # for the step, gripper and command on one line) above a band of three 28 + 2 x 18 px text lines
    assert frames.shape == (round(float(row["mean_length"])) + 1, 64 + 64, 3 * 64, 3)
    left = frames[0, 40:60, 64 + 20 : 64 + 44].astype(int)  # below the panel's label
    assert abs(left.mean() - 128) < 6 and left.std() < 4  # the masked view: grey
    assert abs(frames[0, 28:64, :64].astype(int).mean() - 128) > 20  # a kept view: the (dark) synthetic image
    assert main(args + ["--video", "-1", "--out", str(tmp_path)]) == 2


def test_an_ensemble_of_runs_is_evaluated_as_one_agent(run_dir, tmp_path, capsys):
    args = ["--run", str(run_dir), "--episodes", "2", "--subsets", "left", "--no-progress"]
    assert main([*args, "--ensemble", str(run_dir)]) == 2
    assert "pass --out" in capsys.readouterr().err
    out = tmp_path / "ens"
    assert main([*args, "--ensemble", str(run_dir), "--out", str(out)]) == 0
    (row,) = csv.DictReader((out / "eval_subsets.csv").open())
    one = row["checkpoint"].split("+")
    assert len(one) == 2 and one[0] == one[1] and int(row["episodes"]) == 2
    # the folder of its cells now stands for the ensemble: evaluated again as --run, its cell is reused
    listed = json.loads((out / "ensemble.json").read_text())["members"]
    assert len(listed) == 2 and all(
        not m.startswith("/") and (out / m).resolve() == run_dir.resolve() for m in listed
    )
    capsys.readouterr()
    assert main(["--run", str(out), "--episodes", "2", "--subsets", "left", "--no-progress"]) == 0
    assert "reusing 1 finished cell" in capsys.readouterr().out
    # the synthetic task has no cameras to move (mv-drift on an ensemble: tests/test_drift.py)
    assert drift_main([str(out), "--episodes", "2", "--out", str(tmp_path / "drift"), "--no-progress"]) == 2
    assert "MVSynthetic-v0 has no cameras or bins to move" in capsys.readouterr().err
    assert main([*args, "--ensemble", str(run_dir), "--out", str(run_dir)]) == 2
    assert "is a member of the ensemble" in capsys.readouterr().err
    assert (
        main(["--run", str(out), "--ensemble", str(run_dir), "--out", str(tmp_path / "e2"), "--no-progress"])
        == 2
    )
    assert "already an ensemble" in capsys.readouterr().err
    # acting on a lower confidence bound is an ensemble's, and a cell of its own
    assert main([*args, "--pessimism", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--pessimism weighs the disagreement of an ensemble's members" in err
    assert main(["--run", str(out), "--episodes", "2", "--subsets", "left", "--pessimism", "nan"]) == 2
    assert "pessimism must be a finite number, got nan" in capsys.readouterr().err
    assert (
        main(["--run", str(out), "--episodes", "2", "--subsets", "left", "--pessimism", "1", "--no-progress"])
        == 0
    )
    assert "reusing" not in capsys.readouterr().out
    rows = list(csv.DictReader((out / "eval_subsets.csv").open()))
    assert sorted(r["pessimism"] for r in rows) == ["0.0", "1.0"]


def test_eval_of_a_hand_built_q_gives_the_successes_known_in_advance(tmp_path):
    """A Q-network whose value is high exactly when the terminate command is on, whatever it sees:
    greedy episodes end at their first step with the point where it starts (the origin), so an
    episode succeeds iff its target is the origin lattice point, which the seeds fix in advance."""
    import numpy as np
    import torch

    from mv_maniskill.synthetic import MVSyntheticEnv

    assert (
        train_main(
            TINY
            + ["--head-merge", "concat", "--no-layer-norm", "--output-dir", str(tmp_path), "--run-name", "h"]
        )
        == 0
    )
    run = tmp_path / "h"
    ck = read_checkpoint(run / "checkpoint.pt")
    q = ck["learner"]["q"]
    first = [k for k in q if k.startswith("heads.0.mlp.") and k.endswith(".weight")]
    for k in q:
        if k.startswith("heads."):
            q[k] = torch.zeros_like(q[k])
    w0, w1, w2 = first  # [state, action] -> hidden, hidden -> hidden, hidden -> 1
    q[w0][0, -1] = 1.0  # the last action feature is terminate (raw and canonical alike)
    q[w1][0, 0] = 1.0
    q[w2][0, 0] = 10.0
    q[w2.replace("weight", "bias")][0] = -5.0  # logit 10 * terminate - 5
    ck["learner"]["q"] = q
    torch.save(ck, run / "checkpoint.pt")

    seed, per_env = 123, 27
    expected = 0
    for i in range(2):  # the vector env seeds env i with seed + i, then each autoreset draws on
        env = MVSyntheticEnv()
        env.reset(seed=seed + i)
        for _ in range(per_env):
            expected += int(np.all(np.abs(env.target) < env.tolerance))
            env.reset()
    assert expected >= 1
    args = ["--run", str(run), "--episodes", str(2 * per_env), "--seed", str(seed), "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "ev")]) == 0
    rows = list(csv.DictReader((tmp_path / "ev" / "eval_subsets.csv").open()))
    assert len(rows) == 7
    for r in rows:  # every subset: the same seeds, a policy that ignores the images
        assert float(r["mean_length"]) == 1.0
        assert round(float(r["success"]) * 2 * per_env) == expected, r["views"]
