"""Videos of recorded episodes: the agent's views side by side, masked views as grey panels.

Built on ManiSkill's own video helpers (``tile_images``, ``put_text_on_image`` and
``images_to_video``, which runs FFmpeg through imageio)::

    from mv_maniskill.video import episode_frames, write_video
    write_video(episode_frames(ep, ["shoulder", "left", "right"], keep=[True, False, True]), "out/ep0.mp4")
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np

GREY = 128
BAND_LINE = 28  # height of the text band under the views for one line of put_text_on_image's text
BAND_PITCH = 18  # and what each further line adds


def command_name(action: np.ndarray) -> str:
    """What an action commands, in words: terminate, close, open or move (displacement only)."""
    if action[5] > 0.5:
        return "terminate"
    if action[4] > 0.5:
        return "close"
    if action[3] > 0.5:
        return "open"
    return "move"


def episode_frames(
    ep: dict[str, np.ndarray], cameras: Sequence[str], keep: Sequence[bool] | None = None, scale: int = 4
) -> list[np.ndarray]:
    """One frame per observation of an episode (T+1 frames for T actions): the views in ``cameras``
    order at ``scale`` times the rendered resolution (nearest neighbour, so pixels stay pixels), a
    view not in ``keep`` as a grey panel, and the step, the camera names, the gripper bit, the
    command about to be sent and, on the last frame, the outcome written on it."""
    from mani_skill.utils.visualization.misc import put_text_on_image

    rgb = np.asarray(ep["rgb"])  # (T+1, V, H, W, 3)
    if rgb.ndim != 5 or rgb.shape[1] != len(cameras):
        raise ValueError(f"expected rgb (T+1, {len(cameras)}, H, W, 3), got {rgb.shape}")
    if scale < 1:
        raise ValueError(f"scale must be at least 1, got {scale}")
    keep = [True] * len(cameras) if keep is None else list(keep)
    actions, gripper = np.asarray(ep["action"]), np.asarray(ep["gripper"]).reshape(len(rgb), -1)[:, 0]
    outcome = "success" if bool(ep["success"]) else "failure"
    fields = [  # what each frame's band says; the last frame's command is the episode's outcome
        [
            f"step {t}/{len(actions)}",
            f"gripper {'closed' if gripper[t] > 0.5 else 'open'}",
            f"next: {command_name(actions[t])}" if t < len(actions) else outcome,
        ]
        for t in range(len(rgb))
    ]
    width = len(cameras) * rgb.shape[3] * scale
    # the step, gripper and command on one line where the longest of them fits the frame's width (two or
    # more views at 4x), else one field per line (a single view); one band height for every frame, so
    # the video keeps one size
    one_line = max(_text_width("   ".join(f)) for f in fields) <= width
    band_height = BAND_LINE + BAND_PITCH * (0 if one_line else len(fields[0]) - 1)
    frames = []
    for t in range(len(rgb)):
        panels = []
        for v, name in enumerate(cameras):
            img = rgb[t, v].repeat(scale, 0).repeat(scale, 1) if keep[v] else None
            if img is None:
                h, w = rgb.shape[2] * scale, rgb.shape[3] * scale
                img = np.full((h, w, 3), GREY, np.uint8)
            panels.append(
                put_text_on_image(np.ascontiguousarray(img), [name if keep[v] else f"{name} (masked)"])
            )
        frame = np.concatenate(panels, 1)
        band = np.zeros((band_height, frame.shape[1], 3), np.uint8)
        text = ["   ".join(fields[t])] if one_line else fields[t]
        frames.append(np.concatenate([frame, put_text_on_image(band, text)], 0))
    return frames


@functools.cache
def _font():
    import os

    from mani_skill.utils.visualization import misc
    from PIL import ImageFont

    return ImageFont.truetype(os.path.join(os.path.dirname(misc.__file__), "UbuntuSansMono-Regular.ttf"), 16)


def _text_width(line: str) -> float:
    """Pixels from the frame's left edge to the end of ``line`` as ManiSkill's ``put_text_on_image``
    draws it (its 10-px margin, its monospace font at 16 px)."""
    return 10 + _font().getlength(line)


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 5) -> Path:
    """Encode ``frames`` (H, W, 3) uint8 as an MP4 at ``path`` (written to a temporary name, then
    renamed, so a killed writer leaves no half file)."""
    from mani_skill.utils.visualization.misc import images_to_video

    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    tmp = path.with_name(f".{path.stem}.tmp")
    # H.264 wants even sizes; ManiSkill's helper hands the frames to imageio's FFmpeg writer
    frames = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]
    images_to_video(list(frames), str(path.parent), tmp.name, fps=fps, verbose=False, macro_block_size=1)
    (path.parent / f"{tmp.name}.mp4").replace(path)
    return path
