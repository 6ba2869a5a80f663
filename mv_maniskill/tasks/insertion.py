"""Insertion."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.structs.actor import Actor

from .. import npgeom as ng
from .. import scene as sc
from .base import MVBinEnv
from .registry import register_task

HALF = 0.025
"""Half edge of the blocks (5 cm edge)."""
NUM_BLOCKS = 3
SLOT = 0.059
"""Opening of each slot (m): 9 mm of clearance for the 5 cm block."""
SLOT_WALL = 0.01
"""Thickness of the fixture walls between and around the slots."""
SLOT_DEPTH = 0.02
"""Height of the walls above the slot floor: less than half the block, so a block gripped on its upper
half goes in without the fingers entering the slot."""
BASE = 0.01
"""Thickness of the fixture's base plate (the slot floor is this high above the bin floor)."""
NUM_SLOTS = 3
PITCH = SLOT + SLOT_WALL
"""Distance between neighbouring slot centres (the slots lie in a row along y)."""
FIXTURE_HALF = (SLOT / 2 + SLOT_WALL, NUM_SLOTS * PITCH / 2 + SLOT_WALL / 2)
"""Half extents (x, y) of the fixture's footprint: 7.9 cm x 21.7 cm."""
FIXTURE_WALL_GAP = 0.005
"""Smallest gap (m) between the fixture and a bin wall at reset."""
FIXTURE_DENSITY = 3000.0
"""kg/m^3: about 0.9 kg, 15 times a block, so a dropped block does not shift it but the arm can push it."""
FIXTURE_FRICTION = 0.8
SEAT_TOL_XY = 0.0045 + 0.002
"""A seated block's centre lies within the clearance (4.5 mm a side) of the slot centre; 2 mm for tilt."""
SEAT_TOL_Z = 0.005
"""A seated block's centre is within this of its height when it rests on the slot floor (a block on
the slot walls is 2 cm higher)."""
SEAT_HEIGHT = BASE + HALF
"""Height of a seated block's centre above the fixture's pose (the underside of its base plate)."""

GREY = (0.6, 0.62, 0.65, 1.0)
GREEN = (0.1, 0.7, 0.2, 1.0)


def slot_centres() -> list[float]:
    """y of each slot centre in the fixture frame, the middle slot at 0."""
    return [(k - (NUM_SLOTS - 1) / 2) * PITCH for k in range(NUM_SLOTS)]


def build_fixture(scene, name: str = "fixture") -> Actor:
    """A heavy dynamic fixture of boxes: a base plate and walls that leave ``NUM_SLOTS`` square slots in a
    row along y. Its pose is the centre of the base plate's underside; the middle slot is green."""
    b = scene.create_actor_builder()
    mat = sapien.physx.PhysxMaterial(FIXTURE_FRICTION, FIXTURE_FRICTION, 0.0)
    grey = sapien.render.RenderMaterial(base_color=GREY)
    green = sapien.render.RenderMaterial(base_color=GREEN)
    hx, hy = FIXTURE_HALF
    h, zw = SLOT_DEPTH / 2, BASE + SLOT_DEPTH / 2
    parts = [((hx, hy, BASE / 2), (0, 0, BASE / 2))]  # base plate
    parts += [((SLOT_WALL / 2, hy, h), (s * (hx - SLOT_WALL / 2), 0, zw)) for s in (-1, 1)]  # long walls
    for k in range(NUM_SLOTS + 1):  # cross walls
        y = (k - NUM_SLOTS / 2) * PITCH
        parts.append(((SLOT / 2, SLOT_WALL / 2, h), (0, y, zw)))
    for half, p in parts:
        b.add_box_collision(pose=sapien.Pose(p=p), half_size=half, material=mat, density=FIXTURE_DENSITY)
        b.add_box_visual(pose=sapien.Pose(p=p), half_size=half, material=grey)
    # the middle slot's floor, in green, a hair above the grey base plate
    b.add_box_visual(
        pose=sapien.Pose(p=(0, 0, BASE + 0.0005)), half_size=(SLOT / 2, SLOT / 2, 0.0005), material=green
    )
    b.initial_pose = sapien.Pose(p=[-1.0, -1.0, 0.0])
    return b.build(name=name)


@register_task("MVInsertion-v1", max_episode_steps=60)
class MVInsertionEnv(MVBinEnv):
    """**Task:** Insertion. Pick a block from the right bin and insert it into the middle (green) slot of
    the fixture in the left bin.

    **Scene:** the fixture is a heavy (0.9 kg) dynamic actor built from boxes (so its collision
    geometry is convex parts on the CPU and the GPU backend): a 1 cm base plate with 2 cm high, 1 cm
    thick walls that leave three square 5.9 cm slots in a row along y, i.e. 9 mm of clearance for the
    5 cm block. It is dynamic so that the arm can push it, and pushing it out of the left bin fails
    the episode.

    **Randomisation (every episode):**

    - three 5 cm blocks, blue or orange, at uniformly random non-overlapping positions in the right bin
      (at least 1 cm apart, 3 cm from the walls; an env whose layout jams is drawn again, that env
      only, and after five jammed layouts it gets a fixed 2 x 2 grid over the bin instead,
      ``info["placement_fallback"]``), axis-aligned;
    - the fixture at a uniformly random position in the left bin (at least 5 mm from the walls:
      ±8.6 cm in x, ±1.7 cm in y), always axis-aligned;
    - bin positions: uniform noise of ±0.025, ±0.05, ±0.05 m in x, y, z;
    - each camera's position, look-at point and up vector: uniform noise of std ``camera_noise``.

    **Episode:** at most 60 steps (the oracle needs about 38); the terminate command ends it earlier.

    **Success** (judged at the end of the episode, on the terminate command or at the time limit): the
    fixture is in the left bin, upright and on the bin floor, and a block is seated in its middle slot:
    the block's centre, in the fixture's frame, is within 6.5 mm of the slot centre in x and y (the
    clearance plus 2 mm) and within 5 mm of the height of a block resting on the slot floor; the block
    is released and at rest. A block resting on the walls, or in a side slot, does not count.

    **Dense reward** (``reward_mode="dense"``): reach the freest block (the oracle's choice), grasp
    it, lift it, carry it over the middle slot (in the fixture's frame, within the seat's tolerance
    in x and y), lower it to its seat and let go (:meth:`~.base.MVBinEnv.staged_reward`); any block
    held or seated counts, the one furthest along.
    """

    block_half = HALF

    def _load_task(self, options: dict) -> None:
        self.blocks = self.build_blocks("block", NUM_BLOCKS, HALF)
        self.fixture = build_fixture(self.scene)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        q = torch.tensor([1.0, 0, 0, 0]).expand(b, 4)
        xy = self.place_blocks("right", env_idx, [HALF] * NUM_BLOCKS)
        z = self.bin_floor_z("right", env_idx)[:, None] + HALF
        for k, actor in enumerate(self.blocks):
            sc.set_pose(actor, torch.cat([xy[:, k], z], dim=1), q)
        lim = torch.tensor(FIXTURE_HALF)
        lim = sc.BIN_INNER / 2 - lim - FIXTURE_WALL_GAP
        fxy = self.bin_xy("left", env_idx) + (self.episode_rand(env_idx, 2) * 2 - 1) * lim
        fz = self.bin_floor_z("left", env_idx)[:, None]
        sc.set_pose(self.fixture, torch.cat([fxy, fz], dim=1), q)
        self.fixture.set_linear_velocity(torch.zeros(b, 3))
        self.fixture.set_angular_velocity(torch.zeros(b, 3))

    # ------------------------------------------------------------------ success
    def _block_positions(self) -> torch.Tensor:
        return sc.actor_positions(self.blocks)  # (N, 3, 3)

    def _in_fixture_frame(self, pos, pose=None):
        """(N, K, 3) positions ``pos`` (N, K, 3) in the frame of the fixture (at ``pose``, default its
        pose now). ``pos`` a tensor (``pose`` a Pose), or on the CPU backend a numpy array (``pose``
        its raw (N, 7) array): the same numbers in numpy (:mod:`mv_maniskill.npgeom`)."""
        if isinstance(pos, np.ndarray):
            raw = sc.actor_pose(self.fixture, native=True) if pose is None else pose
            ip, iq = ng.pose_inv(raw[:, :3], raw[:, 3:])
            return ng.rotate_points(ng.quaternion_to_matrix(iq), pos) + ip[:, None, :]
        inv = (sc.actor_pose(self.fixture) if pose is None else pose).inv()
        rot = quaternion_to_matrix(inv.q)  # (N, 3, 3), as inv.to_transformation_matrix()[:, :3, :3]
        return torch.einsum("nij,nkj->nki", rot, pos) + inv.p[:, None, :]

    def fixture_in_left_bin(self, pose=None):
        """(N,) bool: the fixture (at ``pose``, default its pose now; a Pose, or on the CPU backend its
        raw (N, 7) numpy array, then the result is numpy too) stands upright on the left bin's floor,
        inside its walls."""
        pose = sc.actor_pose(self.fixture) if pose is None else pose
        if isinstance(pose, np.ndarray):
            p, rot = pose[:, :3], ng.quaternion_to_matrix(pose[:, 3:])
        else:
            p, rot = pose.p, quaternion_to_matrix(pose.q)
        upright = rot[:, 2, 2] > 0.98  # the fixture's z axis within about 11 degrees of vertical
        on_floor = abs(p[:, 2] - self._like(self.bin_poses["left"], p)[:, 2]) < 0.01
        return self.in_bin(p, "left") & upright & on_floor

    @staticmethod
    def _seat_test(rel):
        """(N, K) bool each: a block at ``rel`` (N, K, 3), in the fixture's frame, is over the middle
        slot (within the seat's tolerance in x and y), and is seated in it (also at the seat's height).
        Tensor or numpy."""
        in_middle = (abs(rel[..., 0]) < SEAT_TOL_XY) & (abs(rel[..., 1]) < SEAT_TOL_XY)
        return in_middle, in_middle & (abs(rel[..., 2] - SEAT_HEIGHT) < SEAT_TOL_Z)

    def evaluate(self) -> dict:
        # read once for the whole test; on the CPU backend numpy arrays, the test in numpy
        pose = sc.actor_pose(self.fixture, native=True)
        rel = self._in_fixture_frame(sc.actor_positions(self.blocks, native=True), pose)
        in_middle, seated = self._seat_test(rel)
        free = self.released_and_still(self.blocks, native=True)
        fixture_ok = self.fixture_in_left_bin(pose)
        block_seated = (seated & free).any(1)
        out = dict(
            success=fixture_ok & block_seated,
            block_seated=block_seated,
            block_above_middle_slot=in_middle.any(1),
            fixture_in_left_bin=fixture_ok,
        )
        return {k: sc.as_tensor(v, self.device) for k, v in out.items()}

    def compute_dense_reward(self, obs, action, info: dict) -> torch.Tensor:
        pos = self._block_positions()
        rel = self._in_fixture_frame(pos)
        over_slot, seated = self._seat_test(rel)
        offset = rel - torch.tensor([0.0, 0.0, SEAT_HEIGHT], device=rel.device)
        reach_idx = sc.freest_block(pos, HALF)
        return self.staged_reward(info, self.blocks, pos, offset, over_slot, seated, reach_idx, HALF)

    # ------------------------------------------------------------------ privileged state
    def slot_position(self) -> torch.Tensor:
        """(N, 3) world position of a block's centre when seated in the middle slot."""
        local = torch.tensor([0.0, 0.0, SEAT_HEIGHT], device=self.device).expand(self.num_envs, 1, 3)
        pose = sc.actor_pose(self.fixture)
        rot = quaternion_to_matrix(pose.q)
        return torch.einsum("nij,nkj->nki", rot, local)[:, 0] + pose.p

    def privileged_state(self):
        return dict(
            tcp_pos=self.agent.tcp_pos,
            blocks_pos=self._block_positions().flatten(1),
            fixture_pos=sc.actor_positions([self.fixture])[:, 0],
        )
