"""The training recipes (mv_maniskill.recipes) and mv-train --recipe: every recipe validates and builds
its Q-network, a flag overrides one setting, bad names are one line, the name lands in config.json,
and each recipe is the command it replaces (the results runs' command.txt and config.json, and
mv-recipe's runs under the old flags), setting by setting."""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

import numpy as np
import pytest
import tyro

from mv_maniskill import recipes
from mv_maniskill.agents.config import upgrade_config_dict
from mv_maniskill.agents.run import config_mismatch
from mv_maniskill.agents.trainer import TrainConfig
from mv_maniskill.cli.train import main, parse
from mv_maniskill.data import EpisodeDir

ROOT = Path(__file__).resolve().parents[1]
STATE_DIM = 16  # any size: the Q-network is built for it


def flat(cfg: TrainConfig) -> dict:
    """Every setting of ``cfg`` by dotted name (learner.lr ...), as config.json holds it."""
    out = {}
    for k, v in cfg.to_dict().items():
        if isinstance(v, dict):
            out.update({f"{k}.{n}": w for n, w in v.items()})
        else:
            out[k] = v
    return out


def differences(a: TrainConfig, b: TrainConfig, ignore: tuple[str, ...] = ("recipe",)) -> dict:
    fa, fb = flat(a), flat(b)
    return {
        k: (fa.get(k), fb.get(k)) for k in fa.keys() | fb.keys() if k not in ignore and fa.get(k) != fb.get(k)
    }


def episodes(path: Path, cfg: TrainConfig, obs_mode: str) -> Path:
    """A one-step episode folder of ``cfg``'s task, views and resolution in ``obs_mode``."""
    meta = {"task": cfg.task, "cameras": list(cfg.views), "resolution": cfg.resolution, "obs_mode": obs_mode}
    ep = {
        "gripper": np.zeros((2, 1), np.float32),
        "action": np.zeros((1, 6), np.float32),
        "reward": np.zeros(1, np.float32),
        "terminated": np.array([True]),
        "truncated": np.array([False]),
        "success": np.array(False),
        "seed": np.array(0),
    }
    if obs_mode == "state":
        ep["state"] = np.zeros((2, STATE_DIM), np.float32)
    else:
        ep["rgb"] = np.zeros((2, len(cfg.views), cfg.resolution, cfg.resolution, 3), np.uint8)
    EpisodeDir(path, meta).write(0, ep)
    return path


@pytest.mark.parametrize("name", list(recipes.RECIPES))
def test_every_recipe_validates_and_builds_its_q_network(name, tmp_path):
    recipe = recipes.get(name)
    assert recipe.description and "\n" not in recipe.description
    base = recipe.preset()
    base.__post_init__()  # the derived settings (views, resolution) of the preset as it stands
    paths = {}
    for need in recipe.needs:
        mode = "state" if need.field == "pretrain_state_dir" or base.obs_mode == "state" else base.obs_mode
        paths[need.field] = episodes(tmp_path / need.field, base, mode)
    cfg = recipes.build(name, **paths)
    assert cfg.recipe == name
    cfg.validate()
    qnet = cfg.build_qnetwork(STATE_DIM if cfg.obs_mode == "state" or cfg.state_readout else None)
    assert sum(p.numel() for p in qnet.parameters()) > 0


def test_a_flag_overrides_just_that_setting():
    base = parse(["--recipe", "stack-large-state", "--demo-dir", "d"])
    lr = parse(["--recipe", "stack-large-state", "--demo-dir", "d", "--learner.lr", "3e-4"])
    assert differences(base, lr) == {"learner.lr": (1e-4, 3e-4)}
    assert base.recipe == lr.recipe == "stack-large-state"
    assert base == recipes.build("stack-large-state", demo_dir=Path("d"))
    # settings the recipe leaves to TrainConfig are derived from the command's own flags
    sv = parse(["--recipe", "stack-large-image", "--demo-dir", "d", "--pretrain-state-dir", "s",
                "--encoder", "sv_shoulder", "--dropout-all-views", "None"])  # fmt: skip
    assert sv.views == ("shoulder",) and sv.resolution == 64
    synthetic = parse(["--recipe", "synthetic-test"])
    assert synthetic.resolution == 16 and dataclasses.replace(synthetic, recipe=None) == TrainConfig()
    # a pretraining recipe given a pretrained run starts from it instead of pretraining again
    more = parse(["--recipe", "stack-large-image", "--demo-dir", "d", "--pretrained-from", "q0"])
    assert (more.pretrain_updates, more.pretrain_keypoints, more.pretrained_from) == (0, 0.0, Path("q0"))


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_bad_recipe_arguments_are_one_line_naming_the_valid_recipes(capsys):
    assert main(["--recipe", "stack-huge", "--seed", "1"]) == 2
    err = one_line(capsys)
    assert err.startswith("mv-train: error: unknown recipe 'stack-huge'; valid recipes are ")
    assert all(name in err for name in recipes.RECIPES)
    assert main(["--recipe"]) == 2
    assert "--recipe needs a name; valid recipes are synthetic-test" in one_line(capsys)
    assert main(["--recipe", "synthetic-test", "--recipe=stack-large-state"]) == 2
    assert "--recipe given twice" in one_line(capsys)
    # a path the recipe cannot choose names its flag and how to make it
    assert main(["--recipe", "stack-large-state"]) == 2
    err = one_line(capsys)
    assert (
        "recipe stack-large-state needs --demo-dir" in err
        and "mv-collect --task MVStackLarge-v1 --state" in err
    )
    assert main(["--recipe", "insertion-state"]) == 2  # its demonstrator judges the slot again
    assert (
        "mv-collect --task MVInsertion-v1 --state --episodes 1000 --noise.place-rejudge-prob 1.0"
        in one_line(capsys)
    )
    assert main(["--recipe", "insertion-image", "--demo-dir", "d"]) == 2
    assert "recipe insertion-image needs --pretrain-state-dir" in one_line(capsys)


def test_list_recipes_prints_names_and_descriptions(capsys):
    assert main(["--list-recipes"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(recipes.RECIPES)
    for line, r in zip(out, recipes.RECIPES.values(), strict=True):
        assert line.startswith(r.name) and r.description in line
    assert "[needs --demo-dir, --pretrain-state-dir]" in out[list(recipes.RECIPES).index("stack-large-image")]


def test_a_real_task_without_a_recipe_names_the_recipes_for_it(tmp_path, capsys):
    nope = str(tmp_path / "nope")
    common = ["--demo-dir", nope, "--output-dir", str(tmp_path)]
    assert main(["--task", "MVStackLarge-v1", "--encoder", "state_mlp", *common]) == 2
    warning, error = capsys.readouterr().err.strip().splitlines()
    assert warning.startswith("mv-train: warning: no --recipe given")
    assert "MVSynthetic-v0" in warning
    assert (
        "use --recipe stack-large-state or --recipe stack-large-image" in warning
    )  # the encoder's kind first
    assert error.startswith("mv-train: error: demo_dir:")
    assert main(["--task", "MVInsertion-v1", *common]) == 2
    assert "use --recipe insertion-image or --recipe insertion-state" in capsys.readouterr().err
    # none for the synthetic task (the defaults are its recipe), nor with a recipe
    assert main(["--task", "MVSynthetic-v0", *common]) == 2
    assert "warning" not in capsys.readouterr().err
    assert main(["--recipe", "stack-small-state", *common]) == 2
    assert "warning" not in capsys.readouterr().err


def test_the_recipe_lands_in_config_json_and_is_a_label_on_resume(tmp_path, capsys):
    from test_agent_train_cli import TINY

    # synthetic-tiny is the tests' tiny run
    tiny = dataclasses.replace(
        tyro.cli(TrainConfig, args=TINY + ["--total-env-steps", "200"]), recipe="synthetic-tiny"
    )
    assert differences(recipes.build("synthetic-tiny"), tiny, ignore=("progress",)) == {}

    out = ["--output-dir", str(tmp_path), "--run-name", "r", "--no-tensorboard", "--eval-episodes", "1"]
    assert main(["--recipe", "synthetic-tiny", "--no-progress", *out, "--total-env-steps", "20"]) == 0
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["recipe"] == "synthetic-tiny" and saved["total_env_steps"] == 20
    assert TrainConfig.from_dict(saved).recipe == "synthetic-tiny"
    # the same settings spelled as flags resume it: the recipe is how they were given, not a setting
    capsys.readouterr()
    assert main(TINY + out + ["--resume", str(tmp_path / "r"), "--total-env-steps", "24"]) == 0
    assert json.loads((tmp_path / "r" / "config.json").read_text())["recipe"] is None
    # a run written before the setting existed reads back with none, and resumes with or without one
    del saved["recipe"]
    assert TrainConfig.from_dict(saved).recipe is None
    defaults = TrainConfig().to_dict()
    for now in (None, "synthetic-tiny"):
        assert config_mismatch(saved, {**saved, "recipe": now}, defaults) == []


def command_flags(results: str) -> list[str]:
    """The mv-train flags of a results run's command.txt (its first mv-train command)."""
    text = (ROOT / results / "command.txt").read_text().splitlines()[0]
    command = next(c.strip() for c in text.split(";") if c.strip().startswith("mv-train "))
    return shlex.split(command.split(" (")[0])[1:]


STATE_RECIPES = ["stack-large-state", "stack-small-state", "insertion-state"]


@pytest.mark.parametrize("name", STATE_RECIPES)
def test_a_state_recipe_is_the_command_of_its_results_run(name):
    recipe = recipes.get(name)
    assert (
        recipe.source
        == {
            "stack-large-state": "results/stack_large__state_mlp__offline_cql1",
            "stack-small-state": "results/stack_small__state_mlp_rel_sorted__offline",
            "insertion-state": "results/insertion__state_mlp_rel_sorted__recipe_q0",
        }[name]
    )
    ran = tyro.cli(TrainConfig, args=command_flags(recipe.source))
    cfg = recipes.build(name, demo_dir=ran.demo_dir, run_name=ran.run_name)
    assert differences(cfg, ran) == {}
    assert ran.demo_dir is not None and ran.run_name is not None and cfg.recipe == name
    assert recipe.replaces.split("; ")[-1] == command_flags_line(ran, recipe)


def test_the_state_recipes_of_the_tasks_with_blocks_to_choose_from_sort_them():
    """Stacking II and Insertion read the blocks in one order (their sources' encoder); Stacking I,
    one block to pick, keeps state_mlp; the state settings beside the encoder are shared."""
    demos = Path("demos")
    encoders = {n: recipes.build(n, demo_dir=demos).encoder for n in STATE_RECIPES}
    assert encoders == {
        "stack-large-state": "state_mlp",
        "stack-small-state": "state_mlp_rel_sorted",
        "insertion-state": "state_mlp_rel_sorted",
    }
    large, small = (recipes.build(n, demo_dir=demos) for n in ("stack-large-state", "stack-small-state"))
    assert differences(large, small, ignore=("recipe", "task", "encoder", "resolution")) == {}
    insertion = recipes.build("insertion-state", demo_dir=demos)
    assert (insertion.head_hidden, insertion.cem.num_samples, insertion.cem.iterations) == (128, 16, 2)
    assert "--encoder state_mlp_rel_sorted" in recipes.get("insertion-state").replaces


def command_flags_line(ran: TrainConfig, recipe: recipes.Recipe) -> str:
    """The recipe's own command as its results run gave it, with the paths placeholders."""
    flags = " ".join(command_flags(recipe.source)).replace(str(ran.demo_dir), "DIR")
    return "mv-train " + flags.replace(f" --run-name {ran.run_name}", "")


USER_PATHS = ("output_dir", "run_name", "demo_dir", "pretrain_state_dir", "pretrained_from", "resume")


@pytest.mark.parametrize("name", [n for n, r in recipes.RECIPES.items() if r.source])
def test_a_recipe_is_the_config_json_of_its_results_run(name):
    """Every setting a kept run's config.json holds (a run predates the settings it lacks) is the
    recipe's: a change of TrainConfig's defaults that would change a recipe shows here."""
    recipe = recipes.get(name)
    saved = upgrade_config_dict(json.loads((ROOT / recipe.source / "config.json").read_text()))
    paths = {k: saved[k] for k in ("demo_dir", "pretrain_state_dir") if saved.get(k)}
    cfg = flat(recipe.config(**{k: Path(v) for k, v in paths.items()}))
    ran = {}
    for k, v in saved.items():
        ran.update({f"{k}.{n}": w for n, w in v.items()} if isinstance(v, dict) else {k: v})
    skip = (*USER_PATHS, "progress")
    if ran.get("recipe") is None:  # a run given its settings as flags, before they were this recipe's
        skip += ("recipe",)
    diff = {k: (cfg.get(k), v) for k, v in ran.items() if k not in skip and cfg.get(k) != v}
    if "act_cem_samples" in diff:  # a run made before acting had its own default: its score is
        # mv-eval's, acting with the recipe's samples
        assert f"--cem-samples {cfg['act_cem_samples']}" in (ROOT / recipe.source / "command.txt").read_text()
        del diff["act_cem_samples"]
    assert diff == {}


def test_kept_runs_from_before_recipes_load_with_none_and_are_their_recipes():
    from mv_maniskill.agents.run import load_run

    for name in ("stack-large-state", "stack-large-image"):
        recipe = recipes.get(name)
        cfg, _, raw, _ = load_run(ROOT / recipe.source)
        assert "recipe" not in raw and cfg.recipe is None
        paths = {k: getattr(cfg, k) for k in ("demo_dir", "pretrain_state_dir") if getattr(cfg, k)}
        ours = recipe.config(**paths, run_name=cfg.run_name, output_dir=cfg.output_dir)
        skip = ("recipe", "progress", "act_cem_samples")  # acting: see the config.json test above
        assert differences(ours, cfg, ignore=skip) == {}, name


# the bash driver's (scripts/recipe.sh's) qlearn before --recipe: every flag of the mv-train command line it wrote
def old_qlearn_flags(env: dict[str, str], seed: int) -> list[str]:
    encoder = env.get("ENCODER", "mv_dropout")
    updates = 2 if encoder.startswith("sv_") else 1
    pretrain = env.get("PRETRAIN", str(16000 * updates))
    offline = env.get("OFFLINE", str(5000 * updates))
    encoder_args = ["--readout-head", "view_mlp"]
    if encoder == "mv_dropout":
        encoder_args += ["--dropout-all-views", "0.5"]
    elif encoder == "mv_qagg":
        encoder_args = ["--readout-head", "per_view"]
    task = env.get("TASK", "MVStackLarge-v1")
    demos = env.get("DEMOS", "300")
    out = env.get("OUT", f"runs/recipe_{task}_{demos}")
    source = env.get("DEMOS_FROM") or out
    images = f"{out}/demos_rgbd" if encoder == "sv_rgbd" else f"{source}/demos_rgb"
    flags = [
        "--task", task, "--encoder", encoder, *encoder_args,
        "--tower", "deep_spatial_softmax", "--demo-dir", images, "--state-readout", "--freeze-encoder",
        "--offline-updates", offline, "--total-env-steps", "2", "--num-envs", "2",
        "--eval-episodes", env.get("TRAIN_EVAL", "20"),
        "--offline-eval-interval", "2500", "--learner.n-step", "3", "--embed-dim", "256", "--learner.lr", "1e-4",
        "--head-merge", "concat", "--layer-norm", "--action-features", "canonical", "--demo-fraction", "0.5",
        "--learner.mc-bound", "--learner.cql-weight", "1.0", "--cem.num-samples", "32", "--cem.num-elites", "4",
        "--cem.iterations", "3", "--learner.precision", "bfloat16", "--replay-episodes", "1000",
        "--checkpoint-interval", "1000", "--cache-estimates", "--no-progress",
        "--seed", str(int(env.get("SEED_BASE", "0")) + seed), "--output-dir", out, "--run-name", f"q{seed}",
    ]  # fmt: skip
    pretrained = env.get("PRETRAINED_FROM", "")
    if seed == 0 and not pretrained:
        return flags + ["--pretrain-state-dir", f"{source}/demos_state", "--pretrain-updates", pretrain,
                        "--pretrain-keypoints", "1.0"]  # fmt: skip
    return flags + ["--pretrained-from", pretrained or f"{out}/q0"]


RECIPE_SH_CASES = [
    {},
    {"ENCODER": "mv_towers", "DEMOS_FROM": "runs/recipe_sl_300", "OUT": "runs/recipe_sl_300_mv_towers"},
    {"ENCODER": "mv_qagg", "SEED_BASE": "5"},
    {"ENCODER": "mv_siamese"},
    {"ENCODER": "sv_shoulder", "TRAIN_EVAL": "4"},
    {"ENCODER": "sv_rgbd", "DEMOS_FROM": "runs/recipe_sl_300_sv_shoulder"},
    {"TASK": "MVInsertion-v1", "OUT": "runs/recipe_ins_300", "DEMOS": "2000"},
    {"OFFLINE": "2500", "PRETRAINED_FROM": "runs/recipe_sl_300/q0", "OUT": "runs/recipe_sl_300_u2500"},
    {"PRETRAIN": "8000"},
]


@pytest.mark.parametrize(
    "env", RECIPE_SH_CASES, ids=lambda e: "_".join(f"{k}={v}" for k, v in e.items()) or "default"
)
def test_recipe_driver_trains_the_settings_of_the_old_flags(env):
    """``--recipe stack-large-image`` with the flags mv-recipe passes (scripts/recipe.sh's knobs
    ``env`` as its flags) is, setting by setting, the TrainConfig the old command line gave, for the
    pretraining run q0 and a run q2 starting from it."""
    from test_recipe_driver import flags

    from mv_maniskill.cli import recipe as driver

    cfg = tyro.cli(driver.RecipeConfig, args=flags(env))
    for seed in (0, 2):
        new = driver.qlearn_args(cfg, seed)
        assert new[:2] == ["--recipe", "stack-large-image"]
        old = tyro.cli(TrainConfig, args=old_qlearn_flags(env, seed))
        parsed = parse(new)
        assert differences(parsed, old) == {}
        assert parsed.recipe == "stack-large-image" and old.recipe is None
