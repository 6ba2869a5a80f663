"""How well each camera frames the work, measured through the cameras' own matrices (no rendering).

ManiSkill's cameras give ``get_intrinsic_matrix()`` and ``get_extrinsic_matrix()`` (OpenCV
convention, world to camera), so the pixel footprint of any object follows from its corners:

- the bins' span: the bounding box of both bins (outer walls, up to 5 cm above their rims) clipped to
  the image, its larger side as a fraction of the image side;
- a block's size: the smaller side of the bounding box of its eight projected corners, in pixels.
"""

from __future__ import annotations

import numpy as np
import torch

from . import scene as sc

RIM_ABOVE = 0.05
"""Height (m) above the bin walls that counts as the bins' working volume."""


def project(intrinsic: np.ndarray, extrinsic: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates (u right, v down) of world ``points`` (N, 3)."""
    cam = points @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    uvw = cam @ intrinsic.T
    return uvw[:, :2] / uvw[:, 2:3]


def bin_corners(centre: np.ndarray) -> np.ndarray:
    """(8, 3) corners of one bin's working volume: outer walls, floor to 5 cm above the rim."""
    h = sc.BIN_INNER / 2 + sc.BIN_WALL
    return np.array(
        [
            [centre[0] + sx * h, centre[1] + sy * h, centre[2] + z]
            for sx in (-1, 1)
            for sy in (-1, 1)
            for z in (0.0, sc.BIN_WALL_HEIGHT + RIM_ABOVE)
        ]
    )


def cube_corners(centre: np.ndarray, half: float) -> np.ndarray:
    return centre + half * np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])


def camera_matrices(env) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (V, 3, 3) and world-to-camera extrinsics (V, 3, 4) of the cameras of one reset env
    (sub-scene 0), in the env's camera order."""
    u = env.unwrapped
    if hasattr(u, "camera_poses_now"):  # a state-mode env moves its camera mounts only when asked
        u.camera_poses_now()
    ks, es = [], []
    for name in u.cameras:
        cam = u._sensors[name].camera
        ks.append(cam.get_intrinsic_matrix()[0].cpu().numpy())
        es.append(cam.get_extrinsic_matrix()[0].cpu().numpy()[:3])
    return np.stack(ks), np.stack(es)


@torch.no_grad()
def episode_cameras(
    task: str, seeds, cameras, resolution: int, **env_kwargs
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cameras of the episodes that reset ``task`` with ``seeds``: intrinsics (N, V, 3, 3),
    extrinsics (N, V, 3, 4), and the state observation right after each reset (N, D), so a caller
    can check that the scene is the one it recorded. No image is rendered (about 4 ms per seed): a
    seed fixes its episode's camera noise, whatever ran before it (per-env episode RNG).
    ``env_kwargs``: further task settings (``camera_noise``, ``bin_noise``)."""
    import gymnasium as gym

    env = gym.make(task, obs_mode="state", cameras=tuple(cameras), resolution=resolution, **env_kwargs)
    try:
        ks, es, first = [], [], []
        for s in seeds:
            obs, _ = env.reset(seed=int(s))
            k, e = camera_matrices(env)
            ks.append(k)
            es.append(e)
            first.append(np.asarray(obs, np.float32).reshape(-1))
    finally:
        env.close()
    return np.stack(ks), np.stack(es), np.stack(first)


def framing(env, blocks: list | None = None, half: float | None = None) -> dict[str, dict[str, object]]:
    """Per camera of one reset env (CPU, one sub-scene): ``bins_span`` (fraction of the image side)
    and ``block_px`` (list, one entry per block of ``blocks``, default the task's ``blocks``)."""
    u = env.unwrapped
    blocks = blocks if blocks is not None else getattr(u, "blocks", [])
    half = half if half is not None else getattr(u, "block_half", 0.025)
    bins = np.concatenate([bin_corners(u.bin_poses[n][0].cpu().numpy()) for n in u.bins])
    out = {}
    for name, k, e in zip(u.cameras, *camera_matrices(env)):
        side = float(u.resolution)
        p = np.clip(project(k, e, bins), 0, side)
        span = max(np.ptp(p[:, 0]), np.ptp(p[:, 1])) / side
        px = []
        for blk in blocks:
            c = project(k, e, cube_corners(blk.pose.p[0].cpu().numpy(), half))
            px.append(float(min(np.ptp(c[:, 0]), np.ptp(c[:, 1]))))
        out[name] = {"bins_span": float(span), "block_px": px}
    return out


@torch.no_grad()
def framing_over_seeds(task: str, seeds, resolution: int = 64) -> dict[str, dict[str, np.ndarray]]:
    """``framing`` over resets of ``task`` with ``seeds``: per camera, arrays of spans and block sizes."""
    import gymnasium as gym

    env = gym.make(task, obs_mode="rgb", resolution=resolution)
    try:
        acc: dict[str, dict[str, list]] = {}
        for s in seeds:
            env.reset(seed=int(s))
            for cam, m in framing(env).items():
                a = acc.setdefault(cam, {"bins_span": [], "block_px": []})
                a["bins_span"].append(m["bins_span"])
                a["block_px"].extend(m["block_px"])
    finally:
        env.close()
    return {c: {k: np.asarray(v) for k, v in d.items()} for c, d in acc.items()}
