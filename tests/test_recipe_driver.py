"""mv-recipe, the staged image recipe: every run's mv-train arguments are those of the bash driver it
replaced (literal lists of that script's ARGS_OF output), scripts/recipe.sh maps its environment
knobs onto the flags, bad settings are one line, stages.csv is written whole, and the job runs
every stage on the real simulator, resumes after a kill, and skips what it finished."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tyro

from mv_maniskill.cli import recipe
from mv_maniskill.cli.recipe import RecipeConfig, Stages
from mv_maniskill.data import FolderLock, read_csv

ROOT = Path(__file__).resolve().parents[1]

ENV_FLAGS = {
    "TASK": "--task",
    "DEMOS": "--demos",
    "ENCODER": "--encoder",
    "PRETRAIN": "--pretrain-updates",
    "QSEEDS": "--q-seeds",
    "OFFLINE": "--offline-updates",
    "SEED_BASE": "--seed-base",
    "TRAIN_EVAL": "--train-eval-episodes",
    "EVAL_EPISODES": "--eval-episodes",
    "EVAL_SEED": "--eval-seed",
    "SUBSETS": "--subsets",
    "PRETRAINED_FROM": "--pretrained-from",
    "DEMOS_FROM": "--demos-from",
    "OUT": "--out",
}
"""scripts/recipe.sh's environment knobs and the mv-recipe flags they stand for."""


def flags(env: dict[str, str]) -> list[str]:
    return [a for k, v in env.items() for a in (ENV_FLAGS[k], v)]


def config(argv: list[str]) -> RecipeConfig:
    cfg = tyro.cli(RecipeConfig, args=argv)
    recipe.validate(cfg)
    return cfg


# ``ARGS_OF=0`` and ``ARGS_OF=1 bash scripts/recipe.sh`` of the bash driver mv-recipe replaced, with
# these settings: runs q0 and q1's mv-train arguments, one a line there, space-joined here
D = "runs/recipe_MVStackLarge-v1_300"
ORIGINAL = [
    (
        {},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir {D}/demos_rgb --pretrain-state-dir {D}/demos_state --pretrain-updates 16000 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 0 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir {D}/demos_rgb --pretrained-from {D}/q0 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 1 --output-dir {D} --run-name q1",
    ),
    (
        {"ENCODER": "mv_towers", "DEMOS_FROM": "runs/recipe_sl_300", "OUT": "runs/recipe_sl_300_mv_towers"},
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_towers --dropout-all-views None --demo-dir runs/recipe_sl_300/demos_rgb --pretrain-state-dir runs/recipe_sl_300/demos_state --pretrain-updates 16000 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 0 --output-dir runs/recipe_sl_300_mv_towers --run-name q0",
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_towers --dropout-all-views None --demo-dir runs/recipe_sl_300/demos_rgb --pretrained-from runs/recipe_sl_300_mv_towers/q0 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 1 --output-dir runs/recipe_sl_300_mv_towers --run-name q1",
    ),
    (
        {"ENCODER": "mv_qagg", "SEED_BASE": "5"},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_qagg --dropout-all-views None --readout-head per_view --demo-dir {D}/demos_rgb --pretrain-state-dir {D}/demos_state --pretrain-updates 16000 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 5 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_qagg --dropout-all-views None --readout-head per_view --demo-dir {D}/demos_rgb --pretrained-from {D}/q0 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 6 --output-dir {D} --run-name q1",
    ),
    (
        {"ENCODER": "sv_shoulder", "TRAIN_EVAL": "4"},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_shoulder --dropout-all-views None --demo-dir {D}/demos_rgb --pretrain-state-dir {D}/demos_state --pretrain-updates 32000 --offline-updates 10000 --eval-episodes 4 --no-progress --seed 0 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_shoulder --dropout-all-views None --demo-dir {D}/demos_rgb --pretrained-from {D}/q0 --offline-updates 10000 --eval-episodes 4 --no-progress --seed 1 --output-dir {D} --run-name q1",
    ),
    (
        {"ENCODER": "sv_rgbd", "DEMOS_FROM": "runs/recipe_sl_300_sv_shoulder", "OUT": "runs/x"},
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_rgbd --dropout-all-views None --demo-dir runs/x/demos_rgbd --pretrain-state-dir runs/recipe_sl_300_sv_shoulder/demos_state --pretrain-updates 32000 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 0 --output-dir runs/x --run-name q0",
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_rgbd --dropout-all-views None --demo-dir runs/x/demos_rgbd --pretrained-from runs/x/q0 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 1 --output-dir runs/x --run-name q1",
    ),
    (
        {"ENCODER": "sv_rgbd"},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_rgbd --dropout-all-views None --demo-dir {D}/demos_rgbd --pretrain-state-dir {D}/demos_state --pretrain-updates 32000 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 0 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_rgbd --dropout-all-views None --demo-dir {D}/demos_rgbd --pretrained-from {D}/q0 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 1 --output-dir {D} --run-name q1",
    ),
    (
        {"TASK": "MVInsertion-v1", "DEMOS": "2000"},
        "--recipe stack-large-image --task MVInsertion-v1 --encoder mv_dropout --demo-dir runs/recipe_MVInsertion-v1_2000/demos_rgb --pretrain-state-dir runs/recipe_MVInsertion-v1_2000/demos_state --pretrain-updates 16000 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 0 --output-dir runs/recipe_MVInsertion-v1_2000 --run-name q0",
        "--recipe stack-large-image --task MVInsertion-v1 --encoder mv_dropout --demo-dir runs/recipe_MVInsertion-v1_2000/demos_rgb --pretrained-from runs/recipe_MVInsertion-v1_2000/q0 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 1 --output-dir runs/recipe_MVInsertion-v1_2000 --run-name q1",
    ),
    (
        {"OFFLINE": "2500", "PRETRAINED_FROM": "runs/recipe_sl_300/q0", "OUT": "runs/recipe_sl_300_u2500"},
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir runs/recipe_sl_300_u2500/demos_rgb --pretrained-from runs/recipe_sl_300/q0 --offline-updates 2500 --eval-episodes 20 --no-progress --seed 0 --output-dir runs/recipe_sl_300_u2500 --run-name q0",
        "--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir runs/recipe_sl_300_u2500/demos_rgb --pretrained-from runs/recipe_sl_300/q0 --offline-updates 2500 --eval-episodes 20 --no-progress --seed 1 --output-dir runs/recipe_sl_300_u2500 --run-name q1",
    ),
    (
        {"ENCODER": "sv_shoulder", "PRETRAIN": "8000"},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_shoulder --dropout-all-views None --demo-dir {D}/demos_rgb --pretrain-state-dir {D}/demos_state --pretrain-updates 8000 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 0 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder sv_shoulder --dropout-all-views None --demo-dir {D}/demos_rgb --pretrained-from {D}/q0 --offline-updates 10000 --eval-episodes 20 --no-progress --seed 1 --output-dir {D} --run-name q1",
    ),
    (  # the knobs of the evaluation and the seed count change no run's arguments
        {"QSEEDS": "3", "SUBSETS": "all", "EVAL_EPISODES": "50", "EVAL_SEED": "7"},
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir {D}/demos_rgb --pretrain-state-dir {D}/demos_state --pretrain-updates 16000 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 0 --output-dir {D} --run-name q0",
        f"--recipe stack-large-image --task MVStackLarge-v1 --encoder mv_dropout --demo-dir {D}/demos_rgb --pretrained-from {D}/q0 --offline-updates 5000 --eval-episodes 20 --no-progress --seed 1 --output-dir {D} --run-name q1",
    ),
]  # fmt: skip
CASE_IDS = ["_".join(f"{k}={v}" for k, v in env.items()) or "default" for env, _, _ in ORIGINAL]


@pytest.mark.parametrize("env,q0,q1", ORIGINAL, ids=CASE_IDS)
def test_every_run_gets_the_arguments_the_bash_driver_gave(env, q0, q1):
    cfg = config(flags(env))
    assert recipe.qlearn_args(cfg, 0) == q0.split()
    assert recipe.qlearn_args(cfg, 1) == q1.split()
    # the later seeds differ from q1 in their seed and name only
    q3 = q1.replace(f"--seed {cfg.seed_base + 1} ", f"--seed {cfg.seed_base + 3} ").replace("q1", "q3")
    assert recipe.qlearn_args(cfg, 3) == q3.split()


def test_print_args_prints_one_argument_a_line_and_makes_nothing(tmp_path, capsys):
    out = tmp_path / "job"
    assert recipe.main(["--print-args", "2", "--encoder", "mv_siamese", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[:6] == [
        "--recipe",
        "stack-large-image",
        "--task",
        "MVStackLarge-v1",
        "--encoder",
        "mv_siamese",
    ]
    assert lines[-6:] == ["--seed", "2", "--output-dir", str(out), "--run-name", "q2"]
    assert not out.exists()


def test_collect_and_evaluate_commands_are_the_bash_drivers():
    out = "runs/j"
    c = config(["--out", out])
    assert [" ".join(a) for a in recipe.collect_args(c)] == [
        "--task MVStackLarge-v1 --out runs/j/demos_rgb --episodes 300 --no-depth --no-progress",
        "--task MVStackLarge-v1 --out runs/j/demos_state --episodes 300 --state --no-progress",
    ]
    assert " ".join(recipe.evaluate_args(c)) == (
        "--run runs/j/q0 --ensemble runs/j/q1 runs/j/q2 runs/j/q3 runs/j/q4 --episodes 100 --seed 11000000 "
        "--subsets shoulder+left+right --out runs/j/eval_ensemble --no-progress"
    )
    assert c.evaluate_stage == "evaluate_11000000_shoulder+left+right"
    assert recipe.collect_args(config(["--out", out, "--demos-from", "runs/d"])) == []  # reused as they are
    rgbd = config(["--out", out, "--encoder", "sv_rgbd", "--demos", "7", "--demos-from", "runs/d"])
    # sv_rgbd records its own images with depth, the same seeds; the state labels are runs/d's
    assert [" ".join(a) for a in recipe.collect_args(rgbd)] == [
        "--task MVStackLarge-v1 --out runs/j/demos_rgbd --episodes 7 --cameras shoulder --no-progress"
    ]
    rgbd = config(["--out", out, "--encoder", "sv_rgbd", "--demos", "7"])
    assert [" ".join(a) for a in recipe.collect_args(rgbd)][1] == (
        "--task MVStackLarge-v1 --out runs/j/demos_state --episodes 7 --state --no-progress"
    )
    assert recipe.evaluate_args(rgbd)[-5:-2] == ["--subsets", "shoulder", "--out"]
    every = config(["--out", out, "--q-seeds", "1", "--subsets", "all", "--eval-seed", "9"])
    assert recipe.evaluate_args(every) == [
        "--run", "runs/j/q0", "--episodes", "100", "--seed", "9", "--out", "runs/j/eval_ensemble", "--no-progress",
    ]  # fmt: skip
    assert every.evaluate_stage == "evaluate_9_all"


def test_state_runs_are_the_tasks_state_recipe_every_seed_alike_and_parse_to_it():
    import dataclasses

    from mv_maniskill import recipes
    from mv_maniskill.cli.train import parse

    c = config(["--state", "--task", "MVInsertion-v1", "--out", "runs/s"])
    assert c.output == "runs/s" and config(["--state", "--task", "MVInsertion-v1"]).output == (
        "runs/recipe_MVInsertion-v1_state_1000"
    )
    q0, q3 = recipe.qlearn_args(c, 0), recipe.qlearn_args(c, 3)
    assert " ".join(q0) == (
        "--recipe insertion-state --task MVInsertion-v1 --encoder state_mlp_rel_sorted --demo-dir runs/s/demos_state "
        "--offline-updates 5000 --eval-episodes 2 --no-progress --seed 0 --output-dir runs/s --run-name q0"
    )
    assert q3 == [a.replace("q0", "q3") for a in q0[:-5]] + [
        "3",
        "--output-dir",
        "runs/s",
        "--run-name",
        "q3",
    ]
    # each run is the recipe itself, acting to a millimetre, with its own seed
    ran = parse(q3)
    built = recipes.build("insertion-state", demo_dir=Path("runs/s/demos_state"), output_dir=Path("runs/s"))
    assert ran == dataclasses.replace(built, seed=3, run_name="q3", progress=False)
    assert (ran.act_cem_iterations, ran.act_cem_min_std) == (5, 0.005)
    assert [" ".join(a) for a in recipe.collect_args(c)] == [
        "--task MVInsertion-v1 --noise.place-rejudge-prob 1.0 --out runs/s/demos_state --episodes 1000 --state "
        "--no-progress"
    ]  # the state recipe's demonstrator judges the target again as it descends
    assert c.training_settings()["demo_rejudge"] == 1.0
    plain = config(["--state", "--task", "MVInsertion-v1", "--out", "runs/s", "--demo-rejudge", "0"])
    assert recipe.collect_args(plain)[0][:3] == ["--task", "MVInsertion-v1", "--out"]
    assert "demo_rejudge" not in plain.training_settings()  # as a folder from before the setting holds
    assert "demo_rejudge" not in config(["--state", "--demos-from", "runs/d"]).training_settings()
    image = config([])  # the image recipe's demonstrator is unchanged
    assert "demo_rejudge" not in image.training_settings()
    # Stacking I: not measured to pay there, recorded as before
    large = config(["--state", "--task", "MVStackLarge-v1", "--out", "runs/s"])
    (plain_args,) = recipe.collect_args(large)
    assert "--noise.place-rejudge-prob" not in plain_args
    assert "demo_rejudge" not in large.training_settings() and large.num_seeds == 5
    # Stacking II: both demonstrators, five seeds each
    small = config(["--state", "--task", "MVStackSmall-v1", "--out", "runs/s"])
    small_args = recipe.collect_args(small)
    assert [a[a.index("--out") + 1] for a in small_args] == ["runs/s/demos_state", "runs/s/demos_state_1"]
    assert "--noise.place-rejudge-prob" not in small_args[0]
    assert small.training_settings()["demo_rejudge"] == [0.0, 1.0] and small.num_seeds == 10
    # one folder of the same episodes per --demo-rejudge value, the runs taking them in turn
    mixed = config(["--state", "--task", "MVStackSmall-v1", "--out", "runs/m", "--q-seeds", "3"]
                   + ["--demo-rejudge", "0", "1"])  # fmt: skip
    assert [" ".join(a) for a in recipe.collect_args(mixed)] == [
        "--task MVStackSmall-v1 --out runs/m/demos_state --episodes 1000 --state --no-progress",
        "--task MVStackSmall-v1 --noise.place-rejudge-prob 1.0 --out runs/m/demos_state_1 --episodes 1000 --state "
        "--no-progress",
    ]
    # each folder's runs are its seeds 0, 1, ...
    runs = [parse(recipe.qlearn_args(mixed, k)) for k in range(3)]
    assert [(r.demo_dir, r.seed, r.run_name) for r in runs] == [
        (Path("runs/m/demos_state"), 0, "q0"),
        (Path("runs/m/demos_state_1"), 0, "q1"),
        (Path("runs/m/demos_state"), 1, "q2"),
    ]
    assert mixed.training_settings()["demo_rejudge"] == [0.0, 1.0]
    assert recipe.collect_args(config(["--state", "--demos-from", "runs/d", "--q-seeds", "2"])) == []
    assert c.num_seeds == 20  # Insertion's: twenty seeds on one folder
    assert " ".join(recipe.evaluate_args(c)) == (
        "--run runs/s/q0 --ensemble " + " ".join(f"runs/s/q{k}" for k in range(1, 20)) + " --episodes 200 "
        "--seed 4000000 --out runs/s/eval_ensemble --no-progress"
    )  # no camera subsets: mv-eval acts with each run's own CEM
    assert parse(recipe.qlearn_args(c, 19)).seed == 19
    assert c.evaluate_stage == "evaluate_4000000_state" and c.training_stages == ("collect", "seeds")
    assert c.training_settings()["state"] is True and "state" not in config([]).training_settings()
    assert recipe.collect_args(config(["--state", "--demos-from", "runs/d"])) == []
    large = config(["--state", "--q-seeds", "1", "--demos", "50", "--out", "runs/s"])  # Stacking I's recipe
    assert recipe.qlearn_args(large, 0)[:6] == ["--recipe", "stack-large-state", "--task", "MVStackLarge-v1",
                                               "--encoder", "state_mlp"]  # fmt: skip
    assert "--ensemble" not in recipe.evaluate_args(large) and "50" in recipe.collect_args(large)[0]


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--task", "MVNope-v1"], "unknown task 'MVNope-v1'; valid tasks are MVStackLarge-v1, "),
        (["--state", "--encoder", "mv_dropout"], "--encoder must be a state encoder, one of state_mlp, "),
        (["--state", "--subsets", "all"], "--subsets is for the image recipe; --state has no pretraining"),
        (["--state", "--pretrained-from", "q0"], "--pretrained-from is for the image recipe; --state has"),
        (["--state", "--demos-from", "{tmp}"], "--demos-from {tmp} lacks demos_state, stages.csv; give"),
        (["--encoder", "state_mlp"], "unknown image encoder 'state_mlp'; valid encoders are sv_shoulder, "),
        (["--demos", "0"], "--demos must be >= 1, got 0"),
        (
            ["--state", "--demo-rejudge", "1.5"],
            "each --demo-rejudge value must be a chance in [0, 1], got 1.5",
        ),
        (
            ["--state", "--demo-rejudge", "0", "nan"],
            "each --demo-rejudge value must be a chance in [0, 1], got 0.0 nan",
        ),
        (
            ["--demo-rejudge", "0", "1"],
            "--demo-rejudge 0.0 1.0: one folder per value is for --state; the image",
        ),
        (
            ["--state", "--demo-rejudge", "0", "1", "--q-seeds", "1"],
            "--demo-rejudge 0.0 1.0 records 2 demonstration folders but --q-seeds 1 trains fewer runs",
        ),
        (  # the task's default folders count too
            ["--state", "--task", "MVStackSmall-v1", "--q-seeds", "1"],
            "--demo-rejudge 0.0 1.0 records 2 demonstration folders but --q-seeds 1",
        ),
        (["--state", "--demo-rejudge"], "--demo-rejudge needs at least one chance in [0, 1]"),
        (
            ["--demos-from", "{tmp}", "--demo-rejudge", "1"],
            "--demo-rejudge records demonstrations; with --demos-from",
        ),
        (["--q-seeds", "0"], "--q-seeds must be >= 1, got 0"),
        (["--pretrain-updates", "-1"], "--pretrain-updates must be >= 1, got -1"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (
            ["--print-args", "3", "--q-seeds", "3"],
            "--print-args must name a run from 0 to 2 (--q-seeds), got 3",
        ),
        (["--encoder", "sv_shoulder", "--subsets", "left"], "camera 'left' in subset 'left' was not seen"),
        (["--subsets", "all", "shoulder"], "--subsets all stands alone"),
        (
            ["--demos-from", "{tmp}/none"],
            "--demos-from {tmp}/none: no such folder; give an earlier mv-recipe",
        ),
        (["--demos-from", "{tmp}"], "--demos-from {tmp} lacks demos_state, demos_rgb, stages.csv; give"),
        (["--pretrained-from", "{tmp}"], "--pretrained-from {tmp} holds no checkpoint.pt; give a run folder"),
    ],
)
def test_bad_settings_are_one_line_naming_what_is_valid(argv, message, tmp_path, capsys):
    out = tmp_path / "job"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert recipe.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mv-recipe: error: ")
    assert message.replace("{tmp}", str(tmp_path)) in err
    assert not out.exists()


def test_stages_csv_reads_the_old_layout_and_is_always_whole(tmp_path):
    (tmp_path / "stages.csv").write_text("stage,seconds\ncollect,169\npretrain_q0,2204\n")
    stages = Stages(tmp_path)  # the bash driver's file: finished stages only
    assert stages.done("collect") and stages.done("pretrain_q0") and not stages.done("more_seeds")
    stages.set("more_seeds", 776, "failed")
    assert not stages.done("more_seeds")
    stages.total()
    assert "training" not in stages.rows  # not before every training stage is done
    stages.set("more_seeds", 700, "done")
    stages.total()
    rows = read_csv(tmp_path / "stages.csv", ("stage", "seconds", "status"), "stages.csv")
    assert [(r["stage"], r["seconds"], r["status"]) for r in rows] == [
        ("collect", "169", "done"),
        ("pretrain_q0", "2204", "done"),
        ("more_seeds", "700", "done"),
        ("training", "3073", "total"),
    ]
    assert Stages(tmp_path).rows == stages.rows
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stages.csv"]  # no temporary file left


def wrapper(env: dict[str, str], args_of: int) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(ROOT / "scripts" / "recipe.sh")],
        env={**os.environ, **env, "ARGS_OF": str(args_of)},
        capture_output=True,
        text=True,
    )


def test_recipe_sh_passes_its_knobs_to_mv_recipe(tmp_path):
    env, _, q1 = ORIGINAL[1]
    run = wrapper({**env, "QSEEDS": "2", "SUBSETS": "all", "EVAL_SEED": "3", "TRAIN_EVAL": "5"}, 1)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == q1.replace("--eval-episodes 20", "--eval-episodes 5").split()
    bad = wrapper({"ENCODER": "mv_nope", "OUT": str(tmp_path / "job")}, 0)
    assert bad.returncode == 2 and bad.stderr.startswith("mv-recipe: error: unknown image encoder 'mv_nope'")
    assert bad.stderr.count("\n") == 1 and not (tmp_path / "job").exists()


@pytest.mark.heavy  # a bash and a Python start per case
@pytest.mark.parametrize("env,q0,q1", ORIGINAL, ids=CASE_IDS)
def test_recipe_sh_prints_the_arguments_it_printed_before(env, q0, q1):
    for k, expected in ((0, q0), (1, q1)):
        run = wrapper(env, k)
        assert run.returncode == 0, run.stderr
        assert run.stdout.splitlines() == expected.split()
    assert not (ROOT / "runs" / "x").exists()


@pytest.mark.heavy  # an mv-train start
def test_a_failed_stage_is_recorded_and_named_with_its_log(tmp_path, capsys):
    demos = tmp_path / "demos"
    for name in ("demos_rgb", "demos_state"):
        (demos / name).mkdir(parents=True)  # no episodes: q0's mv-train refuses them
    (demos / "stages.csv").write_text("stage,seconds,status\ncollect,12,done\n")
    out = tmp_path / "job"
    assert recipe.main(["--demos-from", str(demos), "--out", str(out), "--q-seeds", "2"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"stage pretrain_q0 failed: mv-train q0 exited with code 2 (its log: {out}/q0.log)" in err
    assert "mv-train: error: " in (out / "q0.log").read_text()
    rows = read_csv(out / "stages.csv", ("stage", "seconds", "status"), "stages.csv")
    assert [(r["stage"], r["status"]) for r in rows] == [("collect", "reused"), ("pretrain_q0", "failed")]
    assert rows[0]["seconds"] == "12"


# the smallest job: 12 demonstrations hold the 256 transitions the recipe's Q-learning starts from
TINY = ["--demos", "12", "--pretrain-updates", "2", "--offline-updates", "2", "--q-seeds", "3"]
TINY += ["--train-eval-episodes", "1", "--eval-episodes", "1", "--subsets", "shoulder"]


def driver(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mv_maniskill.cli.recipe", *TINY, "--out", str(out), *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def stage_rows(out: Path) -> dict[str, tuple[str, str]]:
    if not (out / "stages.csv").exists():
        return {}
    rows = read_csv(out / "stages.csv", ("stage", "seconds", "status"), "stages.csv")
    return {r["stage"]: (r["seconds"], r["status"]) for r in rows}


@pytest.mark.slow  # every stage on the simulator, twice started: minutes on two cores
def test_the_recipe_runs_every_stage_resumes_after_a_kill_and_skips_what_it_finished(tmp_path):
    out = tmp_path / "job"
    job = driver(out)
    deadline = time.monotonic() + 900
    while "pretrain_q0" not in stage_rows(out):  # killed in more_seeds, its two runs under way
        assert job.poll() is None and time.monotonic() < deadline, job.communicate()[0]
        time.sleep(1)
    time.sleep(20)
    job.send_signal(signal.SIGTERM)
    log = job.communicate(timeout=120)[0]
    assert job.returncode == 130, log
    assert "mv-recipe: interrupted; the same command resumes it" in log
    for k in (1, 2):  # the runs were stopped with it: nothing holds their folders
        FolderLock(out / f"q{k}").release()
    first = stage_rows(out)
    assert first["collect"][1] == first["pretrain_q0"][1] == "done" and "more_seeds" not in first

    job = driver(out)
    log = job.communicate(timeout=1800)[0]
    assert job.returncode == 0, log
    assert "[mv-recipe] 1/4 collect: done before" in log and "[mv-recipe] 2/4 pretrain_q0: done before" in log
    assert "[mv-recipe] 3/4 more_seeds: running (mv-train q1, mv-train q2)" in log
    rows = stage_rows(out)
    assert list(rows) == ["collect", "pretrain_q0", "more_seeds", "training", "evaluate_11000000_shoulder"]
    assert {s for _, s in rows.values()} == {"done", "total"} and rows["collect"] == first["collect"]
    assert int(rows["training"][0]) == sum(int(rows[s][0]) for s in ("collect", "pretrain_q0", "more_seeds"))
    for k in range(3):
        assert (out / f"q{k}" / "checkpoint.pt").exists()
    members = read_csv(out / "eval_ensemble" / "eval_subsets.csv", ("views", "success"), "eval_subsets.csv")
    assert [r["views"] for r in members] == ["shoulder"]

    # a job killed once its runs had checkpointed resumes them (--resume; a run folder holding a
    # checkpoint is refused without it), and another evaluation setting is one more stage
    ckpt = (out / "q1" / "checkpoint.pt").read_bytes()
    table = (out / "stages.csv").read_text().splitlines()
    (out / "stages.csv").write_text(
        "\n".join(r for r in table if not r.startswith(("more_seeds,", "training,"))) + "\n"
    )
    job = driver(out, "--subsets", "left")
    log = job.communicate(timeout=900)[0]
    assert job.returncode == 0, log
    assert log.count("done before") == 2 and "3/4 more_seeds: running" in log
    assert "4/4 evaluate_11000000_left: running" in log
    assert (out / "q1" / "checkpoint.pt").read_bytes() == ckpt  # finished already: nothing more to train
    assert list(stage_rows(out)) == [*rows, "evaluate_11000000_left"]


@pytest.mark.heavy  # a collection, two mv-train runs and an ensemble evaluation on the simulator
def test_the_state_recipe_runs_its_stages_and_evaluates_the_seeds_as_one_ensemble(tmp_path):
    out = tmp_path / "job"
    argv = ["--state", "--demos", "12", "--q-seeds", "2", "--offline-updates", "2", "--eval-episodes", "1"]
    argv += ["--demo-rejudge", "0", "1"]  # two folders of the same episodes, one run on each
    job = subprocess.run(
        [sys.executable, "-m", "mv_maniskill.cli.recipe", *argv, "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert job.returncode == 0, job.stdout + job.stderr
    assert "[mv-recipe] 2/3 seeds: running (mv-train q0, mv-train q1)" in job.stdout
    rows = stage_rows(out)
    assert list(rows) == ["collect", "seeds", "training", "evaluate_4000000_state"]
    assert int(rows["training"][0]) == int(rows["collect"][0]) + int(rows["seeds"][0])
    for folder, rejudge in (("demos_state", None), ("demos_state_1", 1.0)):
        assert len(list((out / folder).glob("episode_*.npz"))) == 12
        meta = json.loads((out / folder / "meta.json").read_text())
        assert (meta["seed"], meta["policy"]["noise"].get("place_rejudge_prob")) == (0, rejudge)
    for k, folder in enumerate(("demos_state", "demos_state_1")):
        saved = json.loads((out / f"q{k}" / "config.json").read_text())
        assert (saved["recipe"], saved["encoder"], saved["seed"]) == ("stack-large-state", "state_mlp", 0)
        assert Path(saved["demo_dir"]) == out / folder
    assert json.loads((out / "eval_ensemble" / "ensemble.json").read_text())["members"] == ["../q0", "../q1"]
    (row,) = read_csv(
        out / "eval_ensemble" / "eval_subsets.csv", ("views", "episodes", "seed"), "eval_subsets.csv"
    )
    assert (row["views"], row["episodes"], row["seed"]) == ("state", "1", "4000000")
