"""Vision encoders ``f`` of the paper, selectable by name through :data:`ENCODERS`.

Every encoder is built for ``num_views`` views (the images arrive as (B, V, H, W, 3) in that order)
and takes a boolean view mask (B, V) or (V,) at call time, so any non-empty subset of its views can
be used without rebuilding: masked-out views are skipped (never fed as zero images) and excluded
from the average. An encoder returns per-head embeddings (B, K, E) and a head weight (B, K); fused
encoders have K = 1, ``mv_qagg`` has one head (one whole Q-network) per view.

A new encoder is one class here plus one entry in :data:`ENCODERS`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mv_maniskill.agents.networks import (
    CHANNELS,
    DEPTH_SCALE,
    EMBED_DIM,
    FINE_SCALES,
    RGB_SCALE,
    STATE_SCALE,
    TOWERS,
)
from mv_maniskill.scene import grasp_room


def resolve_view_mask(view_mask: Tensor | None, batch: int, num_views: int, device: torch.device) -> Tensor:
    """A (B, V) bool mask from ``None`` (all views), (V,) or (B, V); raises if a row keeps no view."""
    if view_mask is None:
        return torch.ones(batch, num_views, dtype=torch.bool, device=device)
    m = torch.as_tensor(view_mask, dtype=torch.bool, device=device)
    if m.dim() == 1:
        m = m[None].expand(batch, -1)
    if m.shape != (batch, num_views):
        raise ValueError(f"view mask must be ({num_views},) or ({batch}, {num_views}), got {tuple(m.shape)}")
    if not bool(m.any(1).all()):
        raise ValueError("view mask keeps no view for some sample; keep at least one")
    return m


def sample_view_masks(
    batch: int, num_views: int, generator: torch.Generator | None = None, all_views: float | None = None
) -> Tensor:
    """Masks (B, V) drawn uniformly from the ``2^V - 1`` non-empty subsets of the views; with
    ``all_views`` = p, every view is kept with probability p and the ``2^V - 2`` smaller non-empty
    subsets share the rest uniformly (p = 1 / (2^V - 1) is the uniform draw)."""
    full = 2**num_views - 1
    if all_views is None:
        codes = torch.randint(1, full + 1, (batch,), generator=generator)
    else:
        if not 0.0 <= all_views <= 1.0:
            raise ValueError(f"all_views is a probability in [0, 1], got {all_views}")
        codes = torch.randint(1, max(full, 2), (batch,), generator=generator)
        keep_all = torch.rand(batch, generator=generator) < all_views
        codes = torch.where(keep_all, full, codes)
    return ((codes[:, None] >> torch.arange(num_views)) & 1).bool()


def masked_tower(tower: nn.Module, images: Tensor, keep: Tensor, embed_dim: int) -> Tensor:
    """``tower`` on the rows of ``images`` where ``keep``; zeros (no graph) elsewhere."""
    out = images.new_zeros(images.shape[0], embed_dim, dtype=torch.float32)
    if bool(keep.all()):
        return tower(images).float()
    if bool(keep.any()):
        rows = keep.nonzero(as_tuple=True)[0]
        out = out.index_put((rows,), tower(images[rows]).float())
    return out


class Encoder(nn.Module):
    """Base of the encoders: records the views, resolution, embedding size and head count."""

    q_per_view = False
    """True where each view gets its own Q-head (Q-aggregate: one Q per view, averaged)."""
    uses_depth = False
    num_moved = 0
    """Offsets the head sees after each scored action's move (``state_mlp_moved``); 0: none."""
    min_views, max_views = 1, 16

    def __init__(
        self,
        num_views: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        tower: str = "strided",
    ):
        super().__init__()
        name = type(self).__name__
        if tower not in TOWERS:
            raise ValueError(f"unknown tower {tower!r}; valid towers are {', '.join(TOWERS)}")
        self.tower_kind = tower
        if not self.min_views <= num_views <= self.max_views:
            raise ValueError(f"{name} takes {self.min_views} to {self.max_views} views, got {num_views}")
        self.num_views, self.resolution, self.embed_dim, self.channels = (
            num_views,
            resolution,
            embed_dim,
            channels,
        )
        self.build()

    def build(self) -> None:
        """Create the encoder's modules (its towers); the settings above are set when it runs."""

    @property
    def num_heads(self) -> int:
        return self.num_views if self.q_per_view else 1

    def tower(self, in_channels: int = 3, scale: float = RGB_SCALE) -> nn.Module:
        return TOWERS[self.tower_kind](in_channels, self.resolution, self.embed_dim, self.channels, scale)

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """Each view's own tower embedding (B, V, E), before any fusion (for per-view supervision);
        ``depth``: for encoders that read it (``sv_rgbd``: its one view's RGB-D embedding)."""
        raise ValueError(f"{type(self).__name__} has no per-view RGB towers")

    def training_mask(self, m: Tensor) -> Tensor:
        """The views fused in this mode (``mv_dropout`` draws a subset in training)."""
        return m

    def fusion_mask(self, rgb: Tensor, view_mask: Tensor | None) -> Tensor:
        """(B, V) bool: the views the encoder fuses for these images in its current mode."""
        return self.training_mask(self.mask(rgb, view_mask))

    def mask(self, rgb: Tensor, view_mask: Tensor | None) -> Tensor:
        if rgb.dim() != 5 or rgb.shape[1] != self.num_views:
            raise ValueError(f"expected rgb (B, {self.num_views}, H, W, 3), got {tuple(rgb.shape)}")
        return resolve_view_mask(view_mask, rgb.shape[0], self.num_views, rgb.device)

    def average(self, rgb: Tensor, m: Tensor, towers: list[nn.Module]) -> Tensor:
        """``sum_i m_i f_i(o_i) / sum_i m_i`` over the views."""
        total = sum(masked_tower(t, rgb[:, i], m[:, i], self.embed_dim) for i, t in enumerate(towers))
        return total / m.sum(1, keepdim=True).float()


class SingleViewEncoder(Encoder):
    """``sv_shoulder``: one RGB tower on the single (shoulder) view."""

    max_views = 1

    def build(self) -> None:
        self.rgb_tower = self.tower()

    def forward(
        self, rgb: Tensor, depth: Tensor | None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        m = self.mask(rgb, view_mask)
        return self.rgb_tower(rgb[:, 0])[:, None], m[:, :1]

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        self.mask(rgb, None)
        return self.rgb_tower(rgb[:, 0])[:, None].float()


class RGBDEncoder(Encoder):
    """``sv_rgbd``: shoulder RGB and shoulder depth in separate towers, embeddings concatenated and projected."""

    max_views = 1
    uses_depth = True

    def build(self) -> None:
        self.rgb_tower = self.tower()
        self.depth_tower = self.tower(1, DEPTH_SCALE)
        self.fuse = nn.Linear(2 * self.embed_dim, self.embed_dim)

    def forward(
        self, rgb: Tensor, depth: Tensor | None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        m = self.mask(rgb, view_mask)
        return self.view_embeddings(rgb, depth), m[:, :1]

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        if depth is None:
            raise ValueError("sv_rgbd needs depth images (obs_mode='rgb+depth')")
        self.mask(rgb, None)
        e = torch.cat([self.rgb_tower(rgb[:, 0]), self.depth_tower(depth[:, 0])], -1)
        return self.fuse(torch.relu(e))[:, None]


class MultiTowerEncoder(Encoder):
    """``mv_towers``: one tower per view (separate weights), embeddings averaged over the kept views."""

    def build(self) -> None:
        self.towers = nn.ModuleList(self.tower() for _ in range(self.num_views))

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        self.mask(rgb, None)
        return torch.stack([t(rgb[:, i]).float() for i, t in enumerate(self.towers)], 1)

    def forward(
        self, rgb: Tensor, depth: Tensor | None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        m = self.training_mask(self.mask(rgb, view_mask))
        ones = torch.ones(rgb.shape[0], 1, dtype=torch.bool, device=rgb.device)
        return self.average(rgb, m, list(self.towers))[:, None], ones


class SensorDropoutEncoder(MultiTowerEncoder):
    """``mv_dropout``: ``mv_towers`` whose view subset, in training mode, is drawn per sample uniformly
    from the ``2^V - 1`` non-empty subsets (the paper's implementation detail), or with ``all_views``
    = p, all views with probability p and a smaller subset otherwise (see :func:`sample_view_masks`).
    The drawn mask replaces the given one; in eval mode the given mask is used as is. Draws use
    torch's global RNG.
    """

    def __init__(self, *args, all_views: float | None = None, **kwargs):
        if all_views is not None and not 0.0 <= all_views <= 1.0:
            raise ValueError(f"all_views is a probability in [0, 1], got {all_views}")
        self.all_views = all_views
        super().__init__(*args, **kwargs)

    def training_mask(self, m: Tensor) -> Tensor:
        if not self.training:
            return m
        return sample_view_masks(m.shape[0], self.num_views, all_views=self.all_views).to(m.device)


class SiameseEncoder(Encoder):
    """``mv_siamese``: one tower shared by all views, embeddings averaged over the kept views."""

    def build(self) -> None:
        self.shared_tower = self.tower()

    def forward(
        self, rgb: Tensor, depth: Tensor | None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        m = self.mask(rgb, view_mask)
        b, i = m.nonzero(as_tuple=True)
        emb = self.shared_tower(rgb[b, i])
        total = rgb.new_zeros(rgb.shape[0], self.embed_dim, dtype=torch.float32).index_add(0, b, emb)
        ones = torch.ones(rgb.shape[0], 1, dtype=torch.bool, device=rgb.device)
        return (total / m.sum(1, keepdim=True).float())[:, None], ones

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        self.mask(rgb, None)
        b, v = rgb.shape[:2]
        return self.shared_tower(rgb.flatten(0, 1)).float().reshape(b, v, -1)


class QAggregateEncoder(Encoder):
    """``mv_qagg``: one tower per view, each feeding its own Q head (a whole Q-network per view).

    The network averages the per-view Q-values as probabilities (see
    :class:`mv_maniskill.agents.networks.QNetwork`) over the kept views.
    """

    q_per_view = True

    def build(self) -> None:
        self.towers = nn.ModuleList(self.tower() for _ in range(self.num_views))

    def forward(
        self, rgb: Tensor, depth: Tensor | None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        m = self.mask(rgb, view_mask)
        emb = torch.stack(
            [masked_tower(t, rgb[:, i], m[:, i], self.embed_dim) for i, t in enumerate(self.towers)], 1
        )
        return emb, m

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        self.mask(rgb, None)
        return torch.stack([t(rgb[:, i]).float() for i, t in enumerate(self.towers)], 1)


class StateMLPEncoder(Encoder):
    """``state_mlp``: privileged object positions and the tool position (``obs_mode="state"``) through
    an MLP. **For diagnosis only, never in the paper's tables**: it separates the RL recipe from
    vision (if QT-Opt cannot learn a task from its true state, no image encoder will)."""

    privileged = True
    max_views = 16

    def __init__(
        self,
        num_views: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        state_dim: int | None = None,
    ):
        super().__init__(num_views, resolution, embed_dim, channels)
        if state_dim is None or state_dim < 1:
            raise ValueError("state_mlp needs the size of the state observation (state_dim)")
        self.state_dim = state_dim
        width = self.input_width(state_dim)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * embed_dim), nn.ReLU(), nn.Linear(4 * embed_dim, embed_dim)
        )

    def features(self, state: Tensor) -> Tensor:
        """What the MLP reads: the state in decimetres."""
        return state * self.STATE_SCALE

    def forward(
        self, state: Tensor, depth: Tensor | None = None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        ones = torch.ones(state.shape[0], 1, dtype=torch.bool, device=state.device)
        return self.mlp(self.features(state))[:, None], ones

    STATE_SCALE = STATE_SCALE

    @staticmethod
    def input_width(state_dim: int) -> int:
        """Width of :meth:`features` for a state of ``state_dim`` numbers."""
        return state_dim

    @staticmethod
    def state_dim_of(input_width: int) -> int:
        """The state size whose features are ``input_width`` wide (how a checkpoint's weights say it)."""
        return input_width


class StateMLPFineEncoder(StateMLPEncoder):
    """``state_mlp_fine``: ``state_mlp`` with the tool-relative offsets (the state's last columns,
    ``tcp_to_*``: see :meth:`mv_maniskill.tasks.base.MVBinEnv.privileged_state`) also given at
    millimetre resolution, ``tanh(offset / s)`` for each ``s`` in :data:`FINE_SCALES` (2 cm and 5 mm:
    1 mm moves the finer one by 0.2 near zero, against 0.01 in decimetres). For diagnosis only, as
    ``state_mlp``: Insertion's seat leaves 4.5 mm a side, which a network reading decimetres must
    resolve from input differences of 0.045.

    The layout it relies on: the gripper bit, the tool position (3), the objects' positions (``R``
    numbers), then each object's offset from the tool (the same ``R``), so ``R = (D - 4) / 2``."""

    def __init__(
        self,
        num_views: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        state_dim: int | None = None,
    ):
        if state_dim is None or state_dim < 6 or (state_dim - 4) % 2:
            raise ValueError(
                f"state_mlp_fine needs a state of 1 + 3 + 2R numbers (gripper, tool, objects, their "
                f"offsets from the tool), got state_dim={state_dim!r}"
            )
        self.num_offsets = (state_dim - 4) // 2
        super().__init__(num_views, resolution, embed_dim, channels, state_dim)
        self.register_buffer("inv_scales", 1.0 / torch.tensor(FINE_SCALES))

    @staticmethod
    def input_width(state_dim: int) -> int:
        return state_dim + len(FINE_SCALES) * ((state_dim - 4) // 2)

    @staticmethod
    def state_dim_of(input_width: int) -> int:
        s = len(FINE_SCALES)  # input_width = D + s (D - 4) / 2
        return (2 * input_width + 4 * s) // (2 + s)

    def fine(self, offsets: Tensor) -> Tensor:
        """(B, O S): ``tanh(offset / s)`` of every offset (B, O) for each scale ``s`` of FINE_SCALES."""
        return torch.tanh(offsets[:, None, :] * self.inv_scales[:, None]).flatten(1)

    def features(self, state: Tensor) -> Tensor:
        """(B, D + 2R): the scaled state and its fine offsets."""
        return torch.cat([state * self.STATE_SCALE, self.fine(state[:, -self.num_offsets :])], 1)


class StateMLPRelEncoder(StateMLPFineEncoder):
    """``state_mlp_rel``: ``state_mlp`` on what a task's success depends on, the positions of things
    relative to each other, with no absolute x-y: the gripper bit, the tool's height, each object's
    offset from the tool and every pair of objects' offset (Insertion: the held block over the
    fixture's middle slot), each also as ``tanh(offset / s)`` for ``s`` in :data:`FINE_SCALES`. For
    diagnosis only, as ``state_mlp``: a network that reads absolute positions can tell the
    demonstrations apart by where their objects lie and learn each one's value without the rule that
    decides success (``scripts/lab/value_at_seat.py`` measures that on held-out demonstrations); here
    two scenes that differ by a shift in x-y read the same.

    The layout it relies on is ``state_mlp_fine``'s (whose layout check and fine scales it reuses):
    gripper, tool (3), ``R = 3K`` object coordinates, their ``R`` offsets from the tool."""

    def __init__(
        self,
        num_views: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        state_dim: int | None = None,
    ):
        if state_dim is None or state_dim < 7 or (state_dim - 4) % 6:
            raise ValueError(
                f"state_mlp_rel needs a state of 1 + 3 + 2R numbers, R = 3 per object (gripper, tool, "
                f"objects, their offsets from the tool), got state_dim={state_dim!r}"
            )
        self.num_objects = k = (state_dim - 4) // 6
        super().__init__(num_views, resolution, embed_dim, channels, state_dim)
        pairs = torch.triu_indices(k, k, offset=1)
        self.register_buffer("pair_i", pairs[0].clone())
        self.register_buffer("pair_j", pairs[1].clone())

    @staticmethod
    def input_width(state_dim: int) -> int:
        k = (state_dim - 4) // 6
        offsets = 3 * k + 3 * (k * (k - 1) // 2)
        return 2 + offsets * (1 + len(FINE_SCALES))

    @classmethod
    def state_dim_of(cls, input_width: int) -> int:
        for k in range(1, 64):
            if cls.input_width(4 + 6 * k) == input_width:
                return 4 + 6 * k
        raise ValueError(f"no state_mlp_rel state gives {input_width} features")

    def offsets(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """(B, K, 3) each object's offset from the tool and (B, P, 3) ``o_j - o_i`` of every pair ``i < j``."""
        k = self.num_objects
        objects = state[:, 4 : 4 + 3 * k].reshape(-1, k, 3)
        return state[:, 4 + 3 * k :].reshape(-1, k, 3), objects[:, self.pair_j] - objects[:, self.pair_i]

    def features(self, state: Tensor) -> Tensor:
        """(B, 2 + O (1 + S)): gripper, tool height (decimetres), the O offsets (decimetres) and their
        fine versions."""
        from_tool, between = self.offsets(state)
        rel = torch.cat([from_tool.flatten(1), between.flatten(1)], 1)
        return torch.cat(
            [state[:, :1], state[:, 3:4] * self.STATE_SCALE, rel * self.STATE_SCALE, self.fine(rel)], 1
        )


class StateMLPMovedEncoder(StateMLPRelEncoder):
    """``state_mlp_moved``: ``state_mlp_rel`` whose Q-head also sees where each scored action takes
    things: every offset the commanded displacement ``d`` shifts, as it would be after the move
    (each object from the tool, ``o - t - d``; each object from each other one, ``o_j - o_i - d``, as
    if ``o_i`` were held), in decimetres and at the fine scales (:class:`QHead`'s ``moved``). For
    diagnosis only, as ``state_mlp``. Insertion's seat leaves 4.5 mm a side while an action moves the
    tool by up to 10 cm: a head that reads the state and the action separately must compose "this
    offset plus this move" before it can be sharp in the result; here that sum is its input
    (docs/results.md, "A head that reads where each action leads", measures what it gives).

    The layout it relies on is ``state_mlp_rel``'s."""

    @property
    def num_moved(self) -> int:
        k = self.num_objects
        return k + k * (k - 1)

    def moved(self, state: Tensor) -> Tensor:
        """(B, M, 3) metres: the offsets a displacement ``d`` turns into ``offset - d``: the objects from
        the tool, then ``o_j - o_i`` and ``o_i - o_j`` of every pair ``i < j``."""
        from_tool, between = self.offsets(state)
        return torch.cat([from_tool, between, -between], 1)


class CandidateOrder:
    """Mixin of the ``*_sorted`` state encoders: the interchangeable blocks in one canonical order.
    Insertion's three blocks and Stacking II's six come in the actors' order, and the demonstrations
    pick one by a rule on all of their positions (the freest, :func:`mv_maniskill.scene.freest_block`,
    the first of equals): a network reading a fixed order must learn that selection and bind each
    block's x, y and z together before the value of reaching can be sharp, and a greedy agent that
    mixes two blocks' coordinates heads for neither. Here the candidates are re-ordered in every state
    before the encoder's features read them: the held one first (gripper closed: the one nearest the
    tool), then by grasp room, most first, equals in the actors' order, so at the start of an episode
    the first block is the one the scripted policies pick. The last object (the fixture, the target
    block) keeps its place. With one candidate (Stacking I) the state is unchanged.

    The layout it relies on is ``state_mlp_rel``'s (gripper, tool (3), ``K`` objects' positions, their
    offsets from the tool); ``candidate_half`` is the task's block half size, which the grasp room
    depends on (``MVBinEnv.block_half``)."""

    HELD_KEY = 1e4
    """Sort key of the held block, above any grasp room (metres; ``inf`` rooms count as 1e3)."""

    def __init__(
        self,
        num_views: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        state_dim: int | None = None,
        candidate_half: float | None = None,
    ):
        name = getattr(self, "name", type(self).__name__)
        if state_dim is None or state_dim < 10 or (state_dim - 4) % 6:
            raise ValueError(
                f"{name} needs a state of 1 + 3 + 6K numbers (gripper, tool, K objects, their offsets "
                f"from the tool), got state_dim={state_dim!r}"
            )
        if candidate_half is None or not 0 < candidate_half < 1:
            raise ValueError(
                f"{name} needs the task's block half size in metres (candidate_half), got "
                f"{candidate_half!r}: a task without blocks to choose from has nothing to sort"
            )
        super().__init__(num_views, resolution, embed_dim, channels, state_dim)
        self.num_objects = (state_dim - 4) // 6
        self.candidate_half = float(candidate_half)

    def order(self, state: Tensor) -> Tensor:
        """(B, K - 1) long: the candidates' indices in their canonical order, for each state."""
        k = self.num_objects
        cand = state[:, 4 : 4 + 3 * (k - 1)].reshape(-1, k - 1, 3)
        key = grasp_room(cand, self.candidate_half).clamp(max=1e3)
        from_tool = state[:, 4 + 3 * k : 4 + 3 * k + 3 * (k - 1)].reshape(-1, k - 1, 3)
        nearest = from_tool.norm(dim=-1).argmin(dim=1)
        held = state[:, 0] > 0.5
        rows = torch.arange(len(state), device=state.device)
        key[rows[held], nearest[held]] = self.HELD_KEY
        return torch.sort(key, dim=1, descending=True, stable=True).indices

    def sort(self, state: Tensor) -> Tensor:
        """``state`` with the candidates' positions and offsets in :meth:`order` (the same layout)."""
        k = self.num_objects
        if k < 3:
            return state
        idx = self.order(state)[..., None].expand(-1, -1, 3)
        out = state.clone()
        for start in (4, 4 + 3 * k):  # the positions, then the offsets from the tool
            block = state[:, start : start + 3 * (k - 1)].reshape(-1, k - 1, 3)
            out[:, start : start + 3 * (k - 1)] = block.gather(1, idx).flatten(1)
        return out

    def features(self, state: Tensor) -> Tensor:
        return super().features(self.sort(state))


class StateMLPSortedEncoder(CandidateOrder, StateMLPEncoder):
    """``state_mlp_sorted``: ``state_mlp`` on the state with its blocks in :class:`CandidateOrder`'s
    canonical order. For diagnosis only, as ``state_mlp``."""

    name = "state_mlp_sorted"


class StateMLPRelSortedEncoder(CandidateOrder, StateMLPRelEncoder):
    """``state_mlp_rel_sorted``: ``state_mlp_rel`` (the offsets between things, at decimetre and
    millimetre scales) on the state with its blocks in :class:`CandidateOrder`'s canonical order, so
    the held block's offset from the fixture is always the same features. For diagnosis only."""

    name = "state_mlp_rel_sorted"


class StateMLPMovedSortedEncoder(CandidateOrder, StateMLPMovedEncoder):
    """``state_mlp_moved_sorted``: ``state_mlp_moved`` (the head also reads every offset as each
    scored move leaves it) on the state with its blocks in :class:`CandidateOrder`'s canonical order,
    so "the held block over the slot after this move" is always the same head inputs. For diagnosis
    only."""

    name = "state_mlp_moved_sorted"

    def moved(self, state: Tensor) -> Tensor:
        return super().moved(self.sort(state))


class StateHead(nn.Module):
    """A linear read-out of the state from an encoder's embedding (mean over its heads' embeddings)."""

    SCALE = STATE_SCALE
    per_view = False
    per_view_estimates = False
    """Gives one estimate per view (B, V, D) instead of one (B, D) (see :class:`PerViewStateHead`)."""
    """Reads the fused embedding (B, H, E) with its head weights; see :class:`ViewMLPStateHead`."""

    def __init__(self, embed_dim: int, state_dim: int, mean: Tensor | None = None):
        super().__init__()
        self.linear = nn.Linear(embed_dim, state_dim)
        self.register_buffer("mean", torch.zeros(state_dim) if mean is None else mean.float().clone())

    @property
    def out_features(self) -> int:
        return int(self.mean.shape[0])

    def forward(self, embedding: Tensor, weight: Tensor) -> Tensor:
        w = weight.float()
        pooled = (embedding.float() * w[..., None]).sum(1) / w.sum(1, keepdim=True)
        return self.linear(torch.relu(pooled)) + self.mean


def readout_mlp(in_features: int, hidden: int, state_dim: int) -> nn.Sequential:
    """The 2-hidden-layer MLP of the non-linear read-outs (in -> hidden -> hidden -> state)."""
    return nn.Sequential(
        nn.Linear(in_features, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, state_dim),
    )


class ViewMLPStateHead(StateHead):
    """A non-linear read-out of the state from every view's own embedding: the V tower embeddings
    (zeroed where a view is masked) and the V mask bits, concatenated, through a 2-layer MLP.

    A mean over views read linearly (:class:`StateHead`) makes the 3-D estimate a sum of per-view
    terms; triangulating from several perspective views is not. Fitted on the frozen features of
    the spatial-softmax towers, an MLP on the concatenated view embeddings had a held-out median
    error of 9.4 mm for the tool and 8.0 mm for the target block from the tool, a linear read-out of
    the views' mean fitted the same way 10.2 and 9.2 mm (200 held-out demonstrations,
    ``scripts/lab/estimate_errors.py``). Takes ``(views (B, V, E), mask (B, V))``.
    """

    per_view = True

    def __init__(
        self, embed_dim: int, state_dim: int, num_views: int, hidden: int = 512, mean: Tensor | None = None
    ):
        nn.Module.__init__(self)
        self.num_views = num_views
        self.net = readout_mlp(num_views * (embed_dim + 1), hidden, state_dim)
        self.register_buffer("mean", torch.zeros(state_dim) if mean is None else mean.float().clone())

    def forward(self, views: Tensor, mask: Tensor) -> Tensor:
        m = mask.float()[..., None]
        x = torch.cat([torch.relu(views.float()) * m, m], -1).flatten(1)
        return self.net(x) + self.mean


class PerViewStateHead(StateHead):
    """One state estimate per view, each from that view's own embedding alone: V separate 2-layer
    MLPs (E -> hidden -> hidden -> D), each view's output (B, V, D) regressing the whole state.

    The read-out of ``mv_qagg`` (Q-aggregate), whose views never meet before their Q-values are
    averaged: each view's Q-network reads the state through its own tower and its own read-out.
    Takes ``(views (B, V, E), mask (B, V))`` like :class:`ViewMLPStateHead`; the mask is not used
    (each estimate depends on its own view only; the Q-average drops the masked views)."""

    per_view = True
    per_view_estimates = True

    def __init__(
        self, embed_dim: int, state_dim: int, num_views: int, hidden: int = 512, mean: Tensor | None = None
    ):
        nn.Module.__init__(self)
        self.num_views = num_views
        self.nets = nn.ModuleList(readout_mlp(embed_dim, hidden, state_dim) for _ in range(num_views))
        self.register_buffer("mean", torch.zeros(state_dim) if mean is None else mean.float().clone())

    def forward(self, views: Tensor, mask: Tensor) -> Tensor:
        x = torch.relu(views.float())
        return torch.stack([net(x[:, v]) for v, net in enumerate(self.nets)], 1) + self.mean


READOUT_HEADS = {"linear": StateHead, "view_mlp": ViewMLPStateHead, "per_view": PerViewStateHead}
"""State read-outs by name (``mv-train --readout-head``); ``per_view`` is ``mv_qagg``'s, and only its."""


class StateReadoutEncoder(nn.Module):
    """An image encoder read through an estimate of the task's state (a deviation from the paper).

    The image encoder's embedding goes through a :class:`StateHead` to an estimate (B, D) of the
    privileged state, in decimetres, and that through the same MLP as ``state_mlp``: the Q-head sees
    the images only through the positions they were trained to show (``mv-train --state-readout``,
    the read-out trained by state-supervised pretraining). The agent still acts on images and the
    gripper bit alone; the estimate is part of its network, not an input. ``readout`` and ``mlp``
    run in float32 even when the towers run in bfloat16 (a bfloat16 decimetre carries 8 bits: 2 mm
    at half a metre).

    For ``mv_qagg`` (one Q-network per view) the read-out is :class:`PerViewStateHead`: each view
    estimates the state from its own image, through its own MLP to its own Q-head, and the views
    meet only in the average of their Q-values, as in the paper's Q-aggregate.
    """

    privileged = False

    def __init__(self, image_encoder: Encoder, state_dim: int, head: str = "linear"):
        super().__init__()
        if getattr(image_encoder, "privileged", False):
            raise ValueError(f"a state read-out takes an image encoder, not {type(image_encoder).__name__}")
        if image_encoder.q_per_view != (head == "per_view"):
            raise ValueError(
                "the per_view read-out is the read-out of an encoder with one Q-network per view (mv_qagg), "
                f"and such an encoder takes only it; got {type(image_encoder).__name__} with {head!r}"
            )
        if state_dim < 1:
            raise ValueError(f"a state read-out needs the state's size, got {state_dim}")
        self.image_encoder = image_encoder
        self.num_views, self.resolution, self.embed_dim = (
            image_encoder.num_views,
            image_encoder.resolution,
            image_encoder.embed_dim,
        )
        self.uses_depth = image_encoder.uses_depth
        if head not in READOUT_HEADS:
            raise ValueError(f"unknown read-out head {head!r}; valid heads are {', '.join(READOUT_HEADS)}")
        e, v = image_encoder.embed_dim, image_encoder.num_views
        self.readout = (
            READOUT_HEADS[head](e, state_dim, v) if READOUT_HEADS[head].per_view else StateHead(e, state_dim)
        )
        self.per_view_estimates = self.readout.per_view_estimates
        self.num_heads = v if self.per_view_estimates else 1
        self.mlp = (
            nn.ModuleList(self.state_mlp(state_dim, e) for _ in range(v))
            if self.per_view_estimates
            else self.state_mlp(state_dim, e)
        )

    @staticmethod
    def state_mlp(state_dim: int, embed_dim: int) -> nn.Module:
        return nn.Sequential(
            nn.Linear(state_dim, 4 * embed_dim), nn.ReLU(), nn.Linear(4 * embed_dim, embed_dim)
        )

    @property
    def estimate_size(self) -> int:
        """Numbers per frame of :meth:`estimate`: the state's, once per view for a per-view read-out."""
        return self.readout.out_features * self.num_heads

    def estimate(self, rgb: Tensor, view_mask: Tensor | None = None, depth: Tensor | None = None) -> Tensor:
        """The state estimate (B, D), in decimetres, from the images of the kept views; with a
        per-view read-out, each view's estimate (B, V * D), views after one another.

        When the image encoder and read-out are frozen and shared by several networks (the learner's
        online and target networks, see ``Learner.freeze``), the last estimate is kept on the shared
        read-out and returned again for the very same image tensor (same object, not modified since),
        so the two target networks' encodings of one batch compute the towers once."""
        fixed = not self.image_encoder.training and not any(
            p.requires_grad for p in self.image_encoder.parameters()
        )
        memo = getattr(self.readout, "_memo", None)
        versions = (rgb._version, None if depth is None else depth._version)
        if (
            fixed
            and memo is not None
            and memo[0] is rgb
            and memo[2] is view_mask
            and memo[3] is depth
            and memo[1] == versions
        ):
            return memo[4]
        out = self._estimate(rgb, view_mask, depth)
        if fixed and not torch.is_grad_enabled():
            self.readout._memo = (rgb, versions, view_mask, depth, out)
        return out

    def _estimate(self, rgb: Tensor, view_mask: Tensor | None, depth: Tensor | None = None) -> Tensor:
        if self.readout.per_view:
            views = self.image_encoder.view_embeddings(rgb, depth)
            m = self.image_encoder.fusion_mask(rgb, view_mask)
            with torch.autocast(rgb.device.type, enabled=False):
                return self.readout(views, m).flatten(1)
        emb, w = self.image_encoder(rgb, depth, view_mask)
        with torch.autocast(rgb.device.type, enabled=False):
            return self.readout(emb.float(), w)

    def forward(
        self, rgb: Tensor, depth: Tensor | None = None, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        emb, weight = self.embed_estimate(self.estimate(rgb, view_mask, depth))
        if self.per_view_estimates:  # one Q-network per view: the Q-average keeps the given views
            weight = self.image_encoder.mask(rgb, view_mask)
        return emb, weight

    def embed_estimate(self, est: Tensor) -> tuple[Tensor, Tensor]:
        """The embedding (B, 1, E) and head weight of a state estimate (B, D) in decimetres; of
        per-view estimates (B, V * D), one embedding per view (B, V, E), every view weighted."""
        with torch.autocast(est.device.type, enabled=False):
            if self.per_view_estimates:
                per_view = est.float().reshape(est.shape[0], self.num_heads, -1)
                out = torch.stack([mlp(per_view[:, k]) for k, mlp in enumerate(self.mlp)], 1)
            else:
                out = self.mlp(est.float())[:, None]
        return out, torch.ones(est.shape[0], out.shape[1], dtype=torch.bool, device=est.device)

    def view_embeddings(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        return self.image_encoder.view_embeddings(rgb, depth)

    def pretrained_parts(self) -> list[nn.Module]:
        """What state-supervised pretraining trains (and ``--freeze-encoder`` keeps fixed)."""
        return [self.image_encoder, self.readout]


ENCODERS: dict[str, type[Encoder]] = {
    "sv_shoulder": SingleViewEncoder,
    "sv_rgbd": RGBDEncoder,
    "mv_towers": MultiTowerEncoder,
    "mv_siamese": SiameseEncoder,
    "mv_dropout": SensorDropoutEncoder,
    "mv_qagg": QAggregateEncoder,
    "state_mlp": StateMLPEncoder,
    "state_mlp_fine": StateMLPFineEncoder,
    "state_mlp_rel": StateMLPRelEncoder,
    "state_mlp_moved": StateMLPMovedEncoder,
    "state_mlp_sorted": StateMLPSortedEncoder,
    "state_mlp_rel_sorted": StateMLPRelSortedEncoder,
    "state_mlp_moved_sorted": StateMLPMovedSortedEncoder,
}
SINGLE_VIEW_ENCODERS = frozenset(k for k, v in ENCODERS.items() if v.max_views == 1)
PRIVILEGED_ENCODERS = frozenset(k for k, v in ENCODERS.items() if getattr(v, "privileged", False))
"""Encoders that read privileged state: diagnosis only, never in the paper's tables."""


def encoder_class(name: str) -> type[Encoder]:
    """The encoder class registered as ``name``; ``ValueError`` listing the valid names otherwise."""
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; valid encoders are {', '.join(ENCODERS)}")
    return ENCODERS[name]


def make_encoder(
    name: str,
    num_views: int,
    resolution: int,
    embed_dim: int = EMBED_DIM,
    channels: int = CHANNELS,
    state_dim: int | None = None,
    tower: str = "strided",
    dropout_all_views: float | None = None,
    candidate_half: float | None = None,
) -> Encoder:
    """Build the encoder registered as ``name`` for ``num_views`` views of ``resolution`` pixels
    (``state_dim``: size of the state observation, for ``state_mlp`` only; ``tower``: a name of
    :data:`mv_maniskill.agents.networks.TOWERS`; ``dropout_all_views``: for ``mv_dropout`` only, the
    share of training samples that keep every view, ``None`` for the paper's uniform draw;
    ``candidate_half``: the task's block half size, for the ``*_sorted`` state encoders only)."""
    cls = encoder_class(name)
    if dropout_all_views is not None and not issubclass(cls, SensorDropoutEncoder):
        raise ValueError(f"dropout_all_views is a setting of mv_dropout, not of {name}")
    if issubclass(cls, CandidateOrder):
        return cls(
            num_views, resolution, embed_dim, channels, state_dim=state_dim, candidate_half=candidate_half
        )
    if name in PRIVILEGED_ENCODERS:
        return cls(num_views, resolution, embed_dim, channels, state_dim=state_dim)
    if dropout_all_views is not None:
        return cls(num_views, resolution, embed_dim, channels, tower, all_views=dropout_all_views)
    return cls(num_views, resolution, embed_dim, channels, tower)
