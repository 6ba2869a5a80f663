"""``mv-eval``: evaluate a trained agent on every subset of its cameras (the paper's Table I).

Example::

    mv-eval --run runs/MVStackLarge-v1__mv_dropout__0__20261212-230000 --episodes 50

Loads ``checkpoint.pt`` of a run folder written by ``mv-train``, and for each non-empty subset of the
views the agent was trained on (all views, each pair, each single view) runs greedy CEM episodes
with the other views masked out (never replaced by blank images). Prints a Markdown table and writes
``eval_subsets.csv`` and ``eval_subsets.png`` into the run folder (or ``--out``). The CSV is
rewritten after every cell, and a cell already there for the same checkpoint (SHA-1), seed, episode
count, backend and CEM settings is reused: a killed evaluation run again redoes only the cells it
had not finished. Rows of other settings stay in the CSV (a row is keyed by its subset and
settings); ``mv-table`` shows per subset the row at training noise with the most episodes. One
evaluation writes a folder at a time (:class:`mv_maniskill.data.FolderLock`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from mv_maniskill.agents.networks import QEnsemble
from mv_maniskill.agents.run import load_agent, run_folder, write_ensemble
from mv_maniskill.data import LOCK_FILE, FolderLock
from mv_maniskill.interface import EVAL_SEED


@dataclass
class EvalConfig:
    """Success rate of a trained agent on each subset of its camera views."""

    run: Path
    """Run folder written by mv-train (holds checkpoint.pt and config.json), or a folder that stands
    for an ensemble (its ensemble.json, written by an evaluation with --ensemble)."""
    episodes: int = 50
    """Greedy episodes per view subset."""
    subsets: tuple[str, ...] = ()
    """Subsets to evaluate, each as camera names joined by '+', e.g. shoulder+left (default: all non-empty subsets)."""
    num_envs: int = 2
    """Parallel environments."""
    backend: str = "cpu"
    """Simulation backend: cpu or gpu."""
    seed: int = EVAL_SEED
    """Seed of the evaluation episodes (the same for every subset, so subsets see the same scenes)."""
    out: Path | None = None
    """Folder for eval_subsets.csv / .png (default: the run folder)."""
    cem_samples: int | None = None
    """CEM samples per iteration when acting (default: the run's act_cem_samples, else its cem's); more samples maximise
    the Q-function more closely at a cost in time per step (``scripts/lab/cem_regret.py`` measures both)."""
    cem_iterations: int | None = None
    """CEM iterations when acting (default: the run's own setting)."""
    cem_min_std: float | None = None
    """Floor on the acting CEM's standard deviation, in action units (default: the run's
    act_cem_min_std, else its cem's 0.05, i.e. 5 mm); with enough iterations 0.005 acts to half a
    millimetre, which doubled an Insertion agent's success near the seat (docs/results.md)."""
    camera_noise: float | None = None
    """Std of the per-episode noise on each camera's eye, look-at point and up vector at evaluation
    (default: the task's 0.01, what training saw; larger values test drift beyond training)."""
    bin_noise: float | None = None
    """Scale of the bins' position noise at evaluation (default: the task's 1.0, the paper's ranges)."""
    video: int = 0
    """Greedy episodes per subset written as MP4 to OUT/videos/<subset>_<k>.mp4 (the views side by
    side, masked views grey, step, gripper, command and outcome on the frame); cells are then
    evaluated afresh, not reused."""
    ensemble: tuple[Path, ...] = ()
    """Further run folders whose Q-networks act together with RUN's as one ensemble: an action's
    value is the mean of the members' Q-value probabilities (same task and views required; needs
    --out, and the cells are keyed on every member's checkpoint). OUT then stands for the ensemble
    (ensemble.json lists the members): --run OUT, mv-drift OUT and mv-table OUT read it as one agent."""
    pessimism: float = 0.0
    """An ensemble's pessimism when acting: an action's value is the members' mean Q-value
    probability less this many times their standard deviation (a lower confidence bound, so the
    ensemble prefers actions its members agree on; below 0 an upper one); 0: the mean. Needs an ensemble (--ensemble, an
    ensemble folder, or a run trained with --critics)."""
    video_scale: int = 4
    """Upscaling of the rendered views in the videos (nearest neighbour)."""
    progress: bool = True
    """Show a progress bar."""


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a success rate (sensible at 0 and n successes, unlike p +- 2 SE)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def all_subsets(views: tuple[str, ...]) -> list[tuple[str, ...]]:
    """Non-empty subsets of ``views``, largest first, each in the order of ``views`` (Table I's columns)."""
    return [c for k in range(len(views), 0, -1) for c in itertools.combinations(views, k)]


def parse_subsets(names: tuple[str, ...], views: tuple[str, ...]) -> list[tuple[str, ...]]:
    if not names:
        return all_subsets(views)
    out = []
    for name in names:
        cams = tuple(c for c in name.split("+") if c)
        for c in cams:
            if c not in views:
                raise ValueError(
                    f"camera {c!r} in subset {name!r} was not seen in training; the agent's views are {', '.join(views)}"
                )
        if not cams:
            raise ValueError(
                f"empty subset {name!r}; give camera names joined by '+', e.g. {'+'.join(views)}"
            )
        out.append(tuple(v for v in views if v in cams))
    return out


def acting_cem(tcfg, samples: int | None = None, iterations: int | None = None, min_std: float | None = None):
    """The maximiser a run (a :func:`load_run` config) acts with (:meth:`TrainConfig.act_cem`);
    ``samples``, ``iterations`` and ``min_std`` override it."""
    from mv_maniskill.agents.cem import CEMSampler

    c = tcfg.act_cem().config
    return CEMSampler(
        dataclasses.replace(
            c,
            num_samples=samples or c.num_samples,
            iterations=iterations or c.iterations,
            min_std=c.min_std if min_std is None else min_std,
        )
    )


LEGACY_ROW_SETTINGS = {"cem_min_std": "0.05", "pessimism": "0.0"}
"""What rows written before a setting was a column were evaluated with."""


EVAL_COLUMNS = ("views", "episodes", "success", "wilson_low", "wilson_high")
"""Columns every reader of ``eval_subsets.csv`` relies on."""


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of an ``eval_subsets.csv`` (none when it does not exist); ``ValueError`` naming it
    when it is damaged (:func:`mv_maniskill.data.read_csv`)."""
    from mv_maniskill.data import read_csv

    if not path.exists():
        return []
    return read_csv(path, EVAL_COLUMNS, "mv-eval table (eval_subsets.csv)")


def parse_row(r: dict[str, str]) -> dict:
    """A row of ``eval_subsets.csv`` with its numbers as numbers."""
    ints = {"num_views", "episodes", "cem_samples", "cem_iterations", "seed"}
    out: dict = {}
    for k, v in r.items():
        try:
            out[k] = (
                int(v)
                if k in ints
                else (v if k in {"views", "checkpoint", "backend", "camera_noise", "bin_noise"} else float(v))
            )
        except (TypeError, ValueError):
            out[k] = v
    return out


def run(cfg: EvalConfig) -> list[dict]:
    """Evaluate ``cfg.run`` on its view subsets (see the module docstring); returns the rows of this
    evaluation. ``eval_subsets.csv`` keeps the rows of every other subset and setting stored before."""
    if cfg.video < 0 or cfg.video_scale < 1:
        raise ValueError(
            f"video must be at least 0 and video_scale at least 1, got {cfg.video} and {cfg.video_scale}"
        )
    if cfg.episodes < 1 or cfg.num_envs < 1:
        raise ValueError(f"episodes and num_envs must be at least 1, got {cfg.episodes} and {cfg.num_envs}")
    if cfg.ensemble and cfg.out is None:
        raise ValueError("an ensemble's cells are not one run's; pass --out for them")
    if cfg.ensemble and any(Path(cfg.out).resolve() == Path(m).resolve() for m in (cfg.run, *cfg.ensemble)):
        raise ValueError(
            f"--out {cfg.out} is a member of the ensemble; give the ensemble a folder of its own"
        )
    if not math.isfinite(cfg.pessimism):
        raise ValueError(f"pessimism must be a finite number, got {cfg.pessimism}")
    tcfg, qnet, _, env_steps, members = load_agent(cfg.run, cfg.ensemble)
    if cfg.pessimism != 0:
        if not isinstance(qnet, QEnsemble):
            raise ValueError(
                f"--pessimism weighs the disagreement of an ensemble's members; {cfg.run} is one "
                "Q-network (add --ensemble RUN ..., or give an ensemble folder)"
            )
        qnet.pessimism = cfg.pessimism
    out = Path(cfg.out or (cfg.run if cfg.run.is_dir() else cfg.run.parent))
    created = not out.exists()
    lock = FolderLock(out)  # one writer of the evaluation's files
    try:
        return _run(cfg, out, tcfg, qnet, env_steps, members)
    except BaseException:
        if created and not any(p.name != LOCK_FILE for p in out.iterdir()):
            shutil.rmtree(out, ignore_errors=True)
        raise
    finally:
        lock.release()


def _run(cfg: EvalConfig, out: Path, tcfg, qnet, env_steps: int, members: list[Path]) -> list[dict]:
    """:func:`run` as the one writer of ``out``."""
    from mv_maniskill.agents.collect import QPolicy, evaluate
    from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS
    from mv_maniskill.data import atomic_write_csv
    from mv_maniskill.envs import make_envs
    from mv_maniskill.tasks import is_simulated

    digest = "+".join(run_folder(m).checkpoint_digest() for m in members)
    if (cfg.camera_noise is not None or cfg.bin_noise is not None) and not is_simulated(tcfg.task):
        raise ValueError(
            f"{tcfg.task} has no cameras or bins to move; camera and bin noise are the simulated tasks'"
        )
    if len(members) > 1 and cfg.ensemble:
        write_ensemble(cfg.out, members)  # the folder of its cells now stands for the ensemble
    if tcfg.encoder in PRIVILEGED_ENCODERS and not cfg.subsets:
        # a privileged-state agent sees no camera, so every subset would be the same evaluation
        print(f"{tcfg.encoder} reads privileged state, not images: one evaluation, no view subsets")
        subsets = [tuple(tcfg.views)]
    else:
        subsets = parse_subsets(cfg.subsets, tcfg.views)
    tcfg.backend = cfg.backend
    cem = acting_cem(tcfg, cfg.cem_samples, cfg.cem_iterations, cfg.cem_min_std)
    same = dict(
        seed=str(cfg.seed),
        checkpoint=digest,
        backend=cfg.backend,
        episodes=str(cfg.episodes),
        cem_samples=str(cem.config.num_samples),
        cem_iterations=str(cem.config.iterations),
        cem_min_std=str(cem.config.min_std),
        pessimism=str(float(cfg.pessimism)),
        camera_noise="" if cfg.camera_noise is None else str(cfg.camera_noise),
        bin_noise="" if cfg.bin_noise is None else str(cfg.bin_noise),
    )
    names = ["state" if tcfg.encoder in PRIVILEGED_ENCODERS else "+".join(sub) for sub in subsets]
    stored = read_rows(out / "eval_subsets.csv")

    def settings_match(r: dict[str, str]) -> bool:
        def stored_setting(k: str):  # a row from before a column existed has it empty or absent
            return r.get(k) or LEGACY_ROW_SETTINGS.get(k, r.get(k))

        return all(stored_setting(k) == v for k, v in same.items())

    done = {r["views"]: parse_row(r) for r in stored if cfg.video == 0 and settings_match(r)}
    # rows of other settings (or of subsets not evaluated now) stay as they are: a row is keyed by
    # its subset and settings, and only this evaluation's own cells are written again
    kept = [r for r in stored if not (settings_match(r) and r["views"] in names)]
    if done:
        print(
            f"reusing {sum(n in done for n in names)} finished cell(s) of {out / 'eval_subsets.csv'} (same checkpoint, seed, episodes and CEM)"
        )
    rows: list[dict] = []

    def save() -> None:  # after every cell: a killed evaluation keeps what it finished
        table = kept + rows + [done[n] for n in names[len(rows) :] if n in done]
        fields = list(dict.fromkeys(k for r in table for k in r))
        atomic_write_csv(out / "eval_subsets.csv", table, fields)

    drift = {
        k: v for k, v in (("camera_noise", cfg.camera_noise), ("bin_noise", cfg.bin_noise)) if v is not None
    }
    envs = (
        make_envs(tcfg, min(cfg.num_envs, cfg.episodes), **drift)
        if any(n not in done for n in names)
        else None
    )
    try:
        bar = tqdm(subsets, desc="view subsets", disable=not cfg.progress)
        for sub, name in zip(bar, names):
            bar.set_postfix_str("+".join(sub))
            if name in done:
                rows.append(done[name])
                continue
            mask = [v in sub for v in tcfg.views]
            policy = QPolicy(qnet, cem, torch.Generator().manual_seed(cfg.seed), view_mask=mask)
            t = time.perf_counter()
            eps: list[dict] = []
            m = evaluate(
                envs,
                policy,
                list(range(len(tcfg.views))),
                cfg.episodes,
                tcfg.uses_depth,
                seed=cfg.seed,
                episodes_out=eps,
            )
            if cfg.video > 0 and tcfg.encoder not in PRIVILEGED_ENCODERS:
                from mv_maniskill.video import episode_frames, write_video

                (out / "videos").mkdir(exist_ok=True)
                for k, ep in enumerate(eps[: cfg.video]):
                    frames = episode_frames(ep, tcfg.views, mask, cfg.video_scale)
                    write_video(frames, out / "videos" / f"{name}_{k}.mp4")
            n = int(m["eval/episodes"])
            p = m["eval/success"]
            lo, hi = wilson_interval(round(p * n), n)
            rows.append(
                dict(
                    views=name,
                    num_views=len(sub),
                    episodes=n,
                    success=p,
                    stderr=float(np.sqrt(p * (1 - p) / n)),
                    wilson_low=lo,
                    wilson_high=hi,
                    mean_return=m["eval/return"],
                    mean_length=m["eval/length"],
                    wall_s=time.perf_counter() - t,
                    cem_samples=cem.config.num_samples,
                    cem_iterations=cem.config.iterations,
                    cem_min_std=cem.config.min_std,
                    pessimism=float(cfg.pessimism),
                    seed=cfg.seed,
                    checkpoint=digest,
                    backend=cfg.backend,
                    camera_noise=same["camera_noise"],
                    bin_noise=same["bin_noise"],
                )
            )
            save()
    finally:
        if envs is not None:
            envs.close()
    save()
    _plot(
        rows,
        out / "eval_subsets.png",
        f"{tcfg.task} {tcfg.encoder} after {env_steps} env steps"
        + (f", ensemble of {len(members)}" if len(members) > 1 else ""),
    )
    print(
        f"\n{tcfg.task}, encoder {tcfg.encoder}, {env_steps} env steps, {cfg.episodes} episodes per subset\n"
    )
    print("| views at runtime | success | Wilson 95 % | episodes |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['views']} | {100 * r['success']:.1f} % | {100 * r['wilson_low']:.1f}-{100 * r['wilson_high']:.1f} | {r['episodes']} |"
        )
    print(f"\nwrote {out / 'eval_subsets.csv'} and {out / 'eval_subsets.png'}")
    return rows


def _plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.2 * len(rows) + 2, 3.5))
    x = np.arange(len(rows))
    ax.bar(
        x,
        [100 * r["success"] for r in rows],
        yerr=[100 * r["stderr"] for r in rows],
        color="tab:blue",
        capsize=3,
    )
    ax.set_xticks(x, [r["views"].replace("+", "\n+") for r in rows], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    from mv_maniskill.data import atomic_write_figure

    atomic_write_figure(fig, path, dpi=90)


def main(argv: list[str] | None = None) -> int:
    from .common import run_cli

    cfg = tyro.cli(EvalConfig, args=argv)
    return run_cli("mv-eval", lambda: run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
