"""Batched placement (scene.place_objects) on CPU tensors: only the envs that jam are drawn again, errors
name the env, and inside a reset a layout that keeps jamming gets a fixed fallback grid that info counts."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import scene as sc
from mv_maniskill.tasks import insertion as ins
from mv_maniskill.tasks import stack_large as sl
from mv_maniskill.tasks import stack_small as ss

B = 8
JAMMED = [2, 5]
SMALL = dict(half_sizes=[ss.HALF] * ss.NUM_RIGHT, margin=ss.PLACEMENT_MARGIN)
"""Stacking II's right bin: 6 blocks of 3.8 cm, 5 mm apart."""


def bins(b: int = B) -> torch.Tensor:
    """(b, 2) bin centres, a few cm apart from row to row."""
    return torch.stack([0.5 + 0.01 * torch.arange(b), -0.2 - 0.02 * torch.arange(b)], dim=1)


def centre_for(jammed, inner: sc.Draw, first_calls: int | None = None, log: list | None = None) -> sc.Draw:
    """``inner``'s numbers, except that rows in ``jammed`` get 0.5 (every candidate at the bin centre, so
    a second object can never fit) in the first ``first_calls`` calls (all calls when None). ``inner``
    is always called for the same rows, so the other rows see the numbers they would without the jam."""
    calls = [0]

    def draw(rows: torch.Tensor, tries: int) -> torch.Tensor:
        u = inner(rows, tries)
        if log is not None:
            log.append(rows.tolist())
        if first_calls is None or calls[0] < first_calls:
            u[torch.isin(rows, torch.tensor(jammed))] = 0.5
        calls[0] += 1
        return u

    return draw


def generators(seeds) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(s) for s in seeds]


def assert_valid(xy: torch.Tensor, bin_xy: torch.Tensor, half: float, margin: float) -> None:
    """Every object at least WALL_MARGIN from the walls and ``margin`` from every other object."""
    d = (xy - bin_xy[:, None, :]).abs()
    assert (d <= sc.BIN_INNER / 2 - half - sc.WALL_MARGIN + 1e-6).all()
    n = xy.shape[1]
    gap = (xy[:, :, None] - xy[:, None, :]).abs().amax(-1) + torch.eye(n)
    assert (gap >= 2 * half + margin - 1e-6).all()


# 6 blocks of half 1.9 cm: centres within 13 - 1.9 - 3 = 8.1 cm of the bin centre; 3 columns (x) by
# 2 rows (y) over that square, filled row by row
L_SMALL = 0.081
GRID_SMALL = [
    (-L_SMALL, -L_SMALL),
    (0, -L_SMALL),
    (L_SMALL, -L_SMALL),
    (-L_SMALL, L_SMALL),
    (0, L_SMALL),
    (L_SMALL, L_SMALL),
]
# 3 blocks of half 2.5 cm: within 13 - 2.5 - 3 = 7.5 cm; 2 columns by 2 rows, three corners
L_INS = 0.075
GRID_INS = [(-L_INS, -L_INS), (L_INS, -L_INS), (-L_INS, L_INS)]


def test_only_the_jammed_rows_are_drawn_again_and_the_others_keep_their_layout():
    torch.manual_seed(0)
    clean = sc.place_objects(bins(), **SMALL)
    log: list = []
    torch.manual_seed(0)
    res = sc.place_objects(bins(), **SMALL, draw=centre_for(JAMMED, sc.global_draw, log=log))
    keep = [i for i in range(B) if i not in JAMMED]
    assert torch.equal(clean.layouts, torch.ones(B, dtype=torch.long))
    assert torch.equal(res.xy[keep], clean.xy[keep])  # the same numbers: the same layout, exactly
    assert res.layouts.tolist() == [sc.PLACEMENT_ATTEMPTS if i in JAMMED else 1 for i in range(B)]
    assert res.fallback.tolist() == [i in JAMMED for i in range(B)]
    # the first layout draws once per block for all rows, each fresh one for the jammed rows only
    n = ss.NUM_RIGHT
    assert log == [list(range(B))] * n + [JAMMED] * (n * (sc.PLACEMENT_ATTEMPTS - 1))
    expect = bins()[JAMMED][:, None, :] + torch.tensor(GRID_SMALL)[None]
    assert torch.allclose(res.xy[JAMMED], expect, atol=1e-6)
    assert_valid(res.xy, bins(), ss.HALF, ss.PLACEMENT_MARGIN)


def test_a_row_that_jams_once_is_redrawn_alone_and_the_result_repeats():
    def run():
        log: list = []
        torch.manual_seed(3)
        # the jammed rows get the centre only in the first layout (6 calls, one per block)
        res = sc.place_objects(bins(), **SMALL, draw=centre_for(JAMMED, sc.global_draw, ss.NUM_RIGHT, log))
        return res, log

    (a, log), (b, _) = run(), run()
    assert torch.equal(a.xy, b.xy) and torch.equal(a.layouts, b.layouts)
    assert a.layouts.tolist() == [2 if i in JAMMED else 1 for i in range(B)]
    assert not a.fallback.any()
    assert log[ss.NUM_RIGHT :] == [JAMMED] * ss.NUM_RIGHT
    assert_valid(a.xy, bins(), ss.HALF, ss.PLACEMENT_MARGIN)


def test_with_per_row_generators_each_row_is_its_own_solo_layout():
    seeds = [11 * i + 1 for i in range(B)]
    res = sc.place_objects(bins(), **SMALL, draw=centre_for(JAMMED, sc.per_row_draw(generators(seeds))))
    for i in range(B):
        solo = sc.place_objects(bins()[i : i + 1], **SMALL, draw=sc.per_row_draw(generators([seeds[i]])))
        if i in JAMMED:
            assert res.fallback[i] and not solo.fallback[0]
        else:
            assert torch.equal(res.xy[i], solo.xy[0]), i


def test_errors_name_the_env_id_not_the_batch_row():
    env_idx = torch.tensor([3, 5, 7, 9, 11, 13])
    # an occupied square of half 20 cm on the bin centre of rows 2 and 5 leaves no spot there (a
    # candidate lies within 8.1 cm of the centre, and must be 1.9 + 20 + 0.5 cm away); elsewhere it is 10 m off
    far = torch.full((6, 2), 10.0)
    far[[2, 5]] = bins(6)[[2, 5]]
    occupied = [(far, 0.2)]
    kw = dict(half_sizes=SMALL["half_sizes"], margin=SMALL["margin"], occupied=occupied, env_idx=env_idx)
    with pytest.raises(
        sc.PlacementError, match=r"without overlap in env 7 after .* \(also in env 13\)"
    ) as err:
        sc.place_objects(bins(6), **kw, fallback=False)
    assert err.value.env_ids == [7, 13]
    with pytest.raises(sc.PlacementError, match="object 0 .* in env 7 after 256 tries"):
        sc.place_in_bin(bins(6), **kw)
    with pytest.raises(sc.PlacementError, match="in env 13 after 256 tries, and in 4 fresh layouts before"):
        sc.place_with_retries(bins(6)[5:], **{**kw, "occupied": [(far[5:], 0.2)], "env_idx": env_idx[5:]})
    # the fallback grid cannot move around occupied objects: it says so, naming the env
    with pytest.raises(sc.PlacementError, match="fallback layout overlaps an occupied spot in env 7"):
        sc.place_objects(bins(6), **kw, fallback=True)
    # without env_idx the row is named
    with pytest.raises(sc.PlacementError, match="in env 2 after"):
        sc.place_in_bin(bins(6), SMALL["half_sizes"], occupied=occupied)


@pytest.mark.parametrize(
    "half, n, margin, grid",
    [
        (sl.HALF, 1, 0.01, [(0.0, 0.0)]),  # Stacking I: one 5 cm block per bin, at the centre
        (ss.HALF, ss.NUM_RIGHT, ss.PLACEMENT_MARGIN, GRID_SMALL),  # Stacking II, right bin
        (ss.HALF, 1, 0.01, [(0.0, 0.0)]),  # Stacking II, left bin
        (ins.HALF, ins.NUM_BLOCKS, 0.01, GRID_INS),  # Insertion, right bin
    ],
)
def test_fallback_layout_is_valid_and_graspable_for_each_task(half, n, margin, grid):
    off = sc.fallback_layout([half] * n, margin)
    assert torch.allclose(off, torch.tensor(grid, dtype=torch.float32), atol=1e-7)
    assert_valid(off[None] + bins(1)[:, None, :], bins(1), half, margin)
    # neighbours leave the open fingers room along y: same row 8.1 / 15 cm apart in x (more than the
    # 1.9 / 2.5 cm half block + 1 cm half finger + 4 mm), same column 16.2 / 15 cm apart in y
    pos = torch.cat([off, torch.zeros(n, 1)], dim=1)[None]
    assert (sc.grasp_room(pos, half) > sc.FINGER_REACH).all()


def test_a_setting_with_no_valid_fallback_raises_at_once():
    # 17 blocks of 3.8 cm: a 5 x 4 grid over the 16.2 cm square puts columns 4.05 cm apart, under 3.8 + 0.5
    with pytest.raises(sc.PlacementError, match="no fallback layout"):
        sc.place_objects(torch.zeros(1, 2), [ss.HALF] * 17, margin=ss.PLACEMENT_MARGIN)


def always_centre(env_idx):
    return lambda rows, tries: torch.full((len(rows), tries, 2), 0.5)


@pytest.mark.parametrize(
    "task, grid, blocks",
    [("MVStackSmall-v1", GRID_SMALL, "right_blocks"), ("MVInsertion-v1", GRID_INS, "blocks")],
)
def test_a_reset_that_keeps_jamming_falls_back_and_info_counts_it(task, grid, blocks):
    env = gym.make(task, obs_mode="state")
    u = env.unwrapped
    try:
        _, info = env.reset(seed=0)
        assert not info["placement_fallback"].any() and info["placement_fallbacks"].tolist() == [0]
        u.placement_draw = always_centre  # every candidate on the bin centre: the second block never fits
        _, info = env.reset(seed=1)
        assert info["placement_fallback"].tolist() == [True] and info["placement_fallbacks"].tolist() == [1]
        centre = u.bin_poses["right"][0]
        for blk, (dx, dy) in zip(getattr(u, blocks), grid):
            want = centre + torch.tensor([dx, dy, u.block_half])
            assert torch.allclose(blk.pose.p[0], want, atol=1e-5)
        _, _, _, _, info = env.step(env.action_space.sample() * 0)
        assert info["placement_fallback"].tolist() == [True]
        env.reset(seed=2)
        del u.placement_draw
        _, info = env.reset(seed=3)
        assert info["placement_fallback"].tolist() == [False] and info["placement_fallbacks"].tolist() == [2]
    finally:
        env.close()


@pytest.mark.parametrize(
    "half_sizes, margin, tries", [([0.025] * 3, 0.01, 256), ([0.019] * 6, 0.005, 256), ([0.03] * 12, 0.01, 4)]
)
def test_numpy_layout_equals_the_torch_one(half_sizes, margin, tries):
    """The CPU's numpy layout gives the torch layout's positions and jams bit for bit (the last
    setting jams often: 12 blocks, 4 tries each), each drawing the same numbers."""
    lims = sc._object_limits(half_sizes, sc.WALL_MARGIN)
    xy, rows = bins(), torch.arange(B)
    occupied = [(xy + 0.05, 0.02)]
    got = sc._draw_layout_np(
        xy, half_sizes, lims, margin, tries, occupied, sc.per_row_draw(generators(range(B))), rows
    )
    want = sc._draw_layout_torch(
        xy, half_sizes, lims, margin, tries, occupied, sc.per_row_draw(generators(range(B))), rows
    )
    assert got[0].dtype == want[0].dtype and got[0].numpy().tobytes() == want[0].numpy().tobytes()
    assert torch.equal(got[1], want[1])
    if len(half_sizes) == 12:
        assert (want[1] >= 0).any()  # some rows jammed, and their jam index matched
