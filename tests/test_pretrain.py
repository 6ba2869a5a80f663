"""State-supervised encoder pretraining: pairing image and state episodes, the regression itself,
and mv-train's --pretrain-updates / --freeze-encoder end to end on the real simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mv_maniskill.agents import ModelConfig, build_qnetwork
from mv_maniskill.agents.encoders import make_encoder
from mv_maniskill.agents.pretrain import (
    KEYPOINT_SCALE,
    StatePretrainer,
    paired_keypoints,
    paired_states,
    state_positions,
)
from mv_maniskill.agents.run import read_checkpoint
from mv_maniskill.cli import collect
from mv_maniskill.cli.train import main as train_main
from mv_maniskill.data import EpisodeDir

pytestmark = pytest.mark.heavy  # training runs: not in the fast tier


def square_episodes(n: int, steps: int = 6, res: int = 16, seed: int = 0):
    """Episodes whose one view shows a white 3x3 square on black at a known pixel: state = (x, y) of
    its centre in metres-like units (pixel / 100), so the label is a function of the image alone."""
    rng = np.random.default_rng(seed)
    frames, states = [], []
    for _ in range(n):
        xy = rng.integers(2, res - 2, size=(steps, 2))
        img = np.zeros((steps, 1, res, res, 3), np.uint8)
        for t, (x, y) in enumerate(xy):
            img[t, 0, y - 1 : y + 2, x - 1 : x + 2] = 255
        frames.append(img)
        states.append(xy.astype(np.float32) / 100)
    return frames, states


def test_pretraining_regresses_a_position_that_the_images_show():
    torch.manual_seed(0)
    frames, states = square_episodes(60)
    enc = make_encoder("mv_towers", 1, 16, embed_dim=32, channels=16)
    pt = StatePretrainer(enc, frames, states, batch_size=32, lr=3e-3, augment_pad=0, seed=0, heldout=0.2)
    # the mean predictor's error on held-out frames: positions uniform on 2..13 px, i.e. 0.02..0.13
    floor = float(
        (pt.head.mean / 10 - pt.target[torch.from_numpy(pt.test_rows)] / 10).pow(2).sum(-1).mean().sqrt()
    )
    assert 0.035 < floor < 0.065  # sqrt(2 * var(U{2..13}) / 100^2) = sqrt(2 * 11.9) / 100 = 0.049
    before = pt.rmse(pt.test_rows)
    for _ in range(400):
        pt.step()
    res = pt.result()
    assert res.steps == 400
    assert res.heldout_rmse < 0.4 * floor  # within 2 px of a square it never saw at that place and time
    assert res.heldout_rmse < 0.5 * before


def test_rgbd_pretraining_reads_a_position_that_only_the_depth_image_shows():
    """sv_rgbd's state read-out: black RGB images, the square drawn in depth alone (near, 0.3 m, on a
    far 1 m background, in millimetres): the estimate can only come through the depth tower, and the
    RGB and depth of a frame are shifted together (else the label would not follow its image)."""
    torch.manual_seed(0)
    frames, states = square_episodes(60)
    depth = [np.where(f[..., :1] > 0, 300, 1000).astype(np.uint16) for f in frames]
    black = [np.zeros_like(f) for f in frames]
    qnet = build_qnetwork(
        ModelConfig(
            encoder="sv_rgbd", embed_dim=32, channels=16, state_readout=True, readout_head="view_mlp"
        ),
        1,
        16,
        state_dim=2,
    )
    enc = qnet.encoder
    pt = StatePretrainer(enc.image_encoder, black, states, batch_size=32, lr=3e-3, augment_pad=2, seed=0,
                         heldout=0.2, head=enc.readout, depth=depth)  # fmt: skip
    floor = float(
        (pt.head.mean / 10 - pt.target[torch.from_numpy(pt.test_rows)] / 10).pow(2).sum(-1).mean().sqrt()
    )
    for _ in range(400):
        pt.step()
    assert pt.result().heldout_rmse < 0.5 * floor
    # the trained read-out gives the same estimate through the Q-network's own path (images + depth)
    rows = torch.from_numpy(pt.test_rows[:8])
    est = qnet.estimate_frames(pt.images[rows], pt.depth[rows])
    err = pt.errors(pt.test_rows[:8]) * 10 + pt.target[rows]
    torch.testing.assert_close(est, err, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="one depth array per image episode"):
        StatePretrainer(enc.image_encoder, black, states, head=enc.readout, depth=depth[:-1])


def test_keypoint_supervision_finds_the_square_in_shifted_images():
    # the label moves with the random shift of its image: with the label left where it was, a tower
    # could not do better than the shift's spread (+-3 px, 2.0 px RMS per axis)
    torch.manual_seed(0)
    frames, states = square_episodes(60, res=24)
    # (x, y) of the square's centre pixel, as image coordinates (pixel i spans [i, i+1))
    kps = [(s[:, None, None, :] * 100 + 0.5) / 24 * KEYPOINT_SCALE for s in states]
    enc = make_encoder("mv_towers", 1, 24, embed_dim=32, channels=16)
    pt = StatePretrainer(
        enc, frames, states, batch_size=32, lr=3e-3, augment_pad=3, seed=0, heldout=0.2, keypoints=kps
    )
    before = float(pt.keypoint_errors(pt.test_rows).nanmedian())
    assert before > 3.0  # the mean predictor: uniform positions on 2..21 px in x and y
    for _ in range(500):
        pt.step()
    res = pt.result()
    assert res.heldout_keypoint_px is not None and res.heldout_keypoint_px < 1.5, res.heldout_keypoint_px


def test_state_positions_reads_the_task_layout():
    # Stacking I: gripper, tool, right block, left block, two offsets from the tool (16 numbers)
    st = np.arange(16, dtype=np.float32)[None]
    np.testing.assert_array_equal(state_positions(st)[0], np.arange(1, 10).reshape(3, 3))
    with pytest.raises(ValueError, match="not \\[gripper, P positions"):
        state_positions(np.zeros((1, 15), np.float32))
    # pretraining's errors count positions only: a wrong gripper bit and the offsets do not enter
    err = torch.zeros(2, 16)
    err[:, 0] = 1.0  # the gripper bit
    err[0, 1:4] = torch.tensor([0.03, 0.04, 0.0])  # the tool, 5 cm off in frame 0
    err[:, 10:] = 0.5  # offsets from the tool
    d = StatePretrainer.position_errors(err)
    torch.testing.assert_close(d, torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.0, 0.0]]))


def _write(folder, task, obs_mode, eps):
    d = EpisodeDir(folder, {"task": task, "obs_mode": obs_mode})
    for i, ep in enumerate(eps):
        d.write(i, ep)
    return d


def _episode(seed: int, steps: int, key: str, shape):
    return {
        key: np.zeros((steps + 1, *shape), np.uint8 if key == "rgb" else np.float32),
        "gripper": np.zeros((steps + 1, 1), np.float32),
        "action": np.full((steps, 6), seed / 10, np.float32),
        "reward": np.zeros(steps, np.float32),
        "terminated": np.zeros(steps, bool),
        "truncated": np.zeros(steps, bool),
        "success": np.array(False),
        "seed": np.array(seed),
    }


def test_pairing_refuses_episodes_that_are_not_the_same(tmp_path):
    rgb = _write(tmp_path / "rgb", "T", "rgb", [_episode(s, 3, "rgb", (1, 4, 4, 3)) for s in (5, 6)])
    good = _write(tmp_path / "s", "T", "state", [_episode(s, 3, "state", (4,)) for s in (5, 6)])
    assert [len(s) for s in paired_states(rgb, good)] == [4, 4]
    other_seed = _write(tmp_path / "s2", "T", "state", [_episode(s, 3, "state", (4,)) for s in (5, 7)])
    with pytest.raises(ValueError, match="episode 1 differs.*seed 6.*seed 7"):
        paired_states(rgb, other_seed)
    short = _write(tmp_path / "s3", "T", "state", [_episode(5, 3, "state", (4,))])
    with pytest.raises(ValueError, match="lacks episode 1"):
        paired_states(rgb, short)
    other_task = _write(tmp_path / "s4", "U", "state", [_episode(s, 3, "state", (4,)) for s in (5, 6)])
    with pytest.raises(ValueError, match="holds T but .* holds U"):
        paired_states(rgb, other_task)
    with pytest.raises(ValueError, match="not 'state'"):
        paired_states(rgb, rgb)


TASK = "MVStackLarge-v1"


@pytest.fixture(scope="module")
def paired_demos(tmp_path_factory):
    """Two scripted episodes of Stacking I recorded once with images (16x16) and once with state."""
    root = tmp_path_factory.mktemp("paired")
    common = ["--task", TASK, "--episodes", "2", "--seed", "3", "--policy", "demo", "--no-progress"]
    assert collect.main([*common, "--out", str(root / "rgb"), "--resolution", "16", "--no-depth"]) == 0
    assert collect.main([*common, "--out", str(root / "state"), "--state"]) == 0
    assert collect.main([*common, "--out", str(root / "rgbd"), "--resolution", "16"]) == 0  # with depth
    return root


def test_state_and_image_recordings_of_one_seed_are_the_same_episodes(paired_demos):
    states = paired_states(EpisodeDir(paired_demos / "rgb"), EpisodeDir(paired_demos / "state"))
    # pairing checked each episode's seed, length and every action: the scripted policy acts on the
    # simulator, so the observation mode does not change what it does
    assert len(states) == 2
    assert all(np.isfinite(s).all() and s.shape[1] == 16 for s in states)


def test_keypoint_labels_lie_on_the_blocks_in_every_view(paired_demos, tmp_path):
    # at 64 px a 5 cm block spans several pixels in every view (see test_framing): the labelled pixel
    # of each block at the first frame shows its colour (blue or orange), not the tan bins or the grey floor
    common = ["--task", TASK, "--episodes", "1", "--seed", "3", "--policy", "demo", "--no-progress"]
    assert collect.main([*common, "--out", str(tmp_path / "rgb"), "--no-depth"]) == 0
    rgb = EpisodeDir(tmp_path / "rgb")
    states = paired_states(rgb, EpisodeDir(paired_demos / "state"))[:1]
    (kp,) = paired_keypoints(rgb, states)
    img = rgb.read(0)["rgb"][0].astype(int)  # (V, 64, 64, 3)
    assert kp.shape == (len(states[0]), 3, 3, 2)
    # right block and left block (0 is the tool) in each view; in this episode the right camera sees
    # the left block's centre behind the left bin's front wall (its top edge shows above it)
    for v, block in ((0, 1), (0, 2), (1, 1), (1, 2), (2, 1)):
        x, y = (kp[0, v, block] / KEYPOINT_SCALE * 64).astype(int)
        r, g, b = img[v, y, x]
        blue, orange = b - r > 50, r - b > 110  # the bins: r - b about 60; the floor: grey
        assert blue or orange, (v, block, (r, g, b))
    x, y = (kp[0, 2, 2] / KEYPOINT_SCALE * 64).astype(int)
    assert not (img[2, y, x, 2] - img[2, y, x, 0] > 50)  # hidden: the wall's colour
    # labels for a subset of the cameras are those cameras' labels, in the order asked
    (sub,) = paired_keypoints(rgb, states, ["right", "shoulder"])
    np.testing.assert_array_equal(sub, kp[:, [2, 0]])
    # a state that is not what its seed's reset gives is refused
    moved = [states[0].copy()]
    moved[0][0, 4] += 0.05
    with pytest.raises(ValueError, match="another scene than the one recorded"):
        paired_keypoints(rgb, moved)


def small_run(paired_demos, tmp_path, name: str) -> list[str]:
    """mv-train arguments of a tiny Stacking I run on the paired demonstrations' images."""
    return [
        "--task", TASK, "--encoder", "mv_towers", "--resolution", "16", "--num-envs", "1",
        "--embed-dim", "16", "--channels", "8", "--eval-episodes", "1", "--no-progress",
        "--learner.batch-size", "8", "--learning-starts", "8", "--cem.num-samples", "8",
        "--cem.num-elites", "2", "--act-cem-samples", "8", "--no-tensorboard",
        "--demo-dir", str(paired_demos / "rgb"), "--output-dir", str(tmp_path), "--run-name", name,
        "--offline-updates", "5", "--total-env-steps", "1",
    ]  # fmt: skip


def test_mv_train_pretrains_then_freezes_the_encoder(paired_demos, tmp_path, capsys):
    args = small_run(paired_demos, tmp_path, "r")
    assert train_main(args + ["--freeze-encoder"]) == 2
    assert "freeze_encoder keeps a pretrained encoder fixed" in capsys.readouterr().err
    assert train_main(args + ["--pretrain-updates", "10"]) == 2
    assert "--pretrain-state-dir" in capsys.readouterr().err
    full = args + ["--pretrain-updates", "10", "--pretrain-state-dir", str(paired_demos / "state")]
    assert train_main([*full, "--encoder", "sv_rgbd"]) == 2
    assert "sv_rgbd reads depth, so its demonstrations need it too" in capsys.readouterr().err
    assert train_main(full + ["--freeze-encoder"]) == 0
    ck = read_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert ck["pretrained"] is True and ck["learner"]["updates"] >= 5
    q, t1 = ck["learner"]["q"], ck["learner"]["target1"]
    enc = [k for k in q if k.startswith("encoder.")]
    head = [k for k in q if k.startswith("heads.")]
    # the targets were synced to the pretrained encoder and it never moved; the head did learn
    assert enc and all(torch.equal(q[k], t1[k]) for k in enc)
    assert any(not torch.equal(q[k], t1[k]) for k in head)
    rows = (tmp_path / "r" / "metrics.csv").read_text().splitlines()
    assert any(",pretrain/heldout_rmse_m," in r for r in rows)


def test_state_readout_run_learns_on_a_frozen_estimate_and_evaluates(paired_demos, tmp_path, capsys):
    from mv_maniskill.cli.evaluate import main as eval_main

    args = small_run(paired_demos, tmp_path, "ro")
    assert train_main(args + ["--state-readout"]) == 2
    assert "state_readout reads a pretrained estimate" in capsys.readouterr().err
    full = args + ["--pretrain-updates", "10", "--pretrain-state-dir", str(paired_demos / "state")]
    assert train_main([*full, "--state-readout", "--encoder", "mv_qagg"]) == 2
    assert "its state read-out is --readout-head per_view" in capsys.readouterr().err
    assert train_main([*full, "--state-readout", "--readout-head", "per_view"]) == 2
    assert "(got --encoder mv_towers --readout-head per_view)" in capsys.readouterr().err
    assert train_main([*full, "--state-readout", "--pretrain-keypoints", "1.0", "--freeze-encoder"]) == 0
    # a run on a subset of the recorded views gets the keypoint labels of its own views only
    one = [*full, "--state-readout", "--pretrain-keypoints", "1.0", "--encoder", "sv_shoulder"]
    assert train_main([*one, "--views", "shoulder", "--run-name", "ro_one"]) == 0
    ck = read_checkpoint(tmp_path / "ro" / "checkpoint.pt")
    q, t1 = ck["learner"]["q"], ck["learner"]["target1"]
    # the read-out estimates the 16 numbers of Stacking I's state; towers and read-out stayed as
    # pretrained, the MLP above the estimate and the Q-head learned
    assert q["encoder.readout.linear.weight"].shape == (16, 16)
    fixed = [k for k in q if k.startswith(("encoder.image_encoder.", "encoder.readout."))]
    assert fixed and all(torch.equal(q[k], t1[k]) for k in fixed)
    assert any(not torch.equal(q[k], t1[k]) for k in q if k.startswith("encoder.mlp."))
    rows = (tmp_path / "ro" / "metrics.csv").read_text().splitlines()
    assert any(",pretrain/heldout_keypoint_px," in r for r in rows)
    # a second Q-learning run starts from that pretrained estimator without pretraining again
    reuse = [*args, "--state-readout", "--freeze-encoder", "--seed", "1"]
    assert train_main([*reuse, "--run-name", "bad", "--pretrained-from", str(tmp_path)]) == 2
    assert "holds no checkpoint.pt" in capsys.readouterr().err
    assert train_main([*full, "--state-readout", "--pretrained-from", str(tmp_path / "ro")]) == 2
    assert "pass one of them" in capsys.readouterr().err
    assert (
        train_main(
            [*reuse, "--embed-dim", "8", "--run-name", "bad", "--pretrained-from", str(tmp_path / "ro")]
        )
        == 2
    )
    assert "has another encoder: embed_dim (16 there, 8 here)" in capsys.readouterr().err
    assert train_main([*reuse, "--run-name", "ro2", "--pretrained-from", str(tmp_path / "ro")]) == 0
    q2 = read_checkpoint(tmp_path / "ro2" / "checkpoint.pt")["learner"]["q"]
    assert all(torch.equal(q2[k], q[k]) for k in fixed)
    assert any(not torch.equal(q2[k], q[k]) for k in q if k.startswith("heads."))  # its own Q-learning
    # the same from cached estimates: the towers run once per stored frame, not in every update
    cache = [*reuse, "--cache-estimates", "--pretrained-from", str(tmp_path / "ro")]
    assert train_main([*cache, "--run-name", "bad", "--no-freeze-encoder"]) == 2
    assert "cache_estimates caches a frozen state read-out" in capsys.readouterr().err
    assert train_main([*cache, "--run-name", "ro_cached"]) == 0
    rows = (tmp_path / "ro_cached" / "metrics.csv").read_text().splitlines()
    assert any(",time/cache_estimates_s," in r for r in rows)
    q3 = read_checkpoint(tmp_path / "ro_cached" / "checkpoint.pt")["learner"]["q"]
    assert all(torch.equal(q3[k], q[k]) for k in fixed)
    # the per-view MLP read-out trains in pretraining and loads back with its run
    assert train_main([*full, "--state-readout", "--readout-head", "view_mlp", "--run-name", "ro_mlp"]) == 0
    from mv_maniskill.agents.run import load_run

    cfg_mlp, qnet_mlp, _, _ = load_run(tmp_path / "ro_mlp")
    assert cfg_mlp.readout_head == "view_mlp" and qnet_mlp.encoder.readout.per_view
    assert qnet_mlp.encoder.readout.net[0].weight.shape == (512, 3 * (16 + 1))
    assert train_main([*reuse, "--run-name", "bad", "--pretrained-from", str(tmp_path / "ro_mlp")]) == 2
    assert "readout_head ('view_mlp' there, 'linear' here)" in capsys.readouterr().err
    # Q-aggregate: one read-out, one state MLP and one Q-head per view; pretrained, then Q-learned on
    # the cached per-view estimates (16 numbers per view), evaluated on a single view
    qagg = [
        *full,
        "--state-readout",
        "--encoder",
        "mv_qagg",
        "--readout-head",
        "per_view",
        "--freeze-encoder",
    ]
    assert train_main([*qagg, "--cache-estimates", "--run-name", "ro_qagg"]) == 0
    cfg_q, qnet_q, _, _ = load_run(tmp_path / "ro_qagg")
    enc_q = qnet_q.encoder
    assert len(enc_q.readout.nets) == len(enc_q.mlp) == len(qnet_q.heads) == 3 and enc_q.estimate_size == 48
    rows = (tmp_path / "ro_qagg" / "metrics.csv").read_text().splitlines()
    assert any(",time/cache_estimates_s," in r for r in rows)
    assert eval_main(["--run", str(tmp_path / "ro_qagg"), "--episodes", "1", "--num-envs", "1",
                      "--subsets", "left", "--out", str(tmp_path / "eval_qagg"), "--no-progress"]) == 0  # fmt: skip
    # sv_rgbd: its towers read RGB and depth, pretrained on both, cached, evaluated on its one view
    rgbd = [a if a != str(paired_demos / "rgb") else str(paired_demos / "rgbd") for a in full]
    rgbd += [
        "--state-readout",
        "--encoder",
        "sv_rgbd",
        "--readout-head",
        "view_mlp",
        "--pretrain-keypoints",
        "1.0",
    ]
    assert train_main([*rgbd, "--freeze-encoder", "--cache-estimates", "--run-name", "ro_rgbd"]) == 0
    cfg_d, qnet_d, _, _ = load_run(tmp_path / "ro_rgbd")
    assert cfg_d.views == ("shoulder",) and qnet_d.uses_depth and qnet_d.encoder.readout.per_view
    rows = (tmp_path / "ro_rgbd" / "metrics.csv").read_text().splitlines()
    assert any(",time/cache_estimates_s," in r for r in rows) and any(
        ",pretrain/heldout_keypoint_px," in r for r in rows
    )
    assert eval_main(["--run", str(tmp_path / "ro_rgbd"), "--episodes", "1", "--num-envs", "1",
                      "--out", str(tmp_path / "eval_rgbd"), "--no-progress"]) == 0  # fmt: skip
    capsys.readouterr()
    out = tmp_path / "eval"
    assert eval_main(["--run", str(tmp_path / "ro"), "--episodes", "1", "--num-envs", "1",
                      "--subsets", "shoulder", "--out", str(out), "--no-progress"]) == 0  # fmt: skip
    assert (out / "eval_subsets.csv").exists()


def test_a_killed_pretraining_resumes_at_its_checkpoint_as_if_never_stopped(
    paired_demos, tmp_path, monkeypatch, capsys
):
    """``mv_dropout`` with keypoints and the state read-out, 12 pretraining steps checkpointed every 4:
    a run killed in its 10th step resumes at step 8 and ends with the weights, to the bit, of a run
    that never stopped (the batches, the random view subsets and the cosine schedule go on where they
    were), its metrics holding each report once."""
    args = small_run(paired_demos, tmp_path, "whole")
    args = [a if a != "mv_towers" else "mv_dropout" for a in args]
    args += ["--pretrain-updates", "12", "--pretrain-report-interval", "4", "--pretrain-keypoints", "1.0"]
    args += ["--pretrain-state-dir", str(paired_demos / "state"), "--state-readout", "--freeze-encoder"]
    assert train_main(args) == 0
    whole = read_checkpoint(tmp_path / "whole" / "checkpoint.pt")

    step = StatePretrainer.step

    def killed_at_ten(self):
        if self.steps == 9:
            raise KeyboardInterrupt  # as the session's end would stop it
        return step(self)

    monkeypatch.setattr(StatePretrainer, "step", killed_at_ten)
    killed = [*args, "--run-name", "killed"]
    capsys.readouterr()
    assert train_main(killed) == 130  # mv-train's exit status when interrupted
    # the one line it leaves says where to resume from
    assert f"--resume {tmp_path / 'killed'}" in capsys.readouterr().err.splitlines()[-1]
    ck = read_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert ck["pretrained"] is False and ck["pretrain"]["steps"] == 8 and ck["learner"]["updates"] == 0
    monkeypatch.setattr(StatePretrainer, "step", step)
    assert train_main([*killed, "--resume", str(tmp_path / "killed")]) == 0
    resumed = read_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert resumed["pretrained"] is True and resumed["pretrain"] is None
    for net in ("q", "target1", "target2"):
        mine, ref = resumed["learner"][net], whole["learner"][net]
        assert set(mine) == set(ref) and all(torch.equal(mine[k], ref[k]) for k in ref), net
    rows = (tmp_path / "killed" / "metrics.csv").read_text().splitlines()
    steps = [float(r.split(",")[3]) for r in rows if ",pretrain/steps," in r]
    assert steps == [4, 8, 12]
    # another pretraining cannot take over the saved one
    assert train_main([*killed, "--pretrain-updates", "16", "--resume", str(tmp_path / "killed")]) == 2

    # with a wall-clock cadence it also saves between reports: killed in its 10th step it resumes at
    # step 9, not 8, with the same end and each report once (0 s apart: a save after every step)
    monkeypatch.setattr(StatePretrainer, "step", killed_at_ten)
    timed = [*args, "--run-name", "timed", "--pretrain-checkpoint-seconds", "1e-9"]
    assert train_main(timed) == 130
    assert read_checkpoint(tmp_path / "timed" / "checkpoint.pt")["pretrain"]["steps"] == 9
    monkeypatch.setattr(StatePretrainer, "step", step)
    assert (
        train_main([*timed, "--pretrain-checkpoint-seconds", "600", "--resume", str(tmp_path / "timed")]) == 0
    )
    resumed = read_checkpoint(tmp_path / "timed" / "checkpoint.pt")
    for net in ("q", "target1", "target2"):
        mine, ref = resumed["learner"][net], whole["learner"][net]
        assert all(torch.equal(mine[k], ref[k]) for k in ref), net
    rows = (tmp_path / "timed" / "metrics.csv").read_text().splitlines()
    assert [float(r.split(",")[3]) for r in rows if ",pretrain/steps," in r] == [4, 8, 12]
    capsys.readouterr()
    assert train_main([*args, "--run-name", "bad", "--pretrain-checkpoint-seconds", "nan"]) == 2
    assert "pretrain_checkpoint_seconds must be finite and at least 0" in capsys.readouterr().err
