"""The run folder: one object for what a training run keeps on disk.

    run = RunFolder("runs/my_run")
    run.write_config(cfg)          # config.json (TrainConfig.from_dict reads it back, field for field)
    run.save_checkpoint(state)     # checkpoint.pt, atomically: tensors and plain data only
    run.check_new(cfg)             # UsageError unless the folder is new (or this run's unstarted start)
    ckpt = run.resume_checkpoint(cfg)   # one-line UsageError naming every setting that differs
    log = run.metrics()            # metrics.csv (long format) and TensorBoard events
    run.plot(log)                  # learning_curve.png
    run.discard_after(...)         # what a killed run wrote after its last checkpoint
    cfg, qnet, raw, env_steps = run.load()   # mv-eval and the scripts load a run this way

Checkpoints load with ``torch.load(..., weights_only=True)`` (:func:`read_checkpoint`): no code runs
when a run is read, and a file that is not a checkpoint is refused with one line naming it. A run
folder has one writer at a time (:class:`mv_maniskill.data.FolderLock`).

Layout of a run folder: ``config.json``, ``checkpoint.pt``, ``metrics.csv``, ``tensorboard/``,
``learning_curve.png``, ``episodes/`` (the collected episodes), ``demos/`` (recorded demonstrations
of the synthetic task), and what the evaluation commands add (``eval_subsets.csv`` ...).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch

from mv_maniskill.agents.config import TrainConfig, upgrade_config_dict
from mv_maniskill.agents.encoders import encoder_class
from mv_maniskill.agents.networks import QEnsemble
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import (
    LOCK_FILE,
    EpisodeDir,
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_figure,
    atomic_write_text,
    check_fields,
    first_line,
    read_json,
)

RESUMABLE_CHANGES = frozenset(
    {
        "resume",
        "total_env_steps",
        "output_dir",
        "run_name",
        "progress",
        "torch_threads",
        "offline_eval_interval",
        "pretrain_checkpoint_seconds",  # when a pretraining saves, not what it computes
        "ray_address",
        "recipe",  # how the settings were spelled (a preset or flags), not a setting
    }
)
"""Config fields that may differ between a checkpoint and the run resuming it."""


# -- checkpoints: tensors and plain data only -----------------------------------------------------
def _numpy_array_globals() -> list:
    """What unpickling a numpy array of numbers needs (``numpy.random.get_state()``'s key array, in
    checkpoints written before they held plain data only): its reconstructor, ``ndarray``, ``dtype``
    and the number dtypes' classes. Nothing here calls anything but numpy's array constructor."""
    import numpy as np

    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy 1
        from numpy.core.multiarray import _reconstruct
    numbers = [type(np.dtype(t)) for t in "?bBhHiIlLqQefd"]  # numpy.dtypes.UInt32DType ...
    return [_reconstruct, np.ndarray, np.dtype, *numbers]


PLAIN = (str, int, float, bool, type(None))


def plain_state(obj: Any) -> Any:
    """``obj`` with numpy arrays and scalars as lists and Python numbers (tensors, dicts, lists and
    tuples kept): what a checkpoint holds, so that it loads with ``weights_only=True``."""
    import numpy as np

    if isinstance(obj, dict):
        return {k: plain_state(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(plain_state(v) for v in obj)
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    return obj


def _foreign(obj: Any, where: str = "") -> str | None:
    """Where in ``obj`` something lies that is not a tensor or plain data (None where nothing)."""
    import numpy as np

    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str | int):
                return f"{where}[{k!r}]"
            bad = _foreign(v, f"{where}.{k}" if where else str(k))
            if bad:
                return bad
        return None
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            bad = _foreign(v, f"{where}[{i}]")
            if bad:
                return bad
        return None
    if isinstance(obj, (torch.Tensor, *PLAIN)):
        return None
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return None
    return f"{where} ({type(obj).__name__})"


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The state an mv-train checkpoint at ``path`` holds, loaded with ``weights_only=True`` (no code
    runs; the only globals allowed beyond torch's own rebuild numpy arrays of numbers). ``UsageError``
    naming the file when it is damaged, not a checkpoint, or holds anything but tensors and plain
    data: a config, counters and the learner's weights."""
    path = Path(path)
    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UsageError(f"no checkpoint at {path}; pass a run folder written by mv-train") from None
    except Exception as e:  # pickle.UnpicklingError, RuntimeError, EOFError, zip errors ...
        # torch's message names what it refused on a line of its own, amid lines of advice
        advice = ("Weights only load failed", "Please file", "Check the documentation")
        lines = [x.strip().removeprefix("WeightsUnpickler error:").strip() for x in str(e).splitlines()]
        lines = [x for x in lines if x and not x.startswith(advice)]
        why = lines[0] if "Weights only load failed" in str(e) and lines else first_line(e)
        raise UsageError(
            f"{path} is not a valid mv-train checkpoint ({why}); nothing of it was run"
        ) from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("config"), dict):
        raise UsageError(f"{path} is not an mv-train checkpoint (it holds no config)")
    bad = _foreign(ckpt)
    if bad:
        raise UsageError(f"{path} is not an mv-train checkpoint: {bad} is neither a tensor nor plain data")
    try:
        check_fields(path, ckpt["config"], CONFIG_FIELDS, "mv-train checkpoint's config")
        missing = [k for k in ("task", "encoder", "views") if k not in ckpt["config"]]
        if missing:
            raise ValueError(f"{path} is not an mv-train checkpoint: its config lacks {', '.join(missing)}")
        check_fields(path, ckpt, {"env_steps": "index", "episodes_written": "index"}, "mv-train checkpoint")
    except ValueError as e:
        raise UsageError(str(e)) from None
    learner = ckpt.get("learner")
    if (
        not isinstance(learner, dict)
        or not isinstance(learner.get("q"), dict)
        or not learner["q"]
        or not all(isinstance(v, torch.Tensor) for v in learner["q"].values())
    ):
        raise UsageError(f"{path} is not an mv-train checkpoint (it lacks the learner's weights)")
    if SHARED_KEY in learner:
        shared = _read_shared(path, learner.pop(SHARED_KEY))
        both = sorted(shared.keys() & learner["q"].keys())
        if both:
            raise UsageError(f"{path} holds {both[0]} itself and in its shared weights; it is damaged")
        learner["q"] = {**shared, **learner["q"]}
    return ckpt


# -- weights shared by the members of an ensemble --------------------------------------------------
SHARED_KEY = "q_shared"
"""The learner entry of a checkpoint whose Q-network weights lie partly in a shared file: ``{"file":
name relative to the checkpoint's folder, "sha256": that file's digest}``. The Q-seeds of an ensemble
share their frozen towers and read-out; :func:`share_weights` stores those once."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_shared(path: Path, ref: Any) -> dict[str, torch.Tensor]:
    """The shared weights a checkpoint at ``path`` names in ``ref``; ``UsageError`` when the reference
    is malformed, the file is missing, its digest differs or it holds anything but tensors."""
    if not (
        isinstance(ref, dict) and isinstance(ref.get("file"), str) and isinstance(ref.get("sha256"), str)
    ):
        raise UsageError(f"{path}: its {SHARED_KEY} entry is not {{'file': str, 'sha256': str}}")
    file = (path.parent / ref["file"]).resolve()
    if not file.is_file():
        raise UsageError(f"{path} keeps part of its weights in {file}, which is missing")
    if _sha256(file) != ref["sha256"]:
        raise UsageError(f"{file} is not the shared weights {path} was written with (its sha256 differs)")
    try:
        shared = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UsageError(f"{file} is not a valid shared-weights file ({first_line(e)})") from None
    if not isinstance(shared, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in shared.items()
    ):
        raise UsageError(f"{file} is not a shared-weights file: it holds more than named tensors")
    return shared


def share_weights(checkpoints: list[Path], folder: Path) -> tuple[Path, int]:
    """Store the Q-network weights that every one of ``checkpoints`` holds identically once, in
    ``folder/q_shared_<digest>.pt``, and rewrite each checkpoint to hold only its own weights and a
    reference to that file. Each file is written atomically, the shared one first, so a stop at any
    point leaves every checkpoint loadable. Returns the shared file and its size in bytes."""
    if len(checkpoints) < 2:
        raise UsageError(f"sharing weights needs two checkpoints or more, not {len(checkpoints)}")
    ckpts = [read_checkpoint(p) for p in checkpoints]  # full weights, earlier sharing undone
    first = ckpts[0]["learner"]["q"]
    same = {
        k: v
        for k, v in first.items()
        if all(k in c["learner"]["q"] and torch.equal(v, c["learner"]["q"][k]) for c in ckpts[1:])
    }
    if not same:
        raise UsageError(f"{', '.join(map(str, checkpoints))} share no weights")
    for path, ck in zip(checkpoints, ckpts):
        if ck["learner"]["q"].keys() <= same.keys():
            raise UsageError(f"{path} holds no weights of its own: it is a copy of another member")
    buf = io.BytesIO()
    torch.save({k: v.contiguous().clone() for k, v in same.items()}, buf)
    digest = hashlib.sha256(buf.getvalue()).hexdigest()
    shared = Path(folder) / f"q_shared_{digest[:12]}.pt"
    atomic_write_bytes(shared, lambda f: f.write(buf.getvalue()))
    for path, ck in zip(checkpoints, ckpts):
        learner = ck["learner"]
        learner["q"] = {k: v for k, v in learner["q"].items() if k not in same}
        rel = os.path.relpath(shared.resolve(), Path(path).resolve().parent)
        learner[SHARED_KEY] = {"file": rel, "sha256": digest}
        atomic_write_bytes(path, lambda f, ck=ck: torch.save(plain_state(ck), f))
    return shared, len(buf.getvalue())


CONFIG_FIELDS = {
    "task": "str",
    "encoder": "str",
    "views": "names",
    "resolution": "count",
    "seed": "index",
}
"""The kinds of the run settings every reader of a run relies on (see :func:`check_fields`)."""


def read_config_json(
    path: str | Path, required: tuple[str, ...] = ("task", "encoder", "views")
) -> dict[str, Any]:
    """A run's ``config.json`` (as :meth:`RunFolder.write_config` wrote it); ``ValueError`` naming the
    file when it is damaged, lacks a ``required`` setting, or its task, encoder or views (where
    present) are not names."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path.parent} holds no config.json; pass run folders written by mv-train")
    c = read_json(path, "run's config.json")
    missing = [k for k in required if k not in c]
    if missing:
        raise ValueError(f"{path} is not a run's config.json: it lacks {', '.join(missing)}")
    check_fields(path, c, CONFIG_FIELDS, "run's config.json")
    return c


# -- logging ---------------------------------------------------------------------------------------
class MetricsLog:
    """Append-only long-format CSV: ``env_step,update,key,value``; with ``tensorboard_dir``, the same
    scalars as TensorBoard event files too (step = updates, the one counter that always grows; env
    steps are the scalar ``progress/env_steps``)."""

    HEADER = ["env_step", "update", "key", "value"]

    def __init__(self, path: Path, tensorboard_dir: Path | None = None):
        self.path = path
        if not path.exists():
            atomic_write_text(path, ",".join(self.HEADER) + "\n")
        self.tensorboard_dir = tensorboard_dir
        self.writer = None
        self.purge_step: int | None = None

    def truncate_after(self, env_step: int, update: int | None = None) -> None:
        """Drop rows logged after ``env_step`` (or after ``update`` updates): they belong to a run
        killed after its last checkpoint. TensorBoard's events past ``update`` are purged as well."""
        rows = [
            r
            for r in self.rows()
            if int(r["env_step"]) <= env_step and (update is None or int(r["update"]) <= update)
        ]
        atomic_write_csv(self.path, rows, self.HEADER)
        self.close()  # the next write reopens the event files, purging what lies past ``update``
        self.purge_step = None if update is None else update + 1

    def _tensorboard(self):
        """The event-file writer, opened on first use (None without ``tensorboard_dir``)."""
        if self.writer is None and self.tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is a dependency; a broken install only loses the events
                warnings.warn("tensorboard is not installed; metrics go to metrics.csv only", stacklevel=3)
                self.tensorboard_dir = None
                return None
            self.writer = SummaryWriter(str(self.tensorboard_dir), purge_step=self.purge_step)
            self.purge_step = None
        return self.writer

    def log(self, env_step: int, update: int, metrics: dict[str, float]) -> None:
        with open(self.path, "a", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            for k, v in metrics.items():
                w.writerow([env_step, update, k, f"{v:.6g}"])
        writer = self._tensorboard()
        if writer is not None:
            writer.add_scalar("progress/env_steps", env_step, update)
            for k, v in metrics.items():
                writer.add_scalar(k, v, update)
            writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def rows(self) -> list[dict[str, str]]:
        """The logged rows; a last line cut short by a killed writer is left out, and a row that is
        not ``int,int,key,number`` is a ``ValueError`` naming the file and the line."""
        with open(self.path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("value") not in (None, "")]
        for r in rows:
            try:
                int(r["env_step"]), int(r["update"]), float(r["value"])
            except (KeyError, TypeError, ValueError):
                raise ValueError(
                    f"{self.path} is damaged: a row ({', '.join(map(str, r.values()))}) is not "
                    "env_step,update,key,value"
                ) from None
        return rows


def plot_curve(log: MetricsLog, path: Path, title: str) -> None:
    """Draw the learning curve to ``path`` (PNG): success against env steps and against wall time,
    Q-values against the Monte-Carlo returns of the same replay samples (over-estimation shows as a
    gap), and the greedy episodes' length and share ended by the terminate command."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series: dict[str, list[tuple[float, float]]] = {}
    wall: dict[float, float] = {}
    for r in log.rows():
        x = float(r["update"] if r["key"].startswith(("losses/", "q/", "offline/")) else r["env_step"])
        series.setdefault(r["key"], []).append((x, float(r["value"])))
        if r["key"] == "time/total_s":
            wall[float(r["env_step"])] = float(r["value"]) / 60
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    (a1, a2), (a3, a4) = axes
    for key in ("eval/success", "collect/success"):
        if key in series:
            xs, ys = zip(*series[key])
            style = dict(marker="o") if key.startswith("eval") else {}
            a1.plot(xs, ys, label=key, **style)
            pts = [(wall[x], y) for x, y in series[key] if x in wall]
            if pts:
                a2.plot(*zip(*pts), label=key, **style)
    a1.set_xlabel("env steps")
    a2.set_xlabel("wall time (min, all sessions of the run)")
    for a in (a1, a2):
        a.set_ylabel("success rate")
        a.set_ylim(-0.02, 1.02)
        if a.get_legend_handles_labels()[0]:  # nothing to label before the first evaluation
            a.legend(fontsize=8)
    for key in ("q/mean", "q/target_mean", "q/mc_return_mean", "q/random_action_mean"):
        if key in series:
            xs, ys = zip(*series[key])
            a3.plot(xs, ys, label=key, lw=0.9)
    if "offline/success" in series:  # greedy success during the offline phase, against updates
        xs, ys = zip(*series["offline/success"])
        a3.plot(xs, ys, "k--", marker=".", label="greedy success (offline phase)")
    a3.set_xlabel("updates")
    a3.set_ylabel("Q / return on replay batches")
    if a3.get_legend_handles_labels()[0]:
        a3.legend(fontsize=8)
    if "eval/length" in series:
        xs, ys = zip(*series["eval/length"])
        a4.plot(xs, ys, marker="o", label="eval/length")
        a4.set_ylabel("greedy episode length (steps)")
    if "eval/terminated" in series:
        b = a4.twinx()
        xs, ys = zip(*series["eval/terminated"])
        b.plot(xs, ys, marker="s", color="tab:red", label="eval/terminated")
        b.set_ylim(-0.02, 1.02)
        b.set_ylabel("share ended by terminate", color="tab:red")
    a4.set_xlabel("env steps")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=80)


def config_mismatch(
    saved: dict[str, Any], now: dict[str, Any], defaults: dict[str, Any] | None = None
) -> list[str]:
    """Names (dotted for nested settings) of the settings that differ, ignoring :data:`RESUMABLE_CHANGES`.

    A setting the checkpoint lacks (added after the run was made) matches when it is at its default
    in ``defaults`` (the behaviour the run had before the setting existed)."""
    out = []
    for k in sorted(set(saved) | set(now)):
        if k in RESUMABLE_CHANGES:
            continue
        a, b = saved.get(k), now.get(k)
        d = (defaults or {}).get(k)
        if k not in saved and defaults is not None and k in defaults and b == d:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{n}" for n in config_mismatch(a, b, d if isinstance(d, dict) else None)]
        elif a != b:
            out.append(f"{k} (checkpoint {a!r}, now {b!r})")
    return out


# -- the folder ------------------------------------------------------------------------------------
class RunFolder:
    """Paths and files of one training run (see the module docstring)."""

    def __init__(self, root: str | Path, checkpoint: str = "checkpoint.pt"):
        self.root = Path(root)
        self.checkpoint_name = checkpoint

    config_path = property(lambda self: self.root / "config.json")
    checkpoint_path = property(lambda self: self.root / self.checkpoint_name)
    metrics_path = property(lambda self: self.root / "metrics.csv")
    curve_path = property(lambda self: self.root / "learning_curve.png")
    episodes_path = property(lambda self: self.root / "episodes")
    demos_path = property(lambda self: self.root / "demos")
    tensorboard_path = property(lambda self: self.root / "tensorboard")

    @property
    def name(self) -> str:
        return self.root.name

    def has_checkpoint(self) -> bool:
        return self.checkpoint_path.exists()

    def checkpoint_digest(self) -> str:
        """The first 12 hex digits of the checkpoint's SHA-1: which weights an evaluation measured."""
        import hashlib

        return hashlib.sha1(self.checkpoint_path.read_bytes()).hexdigest()[:12]

    def create(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)

    def write_config(self, cfg: TrainConfig) -> None:
        """``config.json``: every setting of ``cfg`` (:meth:`TrainConfig.to_dict`, which
        :meth:`TrainConfig.from_dict` reads back)."""
        atomic_write_text(self.config_path, json.dumps(cfg.to_dict(), indent=2))

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """``checkpoint.pt``, atomically, as tensors and plain data (:func:`plain_state`)."""
        plain = plain_state(state)
        atomic_write_bytes(self.checkpoint_path, lambda f: torch.save(plain, f))

    def load_checkpoint(self) -> dict[str, Any]:
        """The checkpoint's state (:func:`read_checkpoint`); ``UsageError`` if there is none or it is
        not a valid mv-train checkpoint."""
        return read_checkpoint(self.checkpoint_path)

    def check_resumable(self, now: dict[str, Any], saved: dict[str, Any], defaults: dict[str, Any]) -> None:
        """``UsageError`` naming every setting of ``now`` that differs from the checkpoint's ``saved``
        (:func:`config_mismatch`; ``defaults`` for settings the checkpoint predates)."""
        diff = config_mismatch(saved, now, defaults)
        if diff:
            raise UsageError(f"config does not match the checkpoint in {self.root}: {'; '.join(diff)}")

    def resume_checkpoint(self, cfg: TrainConfig) -> dict[str, Any]:
        """The checkpoint the run ``cfg`` describes resumes from; ``UsageError`` when it cannot be
        read, holds the weights only (an exported run), or was written with other settings
        (:meth:`check_resumable`, on its config as :func:`upgrade_config_dict` reads it)."""
        try:
            ckpt = self.load_checkpoint()
        except ValueError as e:
            raise UsageError(f"resume: {e}") from None
        missing = [k for k in ("replay", "learner", "episodes_written", "env_steps") if k not in ckpt]
        if missing or not all(k in ckpt["learner"] for k in ("target1", "optimizer", "updates")):
            raise UsageError(
                f"resume: {self.checkpoint_path} holds the weights only (an exported run); "
                "it can be evaluated, or trained from with --pretrained-from, not resumed"
            )
        self.check_resumable(cfg.to_dict(), upgrade_config_dict(ckpt["config"]), _defaults(cfg))
        return ckpt

    def check_new(self, cfg: TrainConfig) -> None:
        """``UsageError`` unless this folder, for the new run ``cfg``, is missing, empty, or this
        run's own start that was killed before its first checkpoint (its config.json that of
        ``cfg``): no other folder is written to."""
        root = self.root
        if not root.exists() or not any(p.name != LOCK_FILE for p in root.iterdir()):
            return
        if self.has_checkpoint():
            raise UsageError(f"{root} already holds a run; resume it with --resume {root}")
        try:
            saved = upgrade_config_dict(read_config_json(self.config_path))
            diff = config_mismatch(saved, cfg.to_dict(), _defaults(cfg))
            why = f"its config.json differs: {'; '.join(diff)}" if diff else ""
        except (FileNotFoundError, ValueError) as e:
            why = str(e)
        if why:
            raise UsageError(
                f"{root} exists and is not this run's folder ({why}); pass another --run-name or --output-dir"
            )

    def metrics(self, tensorboard: bool = True) -> MetricsLog:
        return MetricsLog(self.metrics_path, self.tensorboard_path if tensorboard else None)

    def plot(self, log: MetricsLog) -> None:
        plot_curve(log, self.curve_path, self.name)

    def discard_after(
        self,
        episodes: EpisodeDir,
        log: MetricsLog,
        episodes_written: int,
        env_steps: int,
        updates: int | None = None,
    ) -> None:
        """Remove what a killed run wrote after its last checkpoint (or with no checkpoint at all):
        temporary files, episodes past ``episodes_written``, metrics past ``env_steps`` / ``updates``."""
        for folder in (self.root, episodes.root, self.demos_path):
            for tmp in folder.glob(".*.tmp"):
                tmp.unlink()  # left by a writer killed mid-write; the renamed files are whole
        for i in episodes.indices():
            if i >= episodes_written:
                episodes.path(i).unlink()
        log.truncate_after(env_steps, updates)

    def load(self):
        """``(train config, Q-network with the run's latest weights, the checkpoint's raw config dict,
        its env steps)``: how ``mv-eval`` and the scripts read a run."""
        ckpt = self.load_checkpoint()
        c = ckpt["config"]
        cfg = TrainConfig.from_dict(c)
        weights = ckpt["learner"]["q"]
        state_dim = None  # the state a read-out estimates, or state_mlp's input
        first = "members.0." if cfg.critics > 1 else ""  # an ensemble trained as one: its first member
        if first + "encoder.readout.mean" in weights:
            state_dim = int(weights[first + "encoder.readout.mean"].shape[0])
        elif first + "encoder.mlp.0.weight" in weights:
            width = int(weights[first + "encoder.mlp.0.weight"].shape[1])
            state_dim = encoder_class(cfg.encoder).state_dim_of(width)
        qnet = cfg.build_qnetwork(state_dim)
        try:
            qnet.load_state_dict(weights)
        except RuntimeError as e:
            raise ValueError(
                f"checkpoint weights do not match encoder {cfg.encoder}: {str(e).splitlines()[0]}"
            ) from None
        return cfg, qnet, c, int(ckpt.get("env_steps", 0))


def _defaults(cfg: TrainConfig) -> dict[str, Any]:
    """The settings a run of ``cfg``'s task and encoder has where it gives none: what a setting a
    saved config predates is compared with (:func:`config_mismatch`)."""
    return TrainConfig(task=cfg.task, encoder=cfg.encoder).to_dict()


def run_folder(path: str | Path) -> RunFolder:
    """The :class:`RunFolder` of a run folder, or of the folder of a checkpoint file's path."""
    path = Path(path)
    return RunFolder(path.parent, path.name) if path.is_file() else RunFolder(path)


def load_run(path: str | Path):
    """:meth:`RunFolder.load` of a run folder, or of the folder of a ``checkpoint.pt`` path."""
    return run_folder(path).load()


ENSEMBLE_FILE = "ensemble.json"
"""In a folder that stands for an ensemble of runs: ``{"members": [run folders, relative to it]}``."""


def write_ensemble(folder: str | Path, members: list[Path]) -> None:
    """Make ``folder`` stand for the ensemble of the run folders ``members`` (atomically): its
    ``ensemble.json`` (paths relative to ``folder``, so a folder moved with its members still reads)
    and the first member's ``config.json`` (what ``mv-table`` reads of the encoder and views)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rel = [os.path.relpath(Path(m).resolve(), folder.resolve()) for m in members]
    atomic_write_text(folder / ENSEMBLE_FILE, json.dumps({"members": rel}, indent=2) + "\n")
    config = Path(members[0]) / "config.json"
    if config.exists():
        atomic_write_text(folder / "config.json", config.read_text())


def ensemble_members(folder: str | Path) -> list[Path] | None:
    """The member run folders of an ensemble folder (see :func:`write_ensemble`); None for a run."""
    folder = Path(folder)
    path = folder / ENSEMBLE_FILE
    if not path.is_file():
        return None
    try:
        members = [folder / m for m in json.loads(path.read_text())["members"]]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"{path} is not an ensemble file ({e}); it lists run folders as {{'members': [...]}}"
        ) from None
    if not members:
        raise ValueError(f"{path} lists no member run")
    return members


def load_agent(path: str | Path, more: list[Path] | tuple[Path, ...] = ()):
    """What acts for ``path``: :func:`load_run` of a run folder, or, for an ensemble folder (or a run
    with ``more`` runs), a :class:`mv_maniskill.agents.networks.QEnsemble` of its members (same task
    and views required). Returns ``(first member's config, Q-network, its raw config, its env steps,
    the member folders)``."""
    listed = ensemble_members(path)
    if listed is not None and more:
        raise ValueError(f"{path} is already an ensemble ({ENSEMBLE_FILE}); give its members no further runs")
    members = listed if listed is not None else [Path(path), *map(Path, more)]
    cfg, qnet, raw, env_steps = load_run(members[0])
    if len(members) == 1 and listed is None:
        return cfg, qnet, raw, env_steps, members
    nets = [qnet]
    for other in members[1:]:
        ocfg, oq, _, _ = load_run(other)
        if (ocfg.task, tuple(ocfg.views)) != (cfg.task, tuple(cfg.views)):
            raise ValueError(
                f"ensemble member {other} is {ocfg.task} with views {', '.join(ocfg.views)}; "
                f"{members[0]} is {cfg.task} with views {', '.join(cfg.views)}"
            )
        nets.append(oq)
    return cfg, QEnsemble(nets).eval(), raw, env_steps, members
