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

import fcntl
import json
import math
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


def first_line(e: BaseException) -> str:
    """The first non-empty line of an exception's message (its type's name when it has none)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__


# -- one writer per folder -------------------------------------------------------------------------
LOCK_FILE = ".lock"
"""The file in a folder whose exclusive ``flock`` its one writer holds (it records the writer's PID)."""

_HELD: dict[Path, list[int]] = {}  # resolved folder -> [file descriptor, times acquired]


class FolderLock:
    """The exclusive writer's lock of ``folder`` (created if missing), held until :meth:`release`
    (or the process ends: the kernel drops a dead process's ``flock``, so a stale lock file never
    blocks). A second process asking for it gets a ``ValueError`` naming the holder's PID and
    changes nothing; in one process the lock is re-entrant. Taking it removes the temporary files
    (``.*.tmp``) a killed writer left in the folder. Usable as a context manager."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.key = self.folder.resolve()
        self.held = False
        if self.key in _HELD:
            _HELD[self.key][1] += 1
            self.held = True
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ValueError(
                f"{self.folder} is in use by process {holder} (one writer per folder); "
                "wait for it to end, or use another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[self.key] = [fd, 1]
        self.held = True
        remove_temporaries(self.folder)

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        entry = _HELD[self.key]
        entry[1] -= 1
        if entry[1] == 0:
            del _HELD[self.key]
            os.close(entry[0])  # closing the descriptor drops the flock

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def remove_temporaries(folder: str | os.PathLike) -> int:
    """Remove the temporary files of :func:`atomic_write_bytes` a killed writer left in ``folder``
    (the renamed files are whole); call it only as the folder's one writer. Returns how many."""
    n = 0
    for tmp in Path(folder).glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


# -- damaged files ---------------------------------------------------------------------------------
def read_json(path: str | os.PathLike, what: str) -> dict[str, Any]:
    """The JSON object in ``path`` (``what`` names the file's role); ``ValueError`` naming the file and
    what is wrong when it is empty, truncated, not JSON or not an object."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a {what} (not text)") from None
    if not text.strip():
        raise ValueError(f"{path} is empty; a {what} holds a JSON object")
    try:
        d = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{path} is not a {what} (damaged JSON: {e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path} is not a {what} (a JSON {type(d).__name__}, not an object)")
    return d


def check_fields(path: str | os.PathLike, d: dict[str, Any], fields: dict[str, str], what: str) -> None:
    """``ValueError`` naming ``path`` unless every key of ``fields`` present in ``d`` has its kind:
    ``"str"``, ``"names"`` (a non-empty list of strings), ``"count"`` (an integer >= 1),
    ``"index"`` (an integer >= 0) or ``"number"`` (a finite number)."""
    for k, kind in fields.items():
        if k not in d:
            continue
        v = d[k]
        ok = {
            "str": isinstance(v, str) and v != "",
            "names": isinstance(v, list) and len(v) > 0 and all(isinstance(x, str) for x in v),
            "count": isinstance(v, int) and not isinstance(v, bool) and v >= 1,
            "index": isinstance(v, int) and not isinstance(v, bool) and v >= 0,
            "number": isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v),
        }[kind]
        if not ok:
            want = {
                "str": "a name",
                "names": "a non-empty list of names",
                "count": "an integer of at least 1",
                "index": "an integer of at least 0",
                "number": "a finite number",
            }[kind]
            raise ValueError(f"{path} is not a valid {what}: {k} is {v!r}, it must be {want}")


def read_csv(path: str | os.PathLike, required: tuple[str, ...], what: str) -> list[dict[str, str]]:
    """The rows of a CSV written by :func:`atomic_write_csv`; ``ValueError`` naming the file when it
    is empty, truncated (the writers end every row with a newline), lacks a ``required`` column, or
    has a row with too few or too many fields."""
    import csv
    import io

    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a {what} (not text)") from None
    if not text:
        raise ValueError(f"{path} is empty; a {what} has a header row")
    if not text.endswith("\n"):
        raise ValueError(f"{path} is truncated (its last row is incomplete); write it again")
    try:
        header, *lines = list(csv.reader(io.StringIO(text)))
    except (csv.Error, ValueError) as e:
        raise ValueError(f"{path} is not a {what} ({e})") from None
    missing = [k for k in required if k not in header]
    if missing:
        raise ValueError(f"{path} is not a {what}: it lacks the column(s) {', '.join(missing)}")
    rows = []
    for n, fields in enumerate(lines, start=2):
        if len(fields) != len(header):
            raise ValueError(
                f"{path} is damaged: line {n} has {len(fields)} fields, the header {len(header)}"
            )
        rows.append(dict(zip(header, fields)))
    return rows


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


OBS_MODES = ("rgb", "rgb+depth", "state")
"""What an episode folder's observations are (its meta.json's ``obs_mode``)."""

META_FIELDS = {"task": "str", "cameras": "names", "resolution": "count", "obs_mode": "str", "seed": "index"}
"""The kinds of the meta.json fields the readers rely on (see :func:`check_fields`)."""


class EpisodeDir:
    """A folder of episode files with a ``meta.json``; safe to append to and to resume."""

    def __init__(self, root: str | os.PathLike, meta: dict[str, Any] | None = None):
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if meta_path.exists():
            self.meta = read_json(meta_path, "episode folder's meta.json")
            check_fields(meta_path, self.meta, META_FIELDS, "episode folder's meta.json")
            if self.meta.get("obs_mode", "rgb") not in OBS_MODES:
                raise ValueError(
                    f"{meta_path} is not a valid episode folder's meta.json: obs_mode is "
                    f"{self.meta['obs_mode']!r}, it must be one of {', '.join(OBS_MODES)}"
                )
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
        """Episode ``i``'s arrays (only ``keys``, if given: the others are never decompressed);
        ``ValueError`` naming the file when it is damaged (truncated, not an npz, pickled objects)."""
        p = self.path(i)
        try:
            with np.load(p) as z:
                if not isinstance(z, np.lib.npyio.NpzFile):
                    raise ValueError("a single array, not an npz archive of an episode's arrays")
                return {k: z[k] for k in z.files if keys is None or k in keys}
        except FileNotFoundError:
            raise
        except Exception as e:  # zipfile.BadZipFile, EOFError, zlib.error, OSError, pickled data ...
            raise ValueError(
                f"{p} is a damaged episode file ({first_line(e)}); delete it, or let mv-collect rewrite it"
            ) from None

    def check(self, i: int) -> None:
        """``ValueError`` naming episode ``i``'s file unless it reads whole and follows the format."""
        ep = self.read(i)
        try:
            validate_episode(ep)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{self.path(i)} is a damaged episode file ({e})") from None

    def __iter__(self):
        for i in self.indices():
            yield self.read(i)
