"""Scene parts shared by every task: floor, two kinematic bins, the three-camera rig, block building
and non-overlapping placement. Tasks compose these; a task file holds only its own objects,
randomisation and success test.

World frame = robot base frame: x forward, y to the robot's left, z up, origin at the robot base.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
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


def render_materials(actor: Actor) -> list[list]:
    """The render materials of ``actor``, one list per sub-scene: what :func:`set_actor_color` colours
    (looked up once, since a scene's actors keep their materials)."""
    out = []
    for obj in actor._objs:
        comp = obj.find_component_by_type(sapien.render.RenderBodyComponent)
        out.append(
            [part.material for shape in comp.render_shapes for part in getattr(shape, "parts", [shape])]
        )
    return out


def set_actor_color(actor: Actor, colors: torch.Tensor, env_idx=None, materials=None) -> None:
    """Set the base colour of every render shape of ``actor`` in the sub-scenes ``env_idx`` (default:
    all), ``colors``: (len(env_idx), 4), one row per env. ``actor`` must hold one render body per
    sub-scene (as :meth:`~mv_maniskill.tasks.base.MVBinEnv.build_blocks` builds it), since a shared
    material would recolour every env at once. ``materials``: :func:`render_materials` of ``actor``,
    if known.
    """
    materials = render_materials(actor) if materials is None else materials
    mats = materials if env_idx is None else [materials[int(i)] for i in env_idx]
    colors = (
        colors.cpu().numpy() if isinstance(colors, torch.Tensor) else np.asarray(colors, dtype=np.float32)
    )
    for ms, c in zip(mats, colors, strict=True):
        c = c.tolist()
        for m in ms:
            m.base_color = c


# --------------------------------------------------------------------------- reading the simulation
# ManiSkill's per-object properties (``actor.pose``, ``actor.linear_velocity``, the pairwise contact
# forces) each cost tens of microseconds of wrapping on the CPU backend, and the success tests read
# several objects on every step. These read several objects at once: on the CPU from SAPIEN's own
# numpy values into one tensor (the same float32 numbers ManiSkill's properties hold), on the GPU
# through ManiSkill's batched properties as before.


def as_tensor(x, device=None) -> torch.Tensor:
    """``x`` as a tensor: a numpy array (a ``native`` read or a result computed from one) without a
    copy, a tensor as it is."""
    if isinstance(x, torch.Tensor):
        return x
    t = torch.from_numpy(np.ascontiguousarray(x))
    return t if device is None else t.to(device)


def actor_positions(actors, native: bool = False):
    """(N, K, 3) world positions of ``actors`` (K of them), equal to
    ``torch.stack([a.pose.p for a in actors], dim=1)``. ``native``: on the CPU backend a float32
    numpy array of the same numbers (for numpy arithmetic); the GPU backend always gives the tensor."""
    if actors[0].scene.gpu_sim_enabled:
        return torch.stack([a.pose.p for a in actors], dim=1)
    p = np.array([[obj.pose.p for obj in a._objs] for a in actors], dtype=np.float32)  # (K, N, 3)
    p = np.ascontiguousarray(p.transpose(1, 0, 2))
    return p if native else torch.from_numpy(p).to(actors[0].device)


def actor_pose(actor, native: bool = False):
    """The batched pose of ``actor``, equal to ``actor.pose``; ``native``: on the CPU backend its raw
    (N, 7) float32 numpy array (position, quaternion), on the GPU the Pose."""
    if actor.scene.gpu_sim_enabled:
        return actor.pose
    raw = np.array([np.concatenate([obj.pose.p, obj.pose.q]) for obj in actor._objs], dtype=np.float32)
    return raw if native else Pose(raw_pose=torch.from_numpy(raw).to(actor.device))


def link_position(link, native: bool = False):
    """(N, 3) world position of an articulation ``link``, equal to ``link.pose.p`` (``native``: on
    the CPU backend as a float32 numpy array)."""
    if link.scene.gpu_sim_enabled:
        return link.pose.p
    p = np.array([obj.entity_pose.p for obj in link._objs], dtype=np.float32)
    return p if native else torch.from_numpy(p).to(link.device)


def actor_speeds(actors, native: bool = False):
    """(N, K) linear and (N, K) angular speed of each of ``actors``: the norms
    ``torch.linalg.norm(a.linear_velocity, axis=1)`` (and angular) that ``Actor.is_static`` takes
    (torch's norm, whose rounding numpy's does not match; ``native``: on the CPU backend returned as
    numpy arrays)."""
    if actors[0].scene.gpu_sim_enabled:
        lin = torch.stack([a.linear_velocity for a in actors], dim=1)
        ang = torch.stack([a.angular_velocity for a in actors], dim=1)
        return torch.linalg.norm(lin, axis=-1), torch.linalg.norm(ang, axis=-1)
    dev = actors[0].device
    lin = np.array([[b.linear_velocity for b in a._bodies] for a in actors], dtype=np.float32)
    ang = np.array([[b.angular_velocity for b in a._bodies] for a in actors], dtype=np.float32)
    lin = torch.linalg.norm(torch.from_numpy(np.ascontiguousarray(lin.transpose(1, 0, 2))), axis=-1)
    ang = torch.linalg.norm(torch.from_numpy(np.ascontiguousarray(ang.transpose(1, 0, 2))), axis=-1)
    return (lin.numpy(), ang.numpy()) if native else (lin.to(dev), ang.to(dev))


def contact_force_norms(scene, pairs, native: bool = False):
    """(N, P) magnitude (N) of the contact force between each pair ``(a, b)`` of actors or links in
    ``pairs``: ``torch.linalg.norm(scene.get_pairwise_contact_forces(a, b), dim=-1)`` for every pair,
    which on the CPU backend walks the scene's whole contact list once per pair; here once for all
    pairs, summing each pair's impulses in the same order and precision as ManiSkill
    (``sapien_utils.compute_total_impulse``). The GPU backend uses ManiSkill's pair queries.
    ``native``: on the CPU backend a numpy array."""
    if scene.gpu_sim_enabled:
        return torch.stack(
            [torch.linalg.norm(scene.get_pairwise_contact_forces(a, b), dim=-1) for a, b in pairs], dim=1
        )
    index: dict = {}
    for k, (a, b) in enumerate(pairs):
        ea, eb = a._bodies[0].entity, b._bodies[0].entity
        index.setdefault(ea, {}).setdefault(eb, []).append((k, 1))
        index.setdefault(eb, {}).setdefault(ea, []).append((k, -1))
    total = np.zeros((len(pairs), 3))  # float64, as compute_total_impulse accumulates
    for contact in scene.px.get_contacts():
        hits = index.get(contact.bodies[0].entity)
        hits = hits.get(contact.bodies[1].entity) if hits is not None else None
        if hits:
            impulse = np.sum([point.impulse for point in contact.points], axis=0)
            for k, sign in hits:
                # ManiSkill matches (a, b) before (b, a): a pair of one body with itself counts as (a, b)
                if sign == -1 and contact.bodies[0].entity is contact.bodies[1].entity:
                    continue
                total[k] += impulse * sign
    force = torch.from_numpy(total.astype(np.float32)) / scene.px.timestep  # to_tensor's float64 -> float32
    norms = torch.linalg.norm(force, dim=-1)[None, :]
    return norms.numpy() if native else norms


_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)


def set_pose(obj, p, q=None) -> None:
    """``obj.set_pose(Pose.create_from_pq(p, q))`` for an actor or articulation link (``q`` default
    the identity): (b, 3) positions, (b, 4) or (4,) quaternions, tensors or numpy. On the CPU backend
    each sub-scene's SAPIEN pose is set directly from the float32 numbers, as ManiSkill's setter does
    after building its Pose (same poses, without the torch round trip)."""
    if obj.scene.gpu_sim_enabled:
        p, q = as_tensor(p, obj.device), None if q is None else as_tensor(q, obj.device)
        obj.set_pose(Pose.create_from_pq(p=p, q=q))
        return
    p = p.cpu().numpy() if isinstance(p, torch.Tensor) else np.asarray(p)
    q = _IDENTITY_Q if q is None else q.cpu().numpy() if isinstance(q, torch.Tensor) else np.asarray(q)
    p, q = p.astype(np.float32, copy=False), q.astype(np.float32, copy=False)
    q = np.broadcast_to(q, (len(p), 4))
    for i, o in enumerate(obj._objs):
        o.pose = sapien.Pose(p[i], q[i])


def rand_rows(generators, shape, device=None) -> torch.Tensor:
    """(len(generators), *shape) uniform numbers in [0, 1): row ``i`` from ``generators[i]`` only (on
    the generator's own device, so a CPU generator gives the same numbers whatever the env's device),
    then moved to ``device``. A row does not depend on the other rows, nor on how many there are."""
    shape = tuple(shape)
    rows = [torch.rand(shape, generator=g, device=g.device) for g in generators]
    out = rows[0][None] if len(rows) == 1 else torch.stack(rows) if rows else torch.zeros((0, *shape))
    return out if device is None else out.to(device)


def sample_bin_offsets(b: int, noise_scale: float = 1.0, generators=None) -> torch.Tensor:
    """(b, 3) uniform bin position noise within ±BIN_NOISE (call under the env's torch device): from
    torch's global generator, or with ``generators`` (b of them) row ``i`` from ``generators[i]``."""
    half = torch.tensor(BIN_NOISE) * noise_scale
    u = torch.rand(b, 3) if generators is None else rand_rows(_check_rows(generators, b), (3,), half.device)
    return (u * 2 - 1) * half


def _check_rows(generators, b: int):
    generators = list(generators)
    if len(generators) != b:
        raise ValueError(f"{len(generators)} generators for a batch of {b}")
    return generators


# --------------------------------------------------------------------------- placement
class PlacementError(RuntimeError):
    """Raised when objects cannot be placed without overlapping; ``env_ids`` names the envs that jammed."""

    def __init__(self, message: str, env_ids: list[int] | None = None):
        super().__init__(message)
        self.env_ids = list(env_ids or [])


WALL_MARGIN = 0.03
"""Default gap (m) between an object and a bin wall: room for an open finger (1 cm past a 5 cm block, 1.2 cm thick)."""
PLACEMENT_ATTEMPTS = 5
"""Random layouts drawn for an env (the first and, for an env that jams, fresh ones for that env only)
before it gets :func:`fallback_layout` or :class:`PlacementError`."""

Draw = Callable[[torch.Tensor, int], torch.Tensor]
"""``draw(rows, tries)``: (len(rows), tries, 2) uniform numbers in [0, 1) for the given rows of a
placement batch (``rows`` indexes the batch, so a per-env generator can serve each row)."""


def global_draw(rows: torch.Tensor, tries: int) -> torch.Tensor:
    """:data:`Draw` from torch's global generator (on ``rows``' device): one ``torch.rand`` per call."""
    return torch.rand(len(rows), tries, 2, device=rows.device)


def per_row_draw(generators) -> Draw:
    """:data:`Draw` that takes row ``i``'s numbers from ``generators[i]`` only, so a row's layout does
    not depend on the other rows of the batch (nor on how many there are). The numbers are drawn on
    each generator's device and moved to ``rows``' device."""

    def draw(rows: torch.Tensor, tries: int) -> torch.Tensor:
        return rand_rows([generators[r] for r in rows.tolist()], (tries, 2), rows.device)

    return draw


@dataclass(frozen=True)
class Placement:
    """What :func:`place_objects` returns, one row per env of the batch."""

    xy: torch.Tensor
    """(b, n, 2) object positions."""
    layouts: torch.Tensor
    """(b,) long: random layouts drawn for the row (1 when the first one fitted)."""
    fallback: torch.Tensor
    """(b,) bool: the row jammed in every random layout and holds :func:`fallback_layout`."""


def _object_limits(half_sizes, wall_margin: float) -> list[float]:
    """Half width of the square each object's centre may take (its wall gap kept); raises if none."""
    lims = []
    for j, h in enumerate(half_sizes):
        lim = BIN_INNER / 2 - h - wall_margin
        if lim <= 0:
            raise PlacementError(
                f"object {j} (half size {h} m) does not fit in a {BIN_INNER} m bin with wall margin {wall_margin} m"
            )
        lims.append(lim)
    return lims


@functools.lru_cache(maxsize=64)
def _fallback_offsets(half_sizes: tuple[float, ...], margin: float, wall_margin: float) -> tuple:
    n = len(half_sizes)
    lims = _object_limits(half_sizes, wall_margin)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols) if n else 0
    lim = min(lims) if n else 0.0

    def spread(k: int) -> list[float]:
        return [0.0] if k == 1 else [-lim + 2 * lim * i / (k - 1) for i in range(k)]

    xs, ys = spread(cols), spread(max(rows, 1))
    offsets = tuple((xs[i % cols], ys[i // cols]) for i in range(n))
    for i in range(n):
        for j in range(i):
            gap = max(abs(offsets[i][0] - offsets[j][0]), abs(offsets[i][1] - offsets[j][1]))
            if gap < half_sizes[i] + half_sizes[j] + margin:
                raise PlacementError(
                    f"no fallback layout: objects {j} and {i} of a {cols} x {rows} grid in a {BIN_INNER} m bin "
                    f"(wall margin {wall_margin} m) are {gap:.4f} m apart, less than their half sizes "
                    f"{half_sizes[j]} + {half_sizes[i]} m plus the margin {margin} m"
                )
    return offsets


def fallback_layout(half_sizes, margin: float = 0.01, wall_margin: float = WALL_MARGIN) -> torch.Tensor:
    """(n, 2) fixed offsets from the bin centre: the known-good layout an env gets when its random
    layouts all jam. The objects lie on a ``ceil(sqrt(n))``-column grid (x) of ``ceil(n / columns)``
    rows (y) spread over the whole square their centres may take, filled row by row (one object: the
    centre). Raises :class:`PlacementError` if that grid breaks ``margin`` or ``wall_margin``."""
    offsets = _fallback_offsets(tuple(float(h) for h in half_sizes), float(margin), float(wall_margin))
    return torch.tensor(offsets, dtype=torch.float32).reshape(len(half_sizes), 2)


def _draw_layout(bin_xy, half_sizes, lims, margin, tries, occupied, draw, rows):
    """One random layout for every row: (m, n, 2) positions and (m,) the first object that found no
    spot in the row (-1 if none). A jammed row goes on drawing, so each row consumes the same numbers.
    On the CPU the arithmetic after each draw runs in numpy (the same float32 numbers)."""
    layout = _draw_layout_np if bin_xy.device.type == "cpu" else _draw_layout_torch
    return layout(bin_xy, half_sizes, lims, margin, tries, occupied, draw, rows)


def _draw_layout_torch(bin_xy, half_sizes, lims, margin, tries, occupied, draw, rows):
    """:func:`_draw_layout` in torch (the GPU's)."""
    m = len(rows)
    placed = list(occupied)
    bad = torch.full((m,), -1, dtype=torch.long, device=bin_xy.device)
    every = torch.arange(m, device=bin_xy.device)
    out = []
    for j, (h, lim) in enumerate(zip(half_sizes, lims)):
        cand = (draw(rows, tries) * 2 - 1) * lim + bin_xy[:, None, :]
        ok = torch.ones(m, tries, dtype=torch.bool, device=bin_xy.device)
        for xy, ph in placed:
            gap = (cand - xy[:, None, :]).abs().amax(dim=-1)  # Chebyshev distance between square centres
            ok &= gap >= h + ph + margin
        bad = torch.where((bad < 0) & ~ok.any(dim=1), j, bad)
        first = ok.float().argmax(dim=1)
        xy = cand[every, first]
        placed.append((xy, h))
        out.append(xy)
    return torch.stack(out, dim=1), bad


def _draw_layout_np(bin_xy, half_sizes, lims, margin, tries, occupied, draw, rows):
    """:func:`_draw_layout` on CPU tensors, its arithmetic in numpy on x and y apart (the Chebyshev
    gap as the larger of the two, which is what the torch max over them picks; argmax: the first
    candidate that fits, or 0, as torch's)."""
    m = len(rows)
    centre = bin_xy.numpy()
    placed = [(xy.numpy()[:, 0, None], xy.numpy()[:, 1, None], h) for xy, h in occupied]
    bad = np.full((m,), -1, dtype=np.int64)
    every = np.arange(m)
    out = []
    for j, (h, lim) in enumerate(zip(half_sizes, lims)):
        u = draw(rows, tries).numpy()
        cx = (u[..., 0] * 2 - 1) * lim + centre[:, 0, None]  # (m, tries)
        cy = (u[..., 1] * 2 - 1) * lim + centre[:, 1, None]
        ok = np.ones((m, tries), dtype=bool)
        for x, y, ph in placed:
            ok &= np.maximum(np.abs(cx - x), np.abs(cy - y)) >= h + ph + margin
        bad = np.where((bad < 0) & ~ok.any(axis=1), j, bad)
        first = ok.argmax(axis=1)
        x, y = cx[every, first][:, None], cy[every, first][:, None]
        placed.append((x, y, h))
        out.append(np.concatenate([x, y], axis=1))
    return torch.from_numpy(np.stack(out, axis=1)), torch.from_numpy(bad)


def place_objects(
    bin_xy: torch.Tensor,
    half_sizes: list[float],
    margin: float = 0.01,
    wall_margin: float = WALL_MARGIN,
    tries: int = 256,
    occupied=None,
    *,
    attempts: int | None = None,
    env_idx=None,
    fallback: bool = True,
    draw: Draw | None = None,
) -> Placement:
    """Sample non-overlapping, axis-aligned positions for square objects inside a bin, batched over envs.

    ``bin_xy``: (b, 2) bin centres; ``half_sizes``: half edge of each object (also the footprint of
    already ``occupied`` objects given as a list of ((b, 2) xy, half)). Each object keeps at least
    ``wall_margin`` from the walls and ``margin`` from every other object; object ``j`` takes the first
    of ``tries`` uniform candidates that fits. A row (env) in which some object finds no spot jams and
    only that row is drawn again, up to ``attempts`` layouts in all (default
    :data:`PLACEMENT_ATTEMPTS`); the other rows keep their first layout, which does not depend on the
    jammed rows. Numbers come from ``draw`` (default :func:`global_draw`): the first layout draws
    ``n`` times for all ``b`` rows, as one layout always did, and each fresh layout ``n`` times for the
    rows that jammed, so the same inputs and generator state give the same result.

    A row that jams in every layout gets :func:`fallback_layout` when ``fallback`` is true (its
    ``Placement.fallback`` is set; the grid must be valid, else :class:`PlacementError` at once), or
    raises :class:`PlacementError` naming the env: ``env_idx[row]`` when ``env_idx`` (b,) is given,
    the row otherwise. With ``occupied`` objects a fallback row that overlaps one raises too.
    """
    attempts = PLACEMENT_ATTEMPTS if attempts is None else int(attempts)
    if tries < 1 or attempts < 1:
        raise ValueError(f"tries and attempts must be at least 1, got {tries} and {attempts}")
    draw = global_draw if draw is None else draw
    b, n, dev = bin_xy.shape[0], len(half_sizes), bin_xy.device
    if env_idx is not None and len(env_idx) != b:
        raise ValueError(f"env_idx has {len(env_idx)} entries for {b} bins")
    lims = _object_limits(half_sizes, wall_margin)
    if fallback:  # a grid that breaks the margins is the setting's error: raise at once, not on a jam
        _fallback_offsets(tuple(float(h) for h in half_sizes), float(margin), float(wall_margin))
    occupied = list(occupied or [])
    xy = torch.zeros(b, n, 2, dtype=bin_xy.dtype, device=dev)
    layouts = torch.zeros(b, dtype=torch.long, device=dev)
    fell = torch.zeros(b, dtype=torch.bool, device=dev)
    if n == 0:
        return Placement(xy, layouts, fell)
    rows = torch.arange(b, device=dev)
    for attempt in range(attempts):
        # the first layout is every row's: the inputs as they are, not gathered copies of them
        every = attempt == 0
        got, bad = _draw_layout(
            bin_xy if every else bin_xy[rows],
            half_sizes,
            lims,
            margin,
            tries,
            [(o if every else o[rows], h) for o, h in occupied],
            draw,
            rows,
        )
        jammed = bad >= 0
        if every and not bool(jammed.any()):  # the usual case: the first layout is every row's result
            return Placement(got, layouts + 1, fell)
        xy[rows] = got
        layouts[rows] += 1
        if not bool(jammed.any()):
            return Placement(xy, layouts, fell)
        rows, bad = rows[jammed], bad[jammed]

    def jam_error(template: str, rs: list[int], objs: list[int]) -> PlacementError:
        envs = rs if env_idx is None else [int(env_idx[r]) for r in rs]
        msg = template.format(j=objs[0], h=half_sizes[objs[0]], env=envs[0])
        if len(envs) > 1:
            msg += f" (also in env{'s' if len(envs) > 2 else ''} {', '.join(map(str, envs[1:]))})"
        return PlacementError(msg, env_ids=envs)

    if not fallback:
        before = f", and in {attempts - 1} fresh layouts before" if attempts > 1 else ""
        raise jam_error(
            "could not place object {j} (half size {h} m) without overlap in env {env} after "
            f"{tries} tries{before}",
            rows.tolist(),
            bad.tolist(),
        )
    fb = bin_xy[rows][:, None, :] + fallback_layout(half_sizes, margin, wall_margin).to(bin_xy)[None]
    clash = torch.zeros(len(rows), n, dtype=torch.bool, device=dev)
    for o, oh in occupied:
        gap = (fb - o[rows][:, None, :]).abs().amax(dim=-1)
        clash |= gap < torch.tensor(half_sizes, device=dev) + oh + margin
    if bool(clash.any()):
        bad_rows = clash.any(dim=1)
        raise jam_error(
            "object {j} (half size {h} m) of the fallback layout overlaps an occupied spot in env {env}",
            rows[bad_rows].tolist(),
            clash[bad_rows].float().argmax(dim=1).tolist(),
        )
    xy[rows] = fb
    fell[rows] = True
    return Placement(xy, layouts, fell)


def place_in_bin(
    bin_xy: torch.Tensor,
    half_sizes: list[float],
    margin: float = 0.01,
    wall_margin: float = WALL_MARGIN,
    tries: int = 256,
    occupied=None,
    env_idx=None,
) -> torch.Tensor:
    """(b, n, 2) positions from one random layout (:func:`place_objects` with ``attempts=1``, no
    fallback). Raises :class:`PlacementError` naming the env (``env_idx[row]``, or the row) if some env
    has no valid spot for an object after ``tries`` candidates."""
    return place_objects(
        bin_xy, half_sizes, margin, wall_margin, tries, occupied, attempts=1, env_idx=env_idx, fallback=False
    ).xy


def place_with_retries(
    bin_xy: torch.Tensor, half_sizes: list[float], *, env_idx=None, fallback: bool = False, **kwargs
) -> torch.Tensor:
    """(b, n, 2) positions from :func:`place_objects` with up to :data:`PLACEMENT_ATTEMPTS` layouts,
    redrawing only the envs that jam; then :class:`PlacementError` naming the env, or with
    ``fallback=True`` the fallback layout (use :func:`place_objects` to learn which envs got it)."""
    return place_objects(bin_xy, half_sizes, env_idx=env_idx, fallback=fallback, **kwargs).xy


# --------------------------------------------------------------------------- layouts that a gripper can work
FINGER_REACH = FINGER_TRAVEL + FINGER_SIZE[1]
"""Distance (m) from the tool centre to the outer face of an open finger, along the closing axis (y)."""
FINGER_HALF_WIDTH = FINGER_SIZE[0] / 2
"""Half width (m) of a finger along x."""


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
    """(N,) index of the cube in ``pos`` (N, K, 3) with the most room for the open fingers along y
    (:func:`grasp_room`; the first of equals): the block the scripted solutions pick, and the one a
    task's dense reward asks the tool to reach."""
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


def camera_param_noise(b: int, n_cams: int, std: float, generators=None) -> torch.Tensor:
    """(b, n_cams, 9) uniform noise of standard deviation ``std`` for eye, target and up of each camera:
    from torch's global generator, or with ``generators`` (b of them) row ``i`` from ``generators[i]``."""
    a = std * UNIFORM_HALF_WIDTH_PER_STD
    if generators is None:
        u = torch.rand(b, n_cams, 9)
    else:
        u = rand_rows(_check_rows(generators, b), (n_cams, 9), torch.get_default_device())
    return (u * 2 - 1) * a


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
