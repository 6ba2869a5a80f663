"""The sample-efficiency recipes, worked by hand: n-step returns and the Monte-Carlo bound on a
3-step episode, recomputed rewards, the demonstration share of a batch, random-shift augmentation,
the conservative term, and LayerNorm."""

import numpy as np
import pytest
import torch

from mv_maniskill.agents import ModelConfig, build_qnetwork
from mv_maniskill.agents.augment import random_shift, shift_with_offsets
from mv_maniskill.agents.learner import Learner, LearnerConfig
from mv_maniskill.agents.replay import EpisodeReplay
from mv_maniskill.agents.targets import nstep_returns, returns_to_go, td_targets
from mv_maniskill.data import EpisodeDir

CAMS = ["shoulder", "left", "right"]


def episode(t: int, tag: int, success: bool, truncated: bool = False, res: int = 4):
    """Frame k has every pixel = tag * 10 + k (to identify the sampled step); stored rewards are junk."""
    frames = np.arange(t + 1, dtype=np.uint8) + tag * 10
    end = np.zeros(t, bool)
    end[-1] = True
    return {
        "rgb": np.broadcast_to(frames[:, None, None, None, None], (t + 1, 3, res, res, 3)).copy(),
        "gripper": np.zeros((t + 1, 1), np.float32),
        "action": np.zeros((t, 6), np.float32),
        "reward": np.full(t, -0.05, np.float32),  # collected under another penalty
        "terminated": end & (not truncated),
        "truncated": end & truncated,
        "success": np.array(success),
        "seed": np.array(tag),
    }


def test_three_step_episode_by_hand():
    # penalty 0.1, success at the end: r = (-0.1, -0.1, 0.9); gamma 0.9
    # returns to go: G2 = 0.9, G1 = -0.1 + 0.9 * 0.9 = 0.71, G0 = -0.1 + 0.9 * 0.71 = 0.539
    r = np.array([-0.1, -0.1, 0.9], np.float32)
    np.testing.assert_allclose(returns_to_go(r, 0.9), [0.539, 0.71, 0.9], rtol=1e-6)
    # 2-step, terminated at the end:
    #   t=0: R = -0.1 + 0.9 * -0.1 = -0.19, bootstrap from s2 with 0.9^2 = 0.81
    #   t=1: R = -0.1 + 0.9 * 0.9 = 0.71, the episode ends by terminate: no bootstrap (s3)
    #   t=2: R = 0.9, no bootstrap (s3)
    R, d, nxt = nstep_returns(r, np.array([False, False, True]), 0.9, 2)
    np.testing.assert_allclose(R, [-0.19, 0.71, 0.9], rtol=1e-6)
    np.testing.assert_allclose(d, [0.81, 0.0, 0.0])
    np.testing.assert_array_equal(nxt, [2, 3, 3])
    # the same episode cut by the time limit bootstraps from its final observation: d = 0.81, 0.81, 0.9
    _, d, nxt = nstep_returns(r, np.array([False, False, False]), 0.9, 2)
    np.testing.assert_allclose(d, [0.81, 0.81, 0.9], rtol=1e-6)
    np.testing.assert_array_equal(nxt, [2, 3, 3])
    # targets at t=0 with Q1' = 0.5, Q2' = 0.3: TD = -0.19 + 0.81 * 0.3 = 0.053; the MC bound lifts it
    # to G0 = 0.539 (what the episode really earned)
    td = td_targets(torch.tensor([-0.19]), torch.tensor([0.81]), torch.tensor([0.5]), torch.tensor([0.3]))
    torch.testing.assert_close(td, torch.tensor([0.053]))
    assert torch.maximum(td, torch.tensor([0.539])).item() == pytest.approx(0.539)


def test_replay_recomputes_rewards_and_serves_nstep_and_mc(tmp_path):
    replay = EpisodeReplay(4, (3, 4, 4), 10, seed=0, gamma=0.9, n_step=2, step_penalty=0.1)
    replay.add(episode(3, tag=1, success=True))
    b = replay.sample(500)
    t = b["obs"]["rgb"][:, 0, 0, 0, 0].astype(int) - 10
    nxt = b["next_obs"]["rgb"][:, 0, 0, 0, 0].astype(int) - 10
    expect_r = np.array([-0.19, 0.71, 0.9])
    np.testing.assert_allclose(b["reward"], expect_r[t], rtol=1e-6)
    np.testing.assert_allclose(b["discount"], np.array([0.81, 0.0, 0.0])[t], atol=1e-7)
    np.testing.assert_allclose(b["mc_return"], np.array([0.539, 0.71, 0.9])[t], rtol=1e-6)
    np.testing.assert_array_equal(nxt, np.array([2, 3, 3])[t])
    assert set(t.tolist()) == {0, 1, 2}
    # cut by the time limit: the limit is part of the task (success is judged and paid there), so
    # by default the last step does not bootstrap (d = 0.81, 0, 0 as if terminated); with
    # bootstrap_truncation it bootstraps from the final observation (d = 0.81, 0.81, 0.9)
    for boot, expect_d in ((False, [0.81, 0.0, 0.0]), (True, [0.81, 0.81, 0.9])):
        replay = EpisodeReplay(
            4, (3, 4, 4), 10, 0, gamma=0.9, n_step=2, step_penalty=0.1, bootstrap_truncation=boot
        )
        replay.add(episode(3, tag=1, success=True, truncated=True))
        b = replay.sample(300)
        t = b["obs"]["rgb"][:, 0, 0, 0, 0].astype(int) - 10
        np.testing.assert_allclose(b["discount"], np.array(expect_d)[t], rtol=1e-6, atol=1e-7)
    # a failed episode earns only penalties: G = -0.1, -0.19, -0.271 (step 2, 1, 0)
    replay = EpisodeReplay(4, (3, 4, 4), 10, seed=0, gamma=0.9, n_step=1, step_penalty=0.1)
    replay.add(episode(3, tag=2, success=False))
    b = replay.sample(200)
    t = b["obs"]["rgb"][:, 0, 0, 0, 0].astype(int) - 20
    np.testing.assert_allclose(b["mc_return"], np.array([-0.271, -0.19, -0.1])[t], rtol=1e-5)
    np.testing.assert_allclose(b["reward"], -0.1)


def test_demo_share_is_exact(tmp_path):
    demos = EpisodeDir(tmp_path / "demos", {"cameras": CAMS})
    for i in range(3):
        demos.write(i, episode(4, tag=i, success=True))
    replay = EpisodeReplay(10, (3, 4, 4), 10, seed=0, demo_fraction=0.25)
    replay.add_demos(demos, CAMS)
    # no online episode yet: the whole batch comes from the demonstrations
    assert replay.split(64) == (64, 0)
    for tag in range(5, 20):  # 15 online episodes: 60 online against 12 demo transitions
        replay.add(episode(4, tag=tag, success=False))
    for _ in range(5):
        b = replay.sample(64)
        tags = b["obs"]["rgb"][:, 0, 0, 0, 0].astype(int) // 10
        assert (tags < 3).sum() == 16 and b["is_demo"].sum() == 16
        np.testing.assert_array_equal(tags < 3, b["is_demo"])


def test_random_shift_identity_shapes_and_offsets():
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (5, 3, 8, 8, 3), dtype=torch.uint8)
    depth = torch.randint(0, 3000, (5, 3, 8, 8, 1)).to(torch.uint16)
    same = random_shift([rgb, depth], 0, g)
    assert same[0] is rgb and same[1] is depth
    out_rgb, out_depth = random_shift([rgb, depth], 2, g)
    assert out_rgb.shape == rgb.shape and out_rgb.dtype == torch.uint8
    assert out_depth.shape == depth.shape and out_depth.dtype == torch.uint16
    # every (sample, view) image is its input shifted by one (dy, dx) in [-2, 2]^2 with edges repeated,
    # and rgb and depth of a view share it
    for b in range(5):
        for v in range(3):
            found = []
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    ys = (torch.arange(8) + dy).clamp(0, 7)
                    xs = (torch.arange(8) + dx).clamp(0, 7)
                    ok_rgb = torch.equal(out_rgb[b, v], rgb[b, v][ys][:, xs])
                    ok_depth = torch.equal(out_depth[b, v], depth[b, v][ys][:, xs])
                    if ok_rgb and ok_depth:
                        found.append((dy, dx))
            assert found, f"sample {b} view {v} is no shift of its input"


def test_shift_offsets_say_where_a_pixel_went():
    # one hot pixel per (sample, view) at a known place, away from the edges; the returned offset
    # must say where it went: (x, y) -> (x - offset[1], y - offset[0])
    g = torch.Generator().manual_seed(1)
    img = torch.zeros(6, 3, 12, 12, 1, dtype=torch.uint8)
    where = torch.randint(4, 8, (6, 3, 2), generator=g)  # (x, y) in 4..7
    for b in range(6):
        for v in range(3):
            img[b, v, where[b, v, 1], where[b, v, 0]] = 255
    (out,), off = shift_with_offsets([img], 3, g)
    assert off.shape == (2, 6, 3) and int(off.abs().max()) <= 3
    for b in range(6):
        for v in range(3):
            y, x = (out[b, v, ..., 0] == 255).nonzero()[0].tolist()
            assert (x, y) == (int(where[b, v, 0] - off[1, b, v]), int(where[b, v, 1] - off[0, b, v]))
    assert shift_with_offsets([img], 0, g) == ([img], None)


def test_conservative_term_pushes_random_actions_down_and_layer_norm_is_there():
    torch.manual_seed(0)
    model = ModelConfig(encoder="state_mlp", embed_dim=16, layer_norm=True, action_features="raw")
    q = build_qnetwork(model, 3, 8, state_dim=4)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in q.modules())
    cfg = LearnerConfig(
        batch_size=32, conservative_weight=1.0, mc_bound=False, conservative_policy=False, cql_weight=0.0
    )
    learner = Learner(q, cfg)
    rng = np.random.default_rng(0)
    state = rng.normal(size=(32, 4)).astype(np.float32)
    batch = {
        "obs": {"state": state, "gripper": np.zeros((32, 1), np.float32)},
        "next_obs": {"state": state, "gripper": np.zeros((32, 1), np.float32)},
        "action": np.zeros((32, 6), np.float32),
        "reward": np.ones(32, np.float32),  # the data's action earns 1 and ends the episode
        "discount": np.zeros(32, np.float32),
    }
    first = learner.update(batch)
    for _ in range(150):
        last = learner.update(batch)
    # the data action is pulled to its target 1, random actions toward 0
    assert last["q/mean"] > 0.85 and last["q/random_action_mean"] < 0.2
    assert last["q/random_action_mean"] < first["q/random_action_mean"]
    # the share of random actions that terminate is conservative_terminate_prob (0.1 by default)
    seen = []
    score = learner.q.score
    learner.q.score = lambda st, a: seen.append(a) or score(st, a)
    for p in (0.0, 1.0, 0.1):
        learner.config.conservative_terminate_prob = p
        seen.clear()
        for _ in range(20 if p == 0.1 else 1):
            learner.update(batch)
        rand = torch.cat([a[:, 1:] for a in seen if a.shape[1] == 1 + cfg.conservative_samples])
        share = float(rand[..., 5].mean())
        assert share == p if p != 0.1 else abs(share - 0.1) < 0.03
        assert rand[..., 3:5].std() > 0


def test_bf16_and_float32_learners_agree_on_a_fixed_batch():
    from mv_maniskill.agents.networks import bf16_supported

    if not bf16_supported(torch.device("cpu")):
        pytest.skip("this CPU has no native bfloat16 (AMX / AVX-512-BF16); the learner falls back to float32")
    rng = np.random.default_rng(0)

    def obs():
        return {
            "rgb": rng.integers(0, 256, (16, 3, 16, 16, 3), dtype=np.uint8),
            "gripper": rng.integers(0, 2, (16, 1)).astype(np.float32),
        }

    batch = {
        "obs": obs(),
        "next_obs": obs(),
        "action": rng.uniform(0, 1, (16, 6)).astype(np.float32),
        "reward": np.full(16, -0.005, np.float32),
        "discount": np.full(16, 0.98, np.float32),
        "mc_return": rng.uniform(0, 0.5, 16).astype(np.float32),
    }
    out = {}
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        q = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8, layer_norm=True), 3, 16)
        learner = Learner(q, LearnerConfig(precision=precision, augment_pad=0), seed=0)
        assert learner.precision == precision
        # the convs of the online and the target networks really run in the learner's precision
        seen: set[torch.dtype] = set()
        for net in (learner.q, learner.target1, learner.target2):
            conv = next(m for m in net.modules() if isinstance(m, torch.nn.Conv2d))
            conv.register_forward_hook(lambda mod, inp, outp, seen=seen: seen.add(outp.dtype))
        m = learner.update(batch)
        assert seen == {torch.bfloat16 if precision == "bfloat16" else torch.float32}
        out[precision] = (
            m,
            learner.q_values(
                {k: torch.as_tensor(v) for k, v in batch["obs"].items()}, torch.as_tensor(batch["action"])
            ),
        )
    (m32, q32), (m16, q16) = out["float32"], out["bfloat16"]
    # bfloat16 keeps 8 bits of mantissa: Q-values (probabilities) agree to 0.02, the TD loss to 2 %
    assert 0 < (q32 - q16).abs().max() < 0.02
    assert abs(m32["losses/td"] - m16["losses/td"]) < 0.02 * m32["losses/td"]


def test_concat_head_scores_every_action_and_bad_merge_is_refused():
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp", embed_dim=16, layer_norm=True, head_merge="concat"),
        3,
        8,
        state_dim=4,
    )
    st = q.encode({"state": torch.randn(5, 4), "gripper": torch.zeros(5, 1)})
    a = torch.rand(5, 7, 6)
    full = q.score(st, a)
    assert full.shape == (5, 7) and torch.isfinite(full).all()
    # each action is scored on its own: scoring them one at a time gives the same logits
    single = torch.cat([q.score(st, a[:, k : k + 1]) for k in range(7)], 1)
    torch.testing.assert_close(full, single)
    with pytest.raises(ValueError, match="valid merges are add, concat"):
        build_qnetwork(ModelConfig(encoder="state_mlp", head_merge="multiply"), 3, 8, state_dim=4)


def test_canonical_actions_give_equivalent_actions_one_value():
    from mv_maniskill.agents.networks import canonical_actions

    # rows: open+move, close+move, both bits (keep), no bits (keep), close+terminate with a displacement
    a = torch.tensor(
        [
            [0.2, -0.4, 0.6, 1, 0, 0],
            [0.2, -0.4, 0.6, 0, 1, 0],
            [0.2, -0.4, 0.6, 1, 1, 0],
            [0.2, -0.4, 0.6, 0, 0, 0],
            [0.9, 0.9, 0.9, 0, 1, 1],
        ]
    )
    closed = canonical_actions(a[None].expand(1, -1, -1), torch.ones(1, 1))[0]
    opened = canonical_actions(a[None], torch.zeros(1, 1))[0]
    move = [0.2, -0.4, 0.6]
    # [dx, dy, dz, 1 - closed after, closed after, terminate]
    torch.testing.assert_close(
        closed[:4], torch.tensor([move + [1, 0, 0], move + [0, 1, 0], move + [0, 1, 0], move + [0, 1, 0]])
    )
    torch.testing.assert_close(opened[2:4], torch.tensor([move + [1, 0, 0]] * 2))
    torch.testing.assert_close(closed[4], torch.tensor([0.0, 0, 0, 0, 1, 1]))
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp", embed_dim=16, head_merge="concat", action_features="canonical"),
        3,
        8,
        state_dim=4,
    )
    st = q.encode({"state": torch.randn(2, 4), "gripper": torch.tensor([[1.0], [0.0]])})
    s = q.score(st, a[None].expand(2, -1, -1))
    # keep == close when closed, keep == open when open; the terminate displacement does not count
    torch.testing.assert_close(s[0, 1:4], s[0, 1].expand(3))
    torch.testing.assert_close(s[1, [0, 2, 3]], s[1, 0].expand(3))
    other = a[4].clone()
    other[:3] = -0.5
    torch.testing.assert_close(q.score(st, other.expand(2, 1, 6))[:, 0], s[:, 4])
    with pytest.raises(ValueError, match="valid are canonical, raw"):
        build_qnetwork(ModelConfig(encoder="state_mlp", action_features="onehot"), 3, 8, state_dim=4)


def test_cql_gap_holds_the_maximisers_pick_to_the_data_value():
    """In every state the data tried two moves: dx = -0.5 earned 0.2, dx = 0 earned 0.6 (both end the
    episode). The value rises along dx, and a network extrapolates that rise to dx > 0, which no data
    covers: without a penalty CEM's pick scores above 0.6. CQL's gap term brings the pick's value down
    toward the data's, and leaves the data's own values in place."""
    rng = np.random.default_rng(0)
    state = np.repeat(rng.normal(size=(16, 4)).astype(np.float32), 2, 0)
    action = np.zeros((32, 6), np.float32)
    action[:, 4] = 1.0
    action[0::2, 0] = -0.5
    batch = {
        "obs": {"state": state, "gripper": np.zeros((32, 1), np.float32)},
        "next_obs": {"state": state, "gripper": np.zeros((32, 1), np.float32)},
        "action": action,
        "reward": np.where(action[:, 0] < 0, 0.2, 0.6).astype(np.float32),
        "discount": np.zeros(32, np.float32),
    }
    gaps = {}
    for w in (0.0, 0.1):
        torch.manual_seed(0)
        q = build_qnetwork(ModelConfig(encoder="state_mlp", embed_dim=16, layer_norm=True), 3, 8, state_dim=4)
        cfg = LearnerConfig(batch_size=32, conservative_weight=0.0, mc_bound=False, cql_weight=w)
        learner = Learner(q, cfg)
        for _ in range(300):
            m = learner.update(batch)
        assert ("losses/cql_gap" in m) == (w > 0)
        obs = learner.batch_to_tensors(batch)["obs"]
        with torch.no_grad():
            st = learner.q.encode(obs)
            _, picked = learner.cem.select(
                lambda a, q=learner.q, st=st: q.score(st, a), 32, torch.Generator().manual_seed(1)
            )
            data = torch.sigmoid(learner.q.score(st, torch.as_tensor(action)[:, None])[:, 0])
        gaps[w] = float(torch.sigmoid(picked).mean() - data[1::2].mean())
        # the data's own values are learned either way (at weight 1 both fell to 0.40: too strong)
        assert abs(float(data[0::2].mean()) - 0.2) < 0.05 and abs(float(data[1::2].mean()) - 0.6) < 0.05
    assert gaps[0.0] > 0.05, gaps  # the maximiser finds untried actions valued above the data's best
    assert gaps[0.1] < gaps[0.0] / 2, gaps
    with pytest.raises(ValueError, match="cql_weight"):
        LearnerConfig(cql_weight=-1.0)
