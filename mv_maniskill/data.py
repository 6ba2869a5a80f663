"""Episode files: the one on-disk format for demonstrations and collected episodes.

A dataset is a folder holding ``meta.json`` (task, cameras, resolution, policy settings) and one
``episode_XXXXXX.npz`` per finished episode. Each file is written to a temporary name and renamed, so
a killed writer never leaves a half-written episode, and every episode it finished stays readable.

Arrays in an episode of ``T`` steps (observations include the final one, hence ``T + 1``):

========== ======================== =========
key        shape                    dtype
========== ======================== =========
rgb        (T+1, V, H, W, 3)        uint8
depth      (T+1, V, H, W, 1)        uint16    (only when recorded)
state      (T+1, D)                 float32   (instead of rgb: privileged state, diagnosis only)
gripper    (T+1, 1)                 float32
action     (T, 6)                   float32
reward     (T,)                     float32
terminated (T,)                     bool      (true end: terminate command)
truncated  (T,)                     bool      (time limit)
success    ()                       bool      (task solved at the end)
seed       ()                       int64     (reset seed of the episode; -1 where it began by an autoreset)
========== ======================== =========
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

EPISODE_KEYS = (
    "rgb",
    "depth",
    "state",
    "gripper",
    "action",
    "reward",
    "terminated",
    "truncated",
    "success",
    "seed",
)
_EP_RE = re.compile(r"^episode_(\d{6})\.npz$")


_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike, write) -> None:
    """Call ``write(fileobj)`` on a temporary file next to ``path``, then rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; others may read a run, as with open()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def atomic_write_csv(path: str | os.PathLike, rows: list[dict], fields: list[str] | None = None) -> None:
    """Write ``rows`` as a CSV with a header (``fields``, default the first row's keys), atomically."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fields if fields is not None else list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def atomic_write_figure(fig, path: str | os.PathLike, dpi: int = 90) -> None:
    """Save a matplotlib figure as a PNG at ``path`` atomically, and close it."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue()))


def episode_arrays(
    frames: list[dict[str, np.ndarray]],
    actions: list,
    rewards: list,
    terminated: list,
    truncated: list,
    success: bool,
    seed: int,
) -> dict[str, np.ndarray]:
    """One episode in this format from its ``T + 1`` per-step observations (the paper's dict of one env:
    ``rgb`` [and ``depth``] or ``state``, and ``gripper``) and its ``T`` actions, rewards and ends: the
    one builder every writer of episodes uses (collector, scripted recorder, synthetic demos)."""
    key = "state" if "state" in frames[0] else "rgb"
    ep = {
        key: np.stack([f[key] for f in frames]).astype(np.float32 if key == "state" else np.uint8),
        "gripper": np.stack([f["gripper"] for f in frames]).astype(np.float32).reshape(len(frames), 1),
        "action": np.stack(actions).astype(np.float32),
        "reward": np.asarray(rewards, np.float32),
        "terminated": np.asarray(terminated, bool),
        "truncated": np.asarray(truncated, bool),
        "success": np.array(bool(success)),
        "seed": np.array(seed, np.int64),
    }
    if "depth" in frames[0]:
        ep["depth"] = np.stack([f["depth"] for f in frames]).astype(np.uint16)
    return ep


def validate_episode(ep: dict[str, Any]) -> None:
    """Raise ``ValueError`` if ``ep`` does not follow the episode format above."""
    for k in ("gripper", "action", "reward", "terminated", "truncated", "success"):
        if k not in ep:
            raise ValueError(f"episode lacks {k!r}; an episode needs {', '.join(EPISODE_KEYS)}")
    t = len(ep["action"])
    if "rgb" not in ep:
        if "state" not in ep:
            raise ValueError("episode lacks 'rgb' (or 'state'); an episode needs its observations")
        if ep["state"].ndim != 2 or len(ep["state"]) != t + 1:
            raise ValueError(f"episode state must be (T+1, D) with T={t}, got {ep['state'].shape}")
    elif ep["rgb"].dtype != np.uint8 or ep["rgb"].ndim != 5 or len(ep["rgb"]) != t + 1:
        raise ValueError(
            f"episode rgb must be uint8 (T+1, V, H, W, 3) with T={t}, got {ep['rgb'].dtype} {ep['rgb'].shape}"
        )
    if (
        "depth" in ep
        and ep["depth"] is not None
        and (ep["depth"].dtype != np.uint16 or len(ep["depth"]) != t + 1)
    ):
        raise ValueError(
            f"episode depth must be uint16 (T+1, V, H, W, 1), got {ep['depth'].dtype} {ep['depth'].shape}"
        )
    for k in ("reward", "terminated", "truncated"):
        if len(ep[k]) != t:
            raise ValueError(f"episode {k} has length {len(ep[k])}, expected T={t}")
    if len(ep["gripper"]) != t + 1:
        raise ValueError(f"episode gripper has length {len(ep['gripper'])}, expected T+1={t + 1}")


class EpisodeDir:
    """A folder of episode files with a ``meta.json``; safe to append to and to resume."""

    def __init__(self, root: str | os.PathLike, meta: dict[str, Any] | None = None):
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if meta_path.exists():
            self.meta = json.loads(meta_path.read_text())
            if meta is not None:
                clash = {k: (self.meta.get(k), v) for k, v in meta.items() if self.meta.get(k) != v}
                if clash:
                    desc = "; ".join(f"{k}: folder has {a!r}, asked for {b!r}" for k, (a, b) in clash.items())
                    raise ValueError(f"{self.root} holds episodes of another configuration ({desc})")
        elif meta is not None:
            self.root.mkdir(parents=True, exist_ok=True)
            atomic_write_text(meta_path, json.dumps(meta, indent=2, sort_keys=True))
            self.meta = dict(meta)
        else:
            raise FileNotFoundError(f"{self.root} is not an episode folder (no meta.json)")

    def indices(self) -> list[int]:
        if not self.root.exists():
            return []
        return sorted(int(m.group(1)) for p in self.root.iterdir() if (m := _EP_RE.match(p.name)))

    def __len__(self) -> int:
        return len(self.indices())

    def path(self, i: int) -> Path:
        return self.root / f"episode_{i:06d}.npz"

    def write(self, i: int, ep: dict[str, Any]) -> Path:
        validate_episode(ep)
        arrays = {k: np.asarray(v) for k, v in ep.items() if v is not None}
        p = self.path(i)
        atomic_write_bytes(p, lambda f: np.savez_compressed(f, **arrays))
        return p

    def append(self, ep: dict[str, Any]) -> Path:
        idx = self.indices()
        return self.write((idx[-1] + 1) if idx else 0, ep)

    def read(self, i: int, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i``'s arrays (only ``keys``, if given: the others are never decompressed)."""
        with np.load(self.path(i)) as z:
            return {k: z[k] for k in z.files if keys is None or k in keys}

    def __iter__(self):
        for i in self.indices():
            yield self.read(i)
