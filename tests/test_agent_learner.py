"""Learner: checkpoint round trips and deterministic resume on fixed replay contents."""

import copy
import io

import numpy as np
import pytest
import torch

from mv_maniskill.agents import (
    CEMSampler,
    EpisodeReplay,
    Learner,
    LearnerConfig,
    ModelConfig,
    build_qnetwork,
    set_deterministic,
)
from mv_maniskill.agents.cem import CEMConfig
from mv_maniskill.agents.collect import QPolicy
from mv_maniskill.agents.networks import QEnsemble, obs_to_tensors
from mv_maniskill.agents.run import plain_state
from mv_maniskill.agents.targets import compute_targets
from mv_maniskill.synthetic import record_demos

VIEWS = ("shoulder", "left", "right")


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: faster for these tiny networks on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make(seed: int, demos) -> tuple[Learner, EpisodeReplay]:
    set_deterministic(seed)
    q = build_qnetwork(ModelConfig(encoder="mv_dropout", embed_dim=16, channels=8), 3, 16)
    learner = Learner(q, LearnerConfig(batch_size=16, lag_every=25), CEMSampler(), seed=seed)
    replay = EpisodeReplay(10, (3, 16, 16), 6, seed=seed)
    replay.add_demos(demos, VIEWS)
    return learner, replay


def roundtrip(obj):
    """``obj`` through a file as a checkpoint holds it: plain data, loaded with weights_only=True."""
    buf = io.BytesIO()
    torch.save(plain_state(obj), buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_resume_gives_identical_weights(tmp_path):
    # 200 updates straight vs 100 + save + load into fresh objects + 100 (fewer than 2k to stay fast)
    demos = record_demos(tmp_path / "demos", 20, seed=0)
    a, ra = make(0, demos)
    for _ in range(200):
        a.update(ra.sample(16))
    b, rb = make(0, demos)
    for _ in range(100):
        b.update(rb.sample(16))
    saved = roundtrip({"learner": b.state_dict(), "replay": rb.state_dict()})
    torch.manual_seed(123)  # disturb the global RNG: the checkpoint must restore it
    c, rc = make(5, demos)
    c.load_state_dict(saved["learner"])
    rc.load_state_dict(saved["replay"])
    for _ in range(100):
        c.update(rc.sample(16))
    assert a.updates == c.updates == 200
    for name in ("q", "target1", "target2"):
        sa, sc = a.state_dict()[name], c.state_dict()[name]
        for k in sa:
            torch.testing.assert_close(sa[k], sc[k], rtol=0, atol=0, msg=f"{name}.{k}")


def test_save_load_same_q_values_and_cem_actions(tmp_path):
    demos = record_demos(tmp_path / "demos", 5, seed=1)
    a, replay = make(0, demos)
    for _ in range(5):
        a.update(replay.sample(16))
    b, _ = make(3, demos)
    b.load_state_dict(roundtrip(a.state_dict()))
    batch = replay.sample(8)
    obs = obs_to_tensors(batch["obs"])
    act = torch.as_tensor(batch["action"])
    torch.testing.assert_close(a.q_values(obs, act), b.q_values(obs, act), rtol=0, atol=0)
    pa = QPolicy(a.q, a.cem, torch.Generator().manual_seed(9))
    pb = QPolicy(b.q, b.cem, torch.Generator().manual_seed(9))
    xa, qa = pa.act(batch["obs"])
    xb, qb = pb.act(batch["obs"])
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(qa, qb)
    # and a view subset works on the loaded net without rebuilding
    pm = QPolicy(b.q, b.cem, torch.Generator().manual_seed(9), view_mask=[False, True, False])
    assert pm.act(batch["obs"])[0].shape == (8, 6)


def test_updates_reduce_loss_on_fixed_batch(tmp_path):
    demos = record_demos(tmp_path / "demos", 10, seed=2)
    learner, replay = make(0, demos)
    batch = replay.sample(16)
    first = learner.update(batch)["losses/td"]
    for _ in range(30):
        last = learner.update(batch)["losses/td"]
    assert last < first


def test_a_frozen_dropout_encoder_sees_every_view_in_updates(tmp_path):
    # mv_dropout draws a random view subset per sample in training mode; once frozen it is a fixed
    # function: the online network's update sees the same all-view embedding as the target networks
    demos = record_demos(tmp_path / "demos", 4, seed=5)
    learner, replay = make(0, demos)
    batch = replay.sample(16)
    seen: list[torch.Tensor] = []
    enc = learner.q.encoder
    enc.register_forward_hook(lambda m, args, out: seen.append(out[0].detach().clone()))
    obs = obs_to_tensors(batch["obs"], learner.device, False)
    learner.config.augment_pad = 0  # the same images in every update
    learner.update(batch)
    with torch.no_grad():
        enc.eval()
        full = enc(obs["rgb"], None)[0]
        enc.train()
        assert not torch.allclose(enc(obs["rgb"], None)[0], full, atol=1e-5)  # trained: views dropped
    learner.freeze([enc])
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    learner.update(batch)
    torch.testing.assert_close(seen[-1], full, rtol=0, atol=1e-5)
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items())
    assert learner.q.training is False and not any(p.requires_grad for p in enc.parameters())


def test_a_frozen_estimator_is_shared_with_the_targets_and_runs_once_per_batch(tmp_path):
    demos = record_demos(tmp_path / "demos", 4, seed=5)
    set_deterministic(0)
    q = build_qnetwork(
        ModelConfig(encoder="mv_towers", embed_dim=16, channels=8, state_readout=True), 3, 16, state_dim=5
    )
    learner = Learner(q, LearnerConfig(batch_size=8), CEMSampler(), seed=0)
    replay = EpisodeReplay(10, (3, 16, 16), 6, seed=0)
    replay.add_demos(demos, VIEWS)
    calls = []
    q.encoder.image_encoder.register_forward_hook(lambda *a: calls.append(1))
    learner.update(replay.sample(8))
    assert len(calls) == 1  # the online network; the targets hold their own copies
    learner.freeze([q.encoder.image_encoder, q.encoder.readout])
    assert (
        learner.target1.encoder.image_encoder
        is q.encoder.image_encoder
        is learner.target2.encoder.image_encoder
    )
    calls.clear()
    before = copy_state(learner)
    learner.update(replay.sample(8))
    # obs by the online network, next_obs once for both target networks
    assert len(calls) == 2
    after = copy_state(learner)
    fixed = [k for k in before["q"] if k.startswith(("encoder.image_encoder.", "encoder.readout."))]
    assert fixed and all(torch.equal(before["q"][k], after["q"][k]) for k in fixed)
    assert any(
        not torch.equal(before["t1"][k], after["t1"][k]) for k in before["t1"] if k.startswith("encoder.mlp.")
    )
    # a checkpoint round trip keeps the targets' fixed part equal to the online one's
    learner.load_state_dict(roundtrip(learner.state_dict()))
    assert all(torch.equal(learner.target2.state_dict()[k], learner.q.state_dict()[k]) for k in fixed)


def copy_state(learner):
    return {
        "q": {k: v.clone() for k, v in learner.q.state_dict().items()},
        "t1": {k: v.clone() for k, v in learner.target1.state_dict().items()},
    }


def test_cached_estimates_learn_as_the_towers_would(tmp_path):
    # Q-learning on the replay's cached estimates of a frozen read-out gives the weights that running
    # the towers at every update gives (no random shifts in either), without running the towers
    demos = record_demos(tmp_path / "demos", 6, seed=5)
    runs = {}
    for cached in (False, True):
        set_deterministic(0)
        q = build_qnetwork(
            ModelConfig(encoder="mv_towers", embed_dim=16, channels=8, state_readout=True), 3, 16, state_dim=5
        )
        learner = Learner(q, LearnerConfig(batch_size=8, augment_pad=0, lag_every=5), CEMSampler(), seed=0)
        replay = EpisodeReplay(10, (3, 16, 16), 6, seed=0)
        replay.add_demos(demos, VIEWS)
        with pytest.raises(ValueError, match="need a frozen state read-out"):
            learner.estimate_frames(replay.demos[0]["rgb"])
        learner.freeze([q.encoder.image_encoder, q.encoder.readout])
        if cached:
            frames = replay.demos[0]["rgb"]
            replay.cache_estimates(learner.estimate_frames)
            ep = replay.demos[0]
            assert "rgb" not in ep and ep["estimate"].shape == (len(frames), 5)
            with torch.no_grad():
                one = q.encoder.estimate(torch.as_tensor(frames[-1:]))
            np.testing.assert_allclose(ep["estimate"][-1], one[0].numpy(), atol=1e-5)
            calls = []
            q.encoder.image_encoder.register_forward_hook(lambda *a, calls=calls: calls.append(1))
        for _ in range(20):
            batch = replay.sample(8)
            assert ("estimate" in batch["obs"]) is cached and ("rgb" in batch["next_obs"]) is not cached
            learner.update(batch)
        if cached:
            assert not calls  # 20 updates and not one tower pass
        runs[cached] = copy_state(learner)
    for k in runs[False]["q"]:
        torch.testing.assert_close(runs[True]["q"][k], runs[False]["q"][k], rtol=0, atol=1e-5)
    # an online episode added later is cached as it enters
    replay.add(record_demos(tmp_path / "more", 1, seed=9).read(0))
    assert "estimate" in replay.online[0] and "rgb" not in replay.online[0]


def test_each_labelled_part_of_an_update_runs_once_and_the_head_width_is_the_setting():
    """The profile of ``scripts/bench/bench_agent.py --profile``: every part PROFILE_PARTS names is recorded
    once per update (the online encoding and the scoring share one label); and ``head_hidden`` sets
    the Q-head's width, the cost of every CEM sample, independently of the embedding's."""
    from torch.profiler import profile

    from mv_maniskill.agents.learner import PROFILE_PARTS, PROFILE_SCORE

    set_deterministic(0)
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp", embed_dim=32, head_merge="concat", layer_norm=True, head_hidden=24),
        3,
        64,
        state_dim=5,
    )
    head = q.heads[0].mlp
    assert head[0].in_features == 32 + 6 and head[0].out_features == 24 and head[-1].in_features == 24
    assert q.encoder.embed_dim == 32
    learner = Learner(q, LearnerConfig(batch_size=8, cql_weight=1.0), CEMSampler(), seed=0)
    rng = np.random.default_rng(0)

    def obs():
        return {"state": rng.normal(size=(8, 5)).astype(np.float32), "gripper": np.zeros((8, 1), np.float32)}

    batch = {
        "obs": obs(),
        "next_obs": obs(),
        "action": rng.uniform(0, 1, (8, 6)).astype(np.float32),
        "reward": np.zeros(8, np.float32),
        "discount": np.full(8, 0.98, np.float32),
    }
    with profile() as prof:
        learner.update(batch)
        learner.update(batch)
    counts = {e.key: e.count for e in prof.key_averages() if e.key in PROFILE_PARTS}
    assert counts == {k: (4 if k == PROFILE_SCORE else 2) for k in PROFILE_PARTS}


def test_an_update_of_a_moved_head_trains_the_weights_of_the_offsets_after_the_move():
    """state_mlp_moved: the TD targets, CQL's pick and the scored actions all carry the offsets after
    the move (a head without them refuses to score), and the update reaches their weights."""
    set_deterministic(0)
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp_moved", embed_dim=16, head_merge="concat"), 1, 64, state_dim=28
    )
    first = q.heads[0].mlp[0]
    assert first.in_features == 16 + 6 + 16 * 3 * 3  # 16 offsets, 3 coordinates, decimetres and 2 fine scales
    before = first.weight.detach().clone()
    learner = Learner(q, LearnerConfig(batch_size=8, cql_weight=1.0), CEMSampler(), seed=0)
    rng = np.random.default_rng(0)

    def obs():
        return {
            "state": rng.normal(0, 0.1, (8, 28)).astype(np.float32),
            "gripper": np.zeros((8, 1), np.float32),
        }

    batch = {
        "obs": obs(),
        "next_obs": obs(),
        "action": rng.uniform(0, 1, (8, 6)).astype(np.float32),
        "reward": np.ones(8, np.float32),
        "discount": np.full(8, 0.98, np.float32),
    }
    learner.update(batch)
    after = q.heads[0].mlp[0].weight.detach()
    assert float((after[:, 22:] - before[:, 22:]).abs().max()) > 0


def test_proposing_the_data_s_next_action_keeps_the_targets_at_or_above_its_value():
    """``propose_data``: the episode's action at each next state joins the targets' search, so the
    chosen action scores at least as high as it under the choosing network, and the update's targets
    are those of the search with it; CQL's pick is the same search's as without it (the proposals
    draw nothing); a batch without ``next_action`` is refused in one line."""
    from mv_maniskill.agents.targets import compute_targets

    set_deterministic(0)
    q = build_qnetwork(
        ModelConfig(encoder="state_mlp", embed_dim=16, head_merge="concat", layer_norm=True),
        1,
        64,
        state_dim=5,
    )
    cfg = LearnerConfig(batch_size=32, cql_weight=1.0, mc_bound=False, propose_data=True)
    learner = Learner(q, cfg, CEMSampler(CEMConfig(num_samples=2, num_elites=1, iterations=1)), seed=0)
    rng = np.random.default_rng(2)

    def obs():
        return {
            "state": rng.normal(size=(32, 5)).astype(np.float32),
            "gripper": np.zeros((32, 1), np.float32),
        }

    batch = {
        "obs": obs(),
        "next_obs": obs(),
        "action": rng.uniform(0, 1, (32, 6)).astype(np.float32),
        "next_action": np.concatenate([rng.uniform(-1, 1, (32, 3)), rng.integers(0, 2, (32, 3))], 1).astype(
            np.float32
        ),
        "reward": np.zeros(32, np.float32),
        "discount": np.full(32, 0.98, np.float32),
    }
    t = learner.batch_to_tensors(batch)
    runs = {}
    for propose in (False, True):
        generator = torch.Generator().set_state(learner.generator.get_state())
        runs[propose] = compute_targets(
            learner.target1,
            learner.target2,
            learner.cem,
            t["next_obs"],
            t["reward"],
            t["discount"],
            generator,
            proposals=t["next_action"][:, None] if propose else None,
        )
    with torch.no_grad():
        s1 = learner.target1.encode(t["next_obs"])
        chosen = learner.target1.score(s1, runs[True][1][:, None])[:, 0]
        data = learner.target1.score(s1, t["next_action"][:, None])[:, 0]
        plain = learner.target1.score(s1, runs[False][1][:, None])[:, 0]
    assert (chosen >= data - 1e-6).all()
    assert (plain < data - 1e-6).any()  # a 2-sample search alone misses what the data did
    plain_learner = copy.deepcopy(learner)
    plain_learner.config = LearnerConfig(batch_size=32, cql_weight=1.0, mc_bound=False)
    metrics = learner.update(batch)
    assert metrics["q/target_mean"] == pytest.approx(float(runs[True][0].mean()), abs=1e-7)
    plain = plain_learner.update(batch)
    assert plain["q/policy_action_mean"] == metrics["q/policy_action_mean"]
    assert plain["q/target_mean"] != metrics["q/target_mean"]
    del batch["next_action"]
    with pytest.raises(ValueError, match="propose_data needs the batch's next_action"):
        learner.update(batch)


def ensemble_learners(members: int, demos, seed: int = 0):
    """A learner of one ``mv_towers`` network and one of ``members`` copies of it trained as one
    ensemble, on the same replay (``mv_towers``: no random view draws, so the two see the same
    numbers; no gradient clipping: it clips the members' gradients together)."""
    set_deterministic(seed)
    net = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8), 3, 16)
    cfg = LearnerConfig(batch_size=16, lag_every=25, grad_clip=0.0)
    one = Learner(copy.deepcopy(net), cfg, CEMSampler(), seed=seed)
    ens = Learner(QEnsemble([copy.deepcopy(net) for _ in range(members)]), cfg, CEMSampler(), seed=seed)
    replay = EpisodeReplay(10, (3, 16, 16), 6, seed=seed)
    replay.add_demos(demos, VIEWS)
    return one, ens, replay


def test_an_ensemble_of_identical_critics_learns_as_its_one_network(tmp_path):
    # every member regresses the ensemble's targets on the same batch, by the gradient of its own
    # loss: with identical members the targets, CQL's pick and each member's update are the single
    # network's, so a member that were left out, or fed another target or a share of the gradient,
    # would differ
    demos = record_demos(tmp_path / "demos", 10, seed=5)
    one, ens, replay = ensemble_learners(2, demos)
    for _ in range(5):
        batch = replay.sample(16)
        m1, m2 = one.update(batch), ens.update(batch)
        assert m2["q/target_mean"] == pytest.approx(m1["q/target_mean"], abs=1e-5)
    want = one.q.state_dict()
    for member in ens.q.members:
        for k, v in member.state_dict().items():
            torch.testing.assert_close(v, want[k], rtol=1e-4, atol=1e-5, msg=k)


def test_every_critic_of_an_ensemble_learns_the_shared_target_and_they_stay_distinct(tmp_path):
    demos = record_demos(tmp_path / "demos", 10, seed=6)
    set_deterministic(0)
    q = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=16, channels=8, critics=3), 3, 16)
    assert isinstance(q, QEnsemble) and len(q.members) == 3
    before = [copy.deepcopy(m.state_dict()) for m in q.members]
    first_layer = next(k for k, v in before[0].items() if k.startswith("heads.0.") and v.dim() == 2)
    assert not torch.equal(before[0][first_layer], before[1][first_layer])  # each its own draw
    # the TD term alone, with targets that hold still (target networks that barely move, no shifts)
    cfg = LearnerConfig(
        batch_size=16, conservative_weight=0.0, cql_weight=0.0, mc_bound=False, tau=1e-6, augment_pad=0
    )
    learner = Learner(q, cfg, CEMSampler(), seed=0)
    replay = EpisodeReplay(10, (3, 16, 16), 6, seed=0)
    replay.add_demos(demos, VIEWS)
    batch = replay.sample(16)
    b = learner.batch_to_tensors(batch)
    target, _ = compute_targets(
        learner.target1, learner.target2, learner.cem, b["next_obs"], b["reward"], b["discount"],
        torch.Generator().manual_seed(0),
    )  # fmt: skip

    def member_errors() -> list[float]:
        with torch.no_grad():
            act = b["action"][:, None]
            return [
                float((torch.sigmoid(m.score(m.encode(b["obs"]), act)[:, 0]) - target).abs().mean())
                for m in q.members
            ]

    start = member_errors()
    for _ in range(120):
        learner.update(batch)
    end = member_errors()
    assert all(e < 0.5 * s for e, s in zip(end, start)), (
        start,
        end,
    )  # untrained, a member would keep its error
    for old, member in zip(before, q.members):
        assert not torch.equal(old[first_layer], member.state_dict()[first_layer])
    a, c = (m.state_dict()[first_layer] for m in q.members[:2])
    assert not torch.allclose(a, c, atol=1e-3)
