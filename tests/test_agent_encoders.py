"""Encoders: shapes for every view subset, gradients only through the towers in use, dropout masks."""

import itertools

import numpy as np
import pytest
import torch
from scipy import stats

from mv_maniskill.agents import ENCODERS, ModelConfig, build_qnetwork
from mv_maniskill.agents.encoders import (
    PRIVILEGED_ENCODERS,
    SINGLE_VIEW_ENCODERS,
    make_encoder,
    sample_view_masks,
)
from mv_maniskill.agents.networks import TOWERS, QEnsemble

IMAGE_ENCODERS = [n for n in ENCODERS if n not in PRIVILEGED_ENCODERS]

RES = 16


def obs_batch(b: int, v: int, depth: bool, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {
        "rgb": torch.randint(0, 256, (b, v, RES, RES, 3), generator=g, dtype=torch.uint8),
        "gripper": torch.randint(0, 2, (b, 1), generator=g).float(),
    }
    if depth:
        obs["depth"] = torch.randint(500, 3000, (b, v, RES, RES, 1), generator=g).to(torch.uint16)
    return obs


def subsets(v: int):
    for k in range(1, v + 1):
        yield from itertools.combinations(range(v), k)


def tower_params(qnet) -> dict[str, list[torch.nn.Parameter]]:
    """Parameters of each vision tower, by module name."""
    out = {}
    for name, mod in qnet.encoder.named_modules():
        if type(mod).__name__ in ("ConvTower", "SpatialSoftmaxTower"):
            out[name] = list(mod.parameters())
    return out


def tower_views(name: str, tower: str, v: int) -> set[int]:
    """Views a tower reads."""
    if tower.startswith("towers."):
        return {int(tower.split(".")[1])}
    if tower == "shared_tower":
        return set(range(v))
    return {0}


@pytest.mark.parametrize("tower", list(TOWERS))
@pytest.mark.parametrize("name", IMAGE_ENCODERS)
def test_shapes_and_gradients_for_every_view_subset(name, tower):
    v = 1 if name in SINGLE_VIEW_ENCODERS else 3
    torch.manual_seed(0)
    qnet = build_qnetwork(ModelConfig(encoder=name, embed_dim=16, channels=8, tower=tower), v, RES)
    qnet.eval()  # evaluation: the given mask is used as is (no sensor dropout)
    obs = obs_batch(4, v, qnet.uses_depth)
    actions = torch.rand(4, 6)
    for keep in subsets(v):
        mask = torch.zeros(v, dtype=torch.bool)
        mask[list(keep)] = True
        qnet.zero_grad(set_to_none=True)
        out = qnet(obs, actions, mask)
        assert out.shape == (4,)
        assert qnet(obs, torch.rand(4, 5, 6), mask).shape == (4, 5)
        out.sum().backward()
        for tower, params in tower_params(qnet).items():
            used = bool(tower_views(name, tower, v) & set(keep))
            norm = sum(float(p.grad.abs().sum()) if p.grad is not None else 0.0 for p in params)
            assert (norm > 0) == used, (name, keep, tower, norm)


@pytest.mark.parametrize("name", ["mv_towers", "mv_dropout", "mv_siamese", "mv_qagg"])
def test_masked_views_are_ignored_not_zeroed(name):
    # changing the images of a masked-out view changes nothing; feeding it as zeros would not be the same
    qnet = build_qnetwork(ModelConfig(encoder=name, embed_dim=16, channels=8), 3, RES).eval()
    obs = obs_batch(3, 3, False)
    other = {k: t.clone() for k, t in obs.items()}
    other["rgb"][:, 2] = 255 - other["rgb"][:, 2]
    a = torch.rand(3, 6)
    mask = torch.tensor([True, True, False])
    torch.testing.assert_close(qnet(obs, a, mask), qnet(other, a, mask))
    per_sample = torch.tensor([[True, False, False], [False, True, True], [True, True, True]])
    full = qnet(obs, a, per_sample)
    for i in range(3):
        torch.testing.assert_close(
            full[i : i + 1], qnet({k: t[i : i + 1] for k, t in obs.items()}, a[i : i + 1], per_sample[i])
        )


def test_spatial_softmax_keypoints_are_the_hot_pixels_coordinates():
    from mv_maniskill.agents.networks import SpatialSoftmaxTower

    tower = SpatialSoftmaxTower(3, 64, embed_dim=8, channels=3, scale=1.0)
    assert tower.conv[-1].stride == (1, 1) and len(tower.conv) == 5  # 64 -> 32 -> 16, then keypoint maps
    tower.conv = torch.nn.Identity()  # the soft-argmax alone, on a 16x16 map per channel
    img = torch.zeros(2, 16, 16, 3)
    img[0, 3, 12, 0] = img[0, 0, 0, 1] = img[0, 15, 15, 2] = img[1, 8, 4, 0] = 50.0
    kp = tower.keypoints(img)
    grid = torch.linspace(-1, 1, 16)
    torch.testing.assert_close(kp[0, 0], torch.stack([grid[12], grid[3]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(kp[0, 1], torch.tensor([-1.0, -1.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(kp[0, 2], torch.tensor([1.0, 1.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(kp[1, 0], torch.stack([grid[4], grid[8]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(kp[1, 1], torch.zeros(2), atol=1e-6, rtol=0)  # a flat map: the centre


@pytest.mark.parametrize("name", IMAGE_ENCODERS)
def test_view_embeddings_are_what_the_encoder_fuses(name):
    v = 1 if name in SINGLE_VIEW_ENCODERS else 3
    torch.manual_seed(0)
    enc = make_encoder(name, v, RES, embed_dim=8, channels=4).eval()
    obs = obs_batch(4, v, enc.uses_depth)
    if enc.uses_depth:  # sv_rgbd's one view is its RGB and depth fused
        with pytest.raises(ValueError, match="sv_rgbd needs depth images"):
            enc.view_embeddings(obs["rgb"])
    views = enc.view_embeddings(obs["rgb"], obs.get("depth"))
    assert views.shape == (4, v, 8)
    emb, w = enc(obs["rgb"], obs.get("depth"))
    # fused encoders average their views' embeddings; mv_qagg keeps one head per view
    fused = views if enc.q_per_view else views.mean(1, keepdim=True)
    torch.testing.assert_close(emb.float(), fused, atol=1e-5, rtol=1e-5)


def test_empty_mask_and_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown tower 'resnet'; valid towers are strided, spatial_softmax"):
        build_qnetwork(ModelConfig(encoder="mv_towers", tower="resnet"), 3, RES)
    qnet = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8), 3, RES)
    with pytest.raises(ValueError, match="keeps no view"):
        qnet(obs_batch(2, 3, False), torch.rand(2, 6), torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="valid encoders are sv_shoulder, sv_rgbd, mv_towers"):
        make_encoder("mv_magic", 3, RES)
    with pytest.raises(ValueError, match="takes 1 to 1 views"):
        make_encoder("sv_shoulder", 3, RES)


def test_only_images_and_gripper_reach_the_network():
    qnet = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8), 3, RES)
    obs = obs_batch(2, 3, False)
    obs["state"] = torch.zeros(2, 7)
    with pytest.raises(ValueError, match="extra keys state"):
        qnet(obs, torch.rand(2, 6))


def test_sensor_dropout_masks_uniform_over_nonempty_subsets():
    masks = sample_view_masks(70_000, 3, torch.Generator().manual_seed(0))
    assert masks.any(1).all()
    codes = (masks.long() * torch.tensor([1, 2, 4])).sum(1).numpy()
    counts = np.bincount(codes, minlength=8)
    assert counts[0] == 0
    # 7 cells, expected 10000 each; chi-square with 6 degrees of freedom
    p = stats.chisquare(counts[1:]).pvalue
    assert p > 1e-3, counts


def test_sensor_dropout_all_views_share():
    """With all_views=0.5, half of 60,000 masks keep all three views (binomial sd 122) and the six
    smaller subsets share the other half evenly (5,000 each); 0 and 1 are the two extremes."""
    masks = sample_view_masks(60_000, 3, torch.Generator().manual_seed(0), all_views=0.5)
    codes = (masks.long() * torch.tensor([1, 2, 4])).sum(1).numpy()
    counts = np.bincount(codes, minlength=8)
    assert counts[0] == 0 and abs(counts[7] - 30_000) < 600, counts
    assert stats.chisquare(counts[1:7]).pvalue > 1e-3, counts
    assert not sample_view_masks(1000, 3, all_views=0.0).all(1).any()
    assert sample_view_masks(1000, 3, all_views=1.0).all()
    assert sample_view_masks(10, 1, all_views=0.0).all()  # one view: its only non-empty subset
    with pytest.raises(ValueError, match="probability"):
        sample_view_masks(10, 3, all_views=1.5)


def test_dropout_all_views_one_is_the_plain_towers():
    """A dropout encoder that always keeps every view gives in training mode what it gives in eval
    mode with no mask; other encoders refuse the setting."""
    qnet = build_qnetwork(
        ModelConfig(encoder="mv_dropout", embed_dim=16, channels=8, dropout_all_views=1.0), 3, RES
    )
    obs, a = obs_batch(16, 3, False), torch.rand(16, 6)
    qnet.eval()
    ref = qnet(obs, a)
    qnet.train()
    torch.testing.assert_close(qnet(obs, a), ref)
    with pytest.raises(ValueError, match="setting of mv_dropout, not of mv_towers"):
        build_qnetwork(
            ModelConfig(encoder="mv_towers", embed_dim=16, channels=8, dropout_all_views=0.5), 3, RES
        )


def test_dropout_only_in_training_mode():
    qnet = build_qnetwork(ModelConfig(encoder="mv_dropout", embed_dim=16, channels=8), 3, RES)
    obs, a = obs_batch(64, 3, False), torch.rand(64, 6)
    qnet.eval()
    torch.testing.assert_close(qnet(obs, a), qnet(obs, a))
    qnet.train()
    torch.manual_seed(0)
    x = qnet(obs, a)
    torch.manual_seed(1)
    assert not torch.allclose(x, qnet(obs, a))


@pytest.mark.parametrize("encoder", ["mv_towers", "mv_dropout"])
def test_view_mlp_readout_ignores_masked_views_and_matches_the_linear_one_in_shape(encoder):
    torch.manual_seed(0)
    qnet = build_qnetwork(
        ModelConfig(encoder=encoder, embed_dim=16, channels=8, state_readout=True, readout_head="view_mlp"),
        3,
        RES,
        state_dim=16,
    ).eval()
    enc = qnet.encoder
    obs = obs_batch(8, 3, False)
    other = obs["rgb"].clone()
    other[:, 1] = 255 - other[:, 1]  # another image in the left view
    keep = torch.tensor([True, False, True]).expand(8, 3)
    with torch.no_grad():
        est = enc.estimate(obs["rgb"], keep)
        assert est.shape == (8, 16)
        torch.testing.assert_close(enc.estimate(other, keep), est)  # the masked view is not read
        assert not torch.allclose(enc.estimate(other), enc.estimate(obs["rgb"]))  # an unmasked one is
    linear = build_qnetwork(
        ModelConfig(encoder=encoder, embed_dim=16, channels=8, state_readout=True), 3, RES, state_dim=16
    )
    assert linear.encoder.readout.out_features == enc.readout.out_features == 16
    with pytest.raises(ValueError, match="valid heads are linear, view_mlp, per_view"):
        build_qnetwork(
            ModelConfig(encoder=encoder, embed_dim=16, state_readout=True, readout_head="x"),
            3,
            RES,
            state_dim=16,
        )


def test_qagg_readout_estimates_the_state_from_each_view_alone_and_averages_the_kept_views_q():
    torch.manual_seed(0)
    # raw action features: the heads called one by one below read the actions as given
    model = ModelConfig(
        "mv_qagg", 16, channels=8, state_readout=True, readout_head="per_view", action_features="raw"
    )
    qnet = build_qnetwork(
        model,
        3,
        RES,
        state_dim=16,
    ).eval()
    enc = qnet.encoder
    assert enc.num_heads == len(qnet.heads) == 3 and enc.estimate_size == 48
    obs, act = obs_batch(6, 3, False), torch.rand(6, 4, 6)
    other = obs["rgb"].clone()
    other[:, 1] = 255 - other[:, 1]  # another image in the left view
    with torch.no_grad():
        est, est_other = enc.estimate(obs["rgb"]).reshape(6, 3, 16), enc.estimate(other).reshape(6, 3, 16)
        # each view's estimate reads its own image only
        torch.testing.assert_close(est_other[:, [0, 2]], est[:, [0, 2]])
        assert not torch.allclose(est_other[:, 1], est[:, 1])
        # the Q of a subset is the mean probability of the kept views' own Q-networks
        state = qnet.encode(obs)
        per_view = torch.stack(
            [torch.sigmoid(h(state.embedding[:, k], state.gripper, act)) for k, h in enumerate(qnet.heads)], 1
        )
        for keep in ([True, True, True], [True, False, True], [False, True, False]):
            m = torch.tensor(keep)
            got = torch.sigmoid(qnet(obs, act, m))
            torch.testing.assert_close(got, per_view[:, m].mean(1), rtol=0, atol=1e-5)
        # the cached estimate embeds as the images do
        cached = qnet.score(qnet.encode_estimate(enc.estimate(obs["rgb"]), obs["gripper"]), act)
        torch.testing.assert_close(cached, qnet.score(state, act))
    with pytest.raises(ValueError, match="its state read-out is --readout-head per_view, which is its alone"):
        build_qnetwork(
            ModelConfig(encoder="mv_qagg", embed_dim=16, state_readout=True, readout_head="view_mlp"),
            3,
            RES,
            state_dim=16,
        )
    with pytest.raises(
        ValueError, match=r"which is its alone \(got --encoder mv_towers --readout-head per_view\)"
    ):
        build_qnetwork(
            ModelConfig(encoder="mv_towers", embed_dim=16, state_readout=True, readout_head="per_view"),
            3,
            RES,
            state_dim=16,
        )


def two_members(seed: int):
    """Two ``mv_towers`` Q-networks drawn after ``torch.manual_seed(seed)``, and a batch of 5
    observations with 4 actions each."""
    torch.manual_seed(seed)
    a = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8), 3, RES).eval()
    b = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8), 3, RES).eval()
    return a, b, obs_batch(5, 3, False), torch.rand(5, 4, 6)


def test_an_ensemble_scores_the_mean_probability_of_its_members():
    a, b, obs, act = two_members(seed=0)
    with torch.no_grad():
        pa, pb = torch.sigmoid(a(obs, act)), torch.sigmoid(b(obs, act))
        both = torch.sigmoid(QEnsemble([a, b])(obs, act))
        torch.testing.assert_close(both, (pa + pb) / 2, rtol=0, atol=1e-6)
        torch.testing.assert_close(torch.sigmoid(QEnsemble([a])(obs, act)), pa, rtol=0, atol=1e-6)
        assert not torch.allclose(pa, pb)  # two different members, so the mean is not either one
        # a view mask reaches every member
        m = torch.tensor([True, False, False])
        torch.testing.assert_close(
            torch.sigmoid(QEnsemble([a, b])(obs, act, m)),
            (torch.sigmoid(a(obs, act, m)) + torch.sigmoid(b(obs, act, m))) / 2,
            rtol=0,
            atol=1e-6,
        )
    with pytest.raises(ValueError, match="at least one"):
        QEnsemble([])


def test_a_pessimistic_ensemble_of_two_scores_the_lower_of_its_members_an_optimistic_one_the_higher():
    # two members: mean - 1 x std (std over the two, |pa - pb| / 2) is min(pa, pb) by hand;
    # half that pessimism is halfway between the mean and the lower one
    a, b, obs, act = two_members(seed=1)
    with torch.no_grad():
        pa, pb = torch.sigmoid(a(obs, act)), torch.sigmoid(b(obs, act))
        assert (pa - pb).abs().max() > 0.01
        low = torch.sigmoid(QEnsemble([a, b], pessimism=1.0)(obs, act))
        torch.testing.assert_close(low, torch.minimum(pa, pb), rtol=0, atol=1e-5)
        half = torch.sigmoid(QEnsemble([a, b], pessimism=0.5)(obs, act))
        torch.testing.assert_close(half, ((pa + pb) / 2 + torch.minimum(pa, pb)) / 2, rtol=0, atol=1e-5)
        high = torch.sigmoid(QEnsemble([a, b], pessimism=-1.0)(obs, act))  # optimism: the higher one
        torch.testing.assert_close(high, torch.maximum(pa, pb), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="pessimism is a finite number, got nan"):
        QEnsemble([a, b], pessimism=float("nan"))


def test_fine_state_features_are_the_tool_offsets_at_millimetre_scale_from_the_real_env():
    from mv_maniskill.agents.encoders import FINE_SCALES, StateMLPFineEncoder
    from mv_maniskill.envs import make_env

    env = make_env("MVInsertion-v1", obs_mode="state")
    try:
        obs, _ = env.reset(seed=3)
        parts = env.unwrapped.privileged_state()
        rel = np.concatenate(
            [
                (parts[k] - parts["tcp_pos"].repeat(1, parts[k].shape[1] // 3)).numpy()[0]
                for k in parts
                if k != "tcp_pos"
            ]
        )
    finally:
        env.close()
    assert obs.shape == (28,)  # gripper, tool (3), 3 blocks and the fixture (12), their offsets (12)
    enc = StateMLPFineEncoder(1, 64, 16, state_dim=28)
    assert enc.num_offsets == 12 and StateMLPFineEncoder.state_dim_of(enc.mlp[0].in_features) == 28
    np.testing.assert_allclose(obs[-12:], rel, atol=1e-6)  # the last R columns are the tool offsets
    f = enc.features(torch.as_tensor(obs)[None])[0]
    np.testing.assert_allclose(f[:28].numpy(), obs * 10.0, rtol=1e-6)
    np.testing.assert_allclose(f[28:40].numpy(), np.tanh(rel / FINE_SCALES[0]), atol=1e-5)
    np.testing.assert_allclose(f[40:].numpy(), np.tanh(rel / FINE_SCALES[1]), atol=1e-5)
    # a 1 mm offset near zero: 0.01 in decimetres, tanh(0.2) = 0.197 at the 5 mm scale
    x = torch.zeros(1, 28)
    x[0, -1] = 0.001
    g = enc.features(x)[0]
    assert g[27].item() == pytest.approx(0.01) and g[-1].item() == pytest.approx(0.1974, abs=1e-4)
    with pytest.raises(ValueError, match="1 \\+ 3 \\+ 2R"):
        StateMLPFineEncoder(1, 64, 16, state_dim=27)


def test_a_fine_state_run_loads_with_its_state_size_read_from_its_weights(tmp_path):
    from mv_maniskill.agents.encoders import ENCODERS

    q = build_qnetwork(ModelConfig(encoder="state_mlp_fine", embed_dim=8), 1, 64, state_dim=28)
    width = q.encoder.mlp[0].in_features
    assert width == 28 + 2 * 12
    assert ENCODERS["state_mlp_fine"].state_dim_of(width) == 28
    assert ENCODERS["state_mlp"].state_dim_of(28) == 28


def test_relative_state_features_are_the_offsets_between_things_and_ignore_a_shift_in_x_y():
    from mv_maniskill.agents.encoders import ENCODERS, FINE_SCALES, StateMLPRelEncoder
    from mv_maniskill.envs import make_env

    env = make_env("MVInsertion-v1", obs_mode="state")
    try:
        obs, _ = env.reset(seed=3)
        parts = {k: v.numpy()[0] for k, v in env.unwrapped.privileged_state().items()}
    finally:
        env.close()
    enc = StateMLPRelEncoder(1, 64, 16, state_dim=28)
    assert enc.num_objects == 4  # 3 blocks and the fixture
    objects = np.concatenate([parts["blocks_pos"], parts["fixture_pos"]]).reshape(4, 3)
    pairs = [objects[j] - objects[i] for i in range(4) for j in range(i + 1, 4)]
    rel = np.concatenate([(objects - parts["tcp_pos"]).ravel(), *pairs])  # 12 + 6 pairs x 3 = 30
    f = enc.features(torch.as_tensor(obs)[None])[0].numpy()
    assert f.shape == (2 + 30 * 3,) and StateMLPRelEncoder.input_width(28) == 92
    assert f[0] == obs[0] and f[1] == pytest.approx(parts["tcp_pos"][2] * 10.0)  # gripper, tool height
    np.testing.assert_allclose(f[2:32], rel * 10.0, atol=1e-5)
    # the last block's offset from the fixture (pair 2-3) is the last pair: how far it is from the slot
    np.testing.assert_allclose(f[29:32], (objects[3] - objects[2]) * 10.0, atol=1e-5)
    np.testing.assert_allclose(f[32:62], np.tanh(rel / FINE_SCALES[0]), atol=1e-5)
    np.testing.assert_allclose(f[62:], np.tanh(rel / FINE_SCALES[1]), atol=1e-5)
    # the same scene 7 cm to the left and 3 cm forward reads the same (absolute x-y are columns 1, 2
    # and each object's first two coordinates); a 1 mm shift of the fixture alone does not
    shifted = torch.as_tensor(obs).clone()
    for c in [1, *range(4, 16, 3)]:
        shifted[c] += 0.07
    for c in [2, *range(5, 16, 3)]:
        shifted[c] += 0.03
    np.testing.assert_allclose(enc.features(shifted[None])[0].numpy(), f, atol=1e-5)
    moved = torch.as_tensor(obs).clone()
    moved[13] += 0.001
    g = enc.features(moved[None])[0].numpy()
    assert g[29] == pytest.approx(f[29] + 0.01, abs=1e-5)
    assert ENCODERS["state_mlp_rel"].state_dim_of(92) == 28
    with pytest.raises(ValueError, match="R = 3 per object"):
        StateMLPRelEncoder(1, 64, 16, state_dim=26)


def test_moved_offsets_are_where_the_step_takes_the_tool_in_the_simulator():
    """state_mlp_moved's head reads each object's offset from the tool after the scored action's move:
    on the real arm, a free move of up to 3.2 cm lands within 0.5 mm of it (the end-effector
    controller tracks its target to about 0.1 mm in one step), and the pairs' offsets shift by the
    same displacement."""
    from mv_maniskill.agents.encoders import StateMLPMovedEncoder
    from mv_maniskill.agents.networks import FINE_SCALES, QHead
    from mv_maniskill.envs import make_env

    enc = StateMLPMovedEncoder(1, 64, 16, state_dim=28)
    assert enc.num_moved == 4 + 12  # 4 objects from the tool, 6 pairs both ways
    head = QHead(16, 8, merge="concat", moved=enc.num_moved)
    env = make_env("MVInsertion-v1", obs_mode="state")
    try:
        obs, _ = env.reset(seed=3)
        for move in ([0.3, 0.0, 0.0], [0.0, -0.2, 0.1], [0.05, 0.05, -0.1]):
            state = torch.as_tensor(obs)[None]
            moved = enc.moved(state)
            action = torch.tensor([[move + [0.0, 0.0, 0.0]]])
            feats = head.moved_features(moved, action)[0, 0]
            after = feats[: 16 * 3].reshape(16, 3) / 10.0  # decimetres -> metres
            objects = state[0, 4:16].reshape(4, 3)
            np.testing.assert_allclose(after[:4], moved[0, :4] - 0.1 * torch.tensor(move), atol=1e-6)
            # the pair (block 0, fixture): fixture - block 0, minus the move (block 0 held)
            np.testing.assert_allclose(
                after[4 + 2], objects[3] - objects[0] - 0.1 * torch.tensor(move), atol=1e-6
            )
            np.testing.assert_allclose(
                after[10 + 2], objects[0] - objects[3] - 0.1 * torch.tensor(move), atol=1e-6
            )
            np.testing.assert_allclose(feats[48:96], torch.tanh(after.flatten() / FINE_SCALES[0]), atol=1e-6)
            np.testing.assert_allclose(feats[96:], torch.tanh(after.flatten() / FINE_SCALES[1]), atol=1e-6)
            obs, *_ = env.step(np.array(move + [0.0, 0.0, 0.0], dtype=np.float32))
            landed = torch.as_tensor(obs)[16:28].reshape(4, 3)
            assert (landed - after[:4]).abs().max() < 5e-4
    finally:
        env.close()
    with pytest.raises(ValueError, match="offsets after the move"):
        head(torch.zeros(1, 16), torch.zeros(1, 1), torch.zeros(1, 2, 6))
    with pytest.raises(ValueError, match="merge='concat'"):
        QHead(16, 8, merge="add", moved=16)


def test_moved_encoder_needs_the_concat_head():
    from mv_maniskill.agents.model import ModelConfig
    from mv_maniskill.cli.common import UsageError

    with pytest.raises(UsageError, match="needs --head-merge concat"):
        ModelConfig(encoder="state_mlp_moved", head_merge="add").validate()
    ModelConfig(encoder="state_mlp_moved", head_merge="concat").validate()


@pytest.mark.parametrize("task", ["MVInsertion-v1", "MVStackSmall-v1"])
def test_sorted_state_puts_the_block_the_demonstrator_picks_first_and_keeps_it_first_while_held(task):
    """state_mlp_sorted re-orders the interchangeable blocks: on real episodes of the demonstrator the
    first block is, at the start, the one its solution chose (the freest, first of equals), and on
    every step with that block lifted in the closed gripper it is still first; the target object
    keeps its place and nothing else of the state changes."""
    from mv_maniskill.agents.encoders import StateMLPSortedEncoder
    from mv_maniskill.envs import make_env
    from mv_maniskill.scripted.oracle import LIFT, OPEN, make_policy
    from mv_maniskill.tasks import block_half

    env = make_env(task, obs_mode="state")
    half = block_half(task)
    dim = env.observation_space.shape[-1]
    enc = StateMLPSortedEncoder(1, 64, 8, state_dim=dim, candidate_half=half)
    k = enc.num_objects
    firsts, held_steps = 0, 0
    for seed in range(6):
        policy = make_policy(task, "demo", seed=seed)
        obs, _ = env.reset(seed=seed)
        policy.reset(seed=seed)
        for step in range(80):  # both tasks end by their 60-step limit
            a = policy.act(env)
            state = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
            s = enc.sort(state)
            cand = state[0, 4 : 4 + 3 * (k - 1)].reshape(k - 1, 3)
            chosen = cand[int(policy.solution.chosen[0])]
            first = s[0, 4:7]
            if step == 0:
                firsts += 1
                assert torch.equal(first, chosen)
            lifted = chosen[2] > cand[:, 2].min() + 0.03
            if LIFT <= policy.phase[0] < OPEN and state[0, 0] > 0.5 and lifted:
                held_steps += 1
                assert torch.equal(first, chosen)
            # the same numbers, the candidates permuted, the target and the rest untouched
            assert torch.equal(s[0, :4], state[0, :4])
            assert torch.equal(s[0, 4 + 3 * (k - 1) : 4 + 3 * k], state[0, 4 + 3 * (k - 1) : 4 + 3 * k])
            assert torch.equal(s[0, -3:], state[0, -3:])
            assert torch.equal(s[0].sort().values, state[0].sort().values)
            # each block's offset from the tool moves with it
            t = s[0, 1:4]
            got = s[0, 4 + 3 * k : 4 + 3 * k + 3 * (k - 1)].reshape(k - 1, 3)
            torch.testing.assert_close(
                got, s[0, 4 : 4 + 3 * (k - 1)].reshape(k - 1, 3) - t, atol=1e-5, rtol=0
            )
            obs, _, te, tr, _ = env.step(a[0])
            if bool(te) or bool(tr):
                break
    env.close()
    assert firsts == 6 and held_steps >= 10


def test_sorted_encoder_needs_the_tasks_block_size_and_a_layout_with_objects():
    from mv_maniskill.agents.encoders import StateMLPMovedEncoder, StateMLPRelEncoder, StateMLPSortedEncoder

    with pytest.raises(ValueError, match="block half size"):
        build_qnetwork(ModelConfig(encoder="state_mlp_sorted", embed_dim=8), 1, 64, state_dim=28)
    with pytest.raises(ValueError, match="1 \\+ 3 \\+ 6K"):
        StateMLPSortedEncoder(1, 64, 8, state_dim=27, candidate_half=0.025)
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp_sorted", embed_dim=8), 1, 64, state_dim=28, candidate_half=0.025
    )
    assert q.encoder.mlp[0].in_features == 28
    # the relative features of the sorted state: the held block's offset from the fixture comes first
    rel = build_qnetwork(
        ModelConfig(encoder="state_mlp_rel_sorted", embed_dim=8), 1, 64, state_dim=28, candidate_half=0.025
    ).encoder
    x = torch.zeros(1, 28)
    x[0, 0] = 1.0  # closed, the tool at the origin
    x[0, 4:16] = torch.tensor([0.2, 0.0, 0.0, 0.1, 0.1, 0.0, 0.0, 0.01, 0.0, 0.3, 0.3, 0.0])
    x[0, 16:28] = x[0, 4:16]  # offsets from the tool at the origin
    assert rel.order(x).tolist() == [[2, 0, 1]]  # block 2 is 1 cm from the tool: held
    want = StateMLPRelEncoder.features(rel, rel.sort(x))
    assert torch.equal(rel.features(x), want)
    assert not torch.equal(want, StateMLPRelEncoder.features(rel, x))
    # and the offsets after each move, for the head that reads them
    mv = build_qnetwork(
        ModelConfig(encoder="state_mlp_moved_sorted", embed_dim=8, head_merge="concat"),
        1,
        64,
        state_dim=28,
        candidate_half=0.025,
    ).encoder
    assert torch.equal(mv.moved(x), StateMLPMovedEncoder.moved(mv, mv.sort(x)))
    assert not torch.equal(mv.moved(x), StateMLPMovedEncoder.moved(mv, x))
