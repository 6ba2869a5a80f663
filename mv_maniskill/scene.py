"""Scene parts shared by every task: floor, two kinematic bins, the three-camera rig, block building
and non-overlapping placement. Tasks compose these; a task file holds only its own objects,
randomisation and success test.

World frame = robot base frame: x forward, y to the robot's left, z up, origin at the robot base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from .robots.kuka_urdf import FINGER_SIZE, FINGER_TRAVEL

# --------------------------------------------------------------------------- bins
BIN_CENTERS = {"left": (0.5, 0.2, 0.10), "right": (0.5, -0.2, 0.10)}
"""Nominal centre of each bin's floor top surface (x, y, z) in metres."""
BIN_INNER = 0.26
"""Inner width of a bin (square), metres."""
BIN_WALL = 0.01
BIN_WALL_HEIGHT = 0.07
BIN_NOISE = (0.025, 0.05, 0.05)
"""Half-widths of the uniform per-episode bin position noise in x, y, z (the paper's values)."""
WORKSPACE_LOW = (0.28, -0.42, 0.02)
WORKSPACE_HIGH = (0.72, 0.42, 0.45)
"""The box (m) the paper's action keeps the tool in: both bins with their noise, and the carrying
height, as QT-Opt keeps its gripper in the bin's workspace. A displacement that would leave it is cut
at its wall, so no policy wanders where no camera looks and no data exists."""
BIN_COLOR = (0.55, 0.42, 0.3, 1.0)
FLOOR_COLOR = (0.82, 0.82, 0.8, 1.0)

BLUE = (0.1, 0.3, 0.9, 1.0)
ORANGE = (1.0, 0.5, 0.05, 1.0)
BLOCK_COLORS = (BLUE, ORANGE)


def build_floor(scene) -> Actor:
    """A plane collision and a single flat box for the eye (a handful of triangles)."""
    b = scene.create_actor_builder()
    b.add_plane_collision(pose=sapien.Pose(q=[0.7071068, 0, -0.7071068, 0]))
    b.add_box_visual(
        pose=sapien.Pose(p=[0.3, 0, -0.005]),
        half_size=[4.0, 4.0, 0.005],
        material=sapien.render.RenderMaterial(base_color=FLOOR_COLOR),
    )
    b.initial_pose = sapien.Pose()
    return b.build_static(name="floor")


def build_bin(scene, name: str) -> Actor:
    """An open square bin (floor plate + four walls) as one kinematic actor; its pose is the floor's top centre."""
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=BIN_COLOR)
    h, w, t = BIN_WALL_HEIGHT, BIN_INNER / 2, BIN_WALL
    parts = [((w + t, w + t, t / 2), (0, 0, -t / 2))]  # floor plate, top surface at z = 0
    parts += [((t / 2, w + t, h / 2), (s * (w + t / 2), 0, h / 2)) for s in (-1, 1)]
    parts += [((w, t / 2, h / 2), (0, s * (w + t / 2), h / 2)) for s in (-1, 1)]
    for half, p in parts:
        b.add_box_collision(pose=sapien.Pose(p=p), half_size=half)
        b.add_box_visual(pose=sapien.Pose(p=p), half_size=half, material=mat)
    b.initial_pose = sapien.Pose(p=BIN_CENTERS[name])
    return b.build_kinematic(name=f"{name}_bin")


def build_block(
    scene, name: str, half: float, color, index: int = 0, density: float = 500.0, scene_idxs=None
) -> Actor:
    """A dynamic cube of half edge ``half``; parked out of the way until the episode places it."""
    b = scene.create_actor_builder()
    b.add_box_collision(half_size=[half] * 3, density=density)
    b.add_box_visual(half_size=[half] * 3, material=sapien.render.RenderMaterial(base_color=color))
    b.initial_pose = sapien.Pose(p=[-1.0 - 0.2 * index, 1.0, half])
    if scene_idxs is not None:
        b.set_scene_idxs(scene_idxs)
    return b.build(name=name)


def set_actor_color(actor: Actor, colors: torch.Tensor) -> None:
    """Set the base colour of every render shape of ``actor`` per sub-scene (``colors``: (num_envs, 4)).

    Used on the CPU backend, where each process holds one scene; on the GPU backend the colours are
    fixed when the scene is built.
    """
    for obj, c in zip(actor._objs, colors.cpu().numpy()):
        comp = obj.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in comp.render_shapes:
            for part in shape.parts if hasattr(shape, "parts") else [shape]:
                part.material.base_color = c.tolist()


def sample_bin_offsets(b: int, noise_scale: float = 1.0) -> torch.Tensor:
    """(b, 3) uniform bin position noise within ±BIN_NOISE (call under the env's torch device)."""
    half = torch.tensor(BIN_NOISE) * noise_scale
    return (torch.rand(b, 3) * 2 - 1) * half


# --------------------------------------------------------------------------- placement
class PlacementError(RuntimeError):
    """Raised when objects cannot be placed without overlapping."""


WALL_MARGIN = 0.03
"""Default gap (m) between an object and a bin wall: room for an open finger (1 cm past a 5 cm block, 1.2 cm thick)."""


def place_in_bin(
    bin_xy: torch.Tensor,
    half_sizes: list[float],
    margin: float = 0.01,
    wall_margin: float = WALL_MARGIN,
    tries: int = 256,
    occupied=None,
) -> torch.Tensor:
    """Sample non-overlapping, axis-aligned positions for square objects inside a bin.

    ``bin_xy``: (b, 2) bin centres; ``half_sizes``: half edge of each object (also the footprint of
    already ``occupied`` objects given as a list of ((b, 2) xy, half)). Each object keeps at least
    ``wall_margin`` from the walls and ``margin`` from every other object. Returns (b, n, 2) positions. Raises
    :class:`PlacementError` if some env has no valid spot after ``tries`` candidates.
    """
    b = bin_xy.shape[0]
    placed: list[tuple[torch.Tensor, float]] = list(occupied or [])
    out = []
    for j, h in enumerate(half_sizes):
        lim = BIN_INNER / 2 - h - wall_margin
        if lim <= 0:
            raise PlacementError(
                f"object {j} (half size {h} m) does not fit in a {BIN_INNER} m bin with wall margin {wall_margin} m"
            )
        cand = (torch.rand(b, tries, 2) * 2 - 1) * lim + bin_xy[:, None, :]
        ok = torch.ones(b, tries, dtype=torch.bool)
        for xy, ph in placed:
            gap = (cand - xy[:, None, :]).abs().amax(dim=-1)  # Chebyshev distance between square centres
            ok &= gap >= h + ph + margin
        if not ok.any(dim=1).all():
            bad = int((~ok.any(dim=1)).nonzero()[0])
            raise PlacementError(
                f"could not place object {j} (half size {h} m) without overlap in env {bad} after {tries} tries"
            )
        first = ok.float().argmax(dim=1)
        xy = cand[torch.arange(b), first]
        placed.append((xy, h))
        out.append(xy)
    return torch.stack(out, dim=1)


# --------------------------------------------------------------------------- layouts that a gripper can work
PLACEMENT_ATTEMPTS = 5
"""Fresh layouts tried before :class:`~mv_maniskill.scene.PlacementError` is passed on."""

FINGER_REACH = FINGER_TRAVEL + FINGER_SIZE[1]
"""Distance (m) from the tool centre to the outer face of an open finger, along the closing axis (y)."""
FINGER_HALF_WIDTH = FINGER_SIZE[0] / 2
"""Half width (m) of a finger along x."""


def place_with_retries(bin_xy: torch.Tensor, half_sizes: list[float], **kwargs) -> torch.Tensor:
    """:func:`~mv_maniskill.scene.place_in_bin`, with up to ``PLACEMENT_ATTEMPTS`` fresh layouts when one jams."""
    for attempt in range(PLACEMENT_ATTEMPTS):
        try:
            return place_in_bin(bin_xy, half_sizes, **kwargs)
        except PlacementError as err:
            if attempt == PLACEMENT_ATTEMPTS - 1:
                raise PlacementError(f"{err} (and in {PLACEMENT_ATTEMPTS - 1} fresh layouts before)") from err
    raise AssertionError("unreachable")


def grasp_room(pos: torch.Tensor, half: float, safety: float = 0.004) -> torch.Tensor:
    """(N, K) free space (m) along y beside each of K cubes at ``pos`` (N, K, 3), seen from its centre.

    For cube ``i`` it is the smallest distance from its centre to the near face of a neighbour that
    overlaps a finger in x (``|dx| < half + FINGER_HALF_WIDTH + safety``); cubes with no such
    neighbour get ``inf``. A top-down grasp does not touch a neighbour when it exceeds ``FINGER_REACH``.
    """
    d = pos[:, None, :, :] - pos[:, :, None, :]  # d[n, i, j] = p_j - p_i
    overlap_x = d[..., 0].abs() < half + FINGER_HALF_WIDTH + safety
    eye = torch.eye(pos.shape[1], dtype=torch.bool, device=pos.device)
    free_y = torch.where(overlap_x & ~eye, d[..., 1].abs() - half, torch.full_like(d[..., 1], float("inf")))
    return free_y.amin(dim=-1)


def freest_block(pos: torch.Tensor, half: float) -> torch.Tensor:
    """(N,) index of the cube in ``pos`` (N, K, 3) with the most room for the open fingers along y."""
    return grasp_room(pos, half).argmax(dim=1)


# --------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraSpec:
    """A static camera given, as in the paper, by a position, a look-at point and an up vector."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = 1.0


CAMERA_SPECS: dict[str, CameraSpec] = {
    # Aimed (eye, look-at, field of view) by a search over the projections of the bins and of 5 cm
    # blocks, so that with the paper's bin and camera noise the two bins fill most of each image and
    # a block spans at least 5 pixels at 64x64 (tests/test_framing.py measures it through the
    # cameras' own matrices). Over the shoulder: above and behind the robot's left shoulder; left:
    # higher and further left, close to the shoulder view as in the paper; right: in front and to
    # the right, looking back across both bins.
    "shoulder": CameraSpec(eye=(0.14, 0.37, 0.94), target=(0.47, 0.07, 0.21), fov=0.75),
    "left": CameraSpec(eye=(0.12, 0.77, 1.01), target=(0.48, 0.13, 0.15), fov=0.53),
    "right": CameraSpec(eye=(0.72, -0.94, 0.62), target=(0.5, -0.15, 0.13), fov=0.46),
}
UNIFORM_HALF_WIDTH_PER_STD = math.sqrt(3.0)
"""A uniform distribution U(-a, a) has standard deviation a / sqrt(3)."""


def camera_param_noise(b: int, n_cams: int, std: float) -> torch.Tensor:
    """(b, n_cams, 9) uniform noise of standard deviation ``std`` for eye, target and up of each camera."""
    a = std * UNIFORM_HALF_WIDTH_PER_STD
    return (torch.rand(b, n_cams, 9) * 2 - 1) * a


def look_at_pose(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> Pose:
    """Batched SAPIEN camera pose (x forward, y left, z up) from (b, 3) eye, target and up vectors."""
    fwd = torch.nn.functional.normalize(target - eye, dim=-1)
    left = torch.nn.functional.normalize(torch.cross(up, fwd, dim=-1), dim=-1)
    upv = torch.cross(fwd, left, dim=-1)
    rot = torch.stack([fwd, left, upv], dim=-1)
    return Pose.create_from_pq(p=eye, q=matrix_to_quaternion(rot))


def build_camera_mount(scene, name: str) -> Actor:
    """A shapeless kinematic actor that a camera rides on; moved each episode to the noisy camera pose."""
    b = scene.create_actor_builder()
    b.initial_pose = sapien.Pose()
    return b.build_kinematic(name=f"{name}_camera_mount")


def nominal_camera_params(names) -> np.ndarray:
    """(n, 9) eye, target, up of the named cameras."""
    return np.array(
        [[*CAMERA_SPECS[n].eye, *CAMERA_SPECS[n].target, *CAMERA_SPECS[n].up] for n in names],
        dtype=np.float32,
    )
