"""MVStackLarge-v1 and the shared scene: obs modes, cameras, noise, placement, success, interface."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from helpers import put

import mv_maniskill  # noqa: F401
from mv_maniskill import interface as itf
from mv_maniskill import scene as sc
from mv_maniskill.envs import make_env

TASK = "MVStackLarge-v1"
HALF = 0.025


@pytest.fixture(scope="module")
def state_env():
    env = gym.make(TASK, obs_mode="state")
    yield env
    env.close()


@pytest.fixture(scope="module")
def rgbd_env():
    env = itf.PaperObservationWrapper(gym.make(TASK, obs_mode="rgb+depth"))
    yield env
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "rgb", pytest.param("rgb+depth", marks=pytest.mark.heavy)])
def test_make_each_obs_mode(obs_mode):
    env = make_env(TASK, obs_mode=obs_mode)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(6, np.float32))
    assert env.observation_space.contains(obs)
    assert reward == pytest.approx(-itf.DEFAULT_STEP_PENALTY)
    assert not terminated and not truncated and "success" in info
    if obs_mode != "state":
        assert set(obs) == ({"rgb", "gripper", "depth"} if "depth" in obs_mode else {"rgb", "gripper"})
    env.close()


@pytest.mark.parametrize("resolution", [64, pytest.param(128, marks=pytest.mark.heavy)])
def test_cameras_render_the_scene(resolution):
    env = itf.PaperObservationWrapper(gym.make(TASK, obs_mode="rgb+depth", resolution=resolution))
    obs, _ = env.reset(seed=3)
    rgb, depth = obs["rgb"][0].numpy(), obs["depth"][0].numpy()
    assert rgb.shape == (3, resolution, resolution, 3) and rgb.dtype == np.uint8
    assert depth.shape == (3, resolution, resolution, 1) and depth.dtype == np.uint16
    for v in range(3):
        d = depth[v, ..., 0].astype(float)
        # the cameras are 0.9-1.5 m from the bins: depth in mm spans the scene, not a blank plane
        assert 300 < np.median(d) < 2500 and d.std() > 50
        assert rgb[v].std() > 10  # not a flat colour
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        assert np.abs(rgb[a].astype(int) - rgb[b].astype(int)).mean() > 10
    # the blocks (blue or orange) are visible in some view: pixels far from the grey/brown scene colours
    r, g, bl = (rgb[..., i].astype(int) for i in range(3))
    assert ((bl - r > 80) | (r - bl > 120)).sum() > 4
    env.close()


def _noise(env):
    u = env.unwrapped
    cam = (u.camera_params[0] - torch.tensor(sc.nominal_camera_params(u.cameras))).numpy()
    bins = {n: (u.bin_poses[n][0] - torch.tensor(sc.BIN_CENTERS[n])).numpy() for n in u.bins}
    return cam, bins


def test_camera_and_bin_noise_bounds_and_seeding(state_env):
    a = 0.01 * math.sqrt(3)  # uniform noise of std 0.01 has half-width 0.01 * sqrt(3)
    cams, bins = [], []
    for seed in range(200):
        state_env.reset(seed=seed)
        c, b = _noise(state_env)
        cams.append(c)
        bins.append(np.stack([b["left"], b["right"]]))
    cams, bins = np.array(cams), np.array(bins)
    assert np.abs(cams).max() <= a + 1e-6
    assert cams.std() == pytest.approx(0.01, rel=0.08)  # 200 x 27 draws
    assert np.abs(bins).max(axis=(0, 1)) == pytest.approx(sc.BIN_NOISE, rel=0.1)
    assert (np.abs(bins) <= np.array(sc.BIN_NOISE) + 1e-6).all()
    # same seed -> same poses; different seeds -> different poses
    state_env.reset(seed=7)
    c1, b1 = _noise(state_env)
    state_env.reset(seed=8)
    state_env.reset(seed=7)
    c2, b2 = _noise(state_env)
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(b1["left"], b2["left"])
    assert np.abs(cams[0] - cams[1]).min() > 0


def test_camera_pose_follows_the_noisy_look_at(rgbd_env):
    u = rgbd_env.unwrapped
    rgbd_env.reset(seed=11)
    params = u.get_sensor_params()
    for k, name in enumerate(u.cameras):
        eye, target, up = u.camera_params[0, k, :3], u.camera_params[0, k, 3:6], u.camera_params[0, k, 6:]
        cam2world = params[name]["cam2world_gl"][0]  # OpenGL: camera looks along -z
        np.testing.assert_allclose(cam2world[:3, 3].numpy(), eye.numpy(), atol=1e-5)
        fwd = (target - eye) / torch.linalg.norm(target - eye)
        np.testing.assert_allclose((-cam2world[:3, 2]).numpy(), fwd.numpy(), atol=1e-4)
        up_in_image = up - (up @ fwd) * fwd  # the up vector's part orthogonal to the view direction
        np.testing.assert_allclose(
            cam2world[:3, 1].numpy(), (up_in_image / torch.linalg.norm(up_in_image)).numpy(), atol=1e-4
        )


def test_camera_noise_zero_gives_nominal_and_is_an_option():
    env = gym.make(TASK, obs_mode="state", camera_noise=0.0)
    env.reset(seed=1)
    c, _ = _noise(env)
    assert np.abs(c).max() == 0
    env.close()


@pytest.mark.parametrize("resets", [50, pytest.param(500, marks=pytest.mark.slow)])
def test_placement_never_overlaps_walls(state_env, resets):
    u = state_env.unwrapped
    for seed in range(resets):
        state_env.reset(seed=seed)
        for blk, name in ((u.right_block, "right"), (u.left_block, "left")):
            d = (blk.pose.p[0] - u.bin_poses[name][0]).numpy()
            assert np.abs(d[:2]).max() <= sc.BIN_INNER / 2 - HALF - sc.WALL_MARGIN + 1e-6
            assert d[2] == pytest.approx(HALF, abs=1e-4)


def test_place_in_bin_raises_when_it_cannot():
    xy = torch.zeros(4, 2)
    out = sc.place_in_bin(xy, [0.02] * 5, margin=0.01)
    gaps = (out[:, :, None] - out[:, None, :]).abs().amax(-1) + torch.eye(5) * 1
    assert (gaps >= 0.04 + 0.01 - 1e-6).all()
    with pytest.raises(sc.PlacementError, match="could not place"):
        sc.place_in_bin(xy, [0.025] * 30)
    with pytest.raises(sc.PlacementError, match="does not fit"):
        sc.place_in_bin(xy, [0.2])


def _place(env, left_xyz, right_xyz):
    u = env.unwrapped
    put(u.left_block, left_xyz)
    put(u.right_block, right_xyz)


@pytest.mark.parametrize(
    "case, expect",
    [
        ("stacked_left", True),
        ("side_by_side_left", False),
        ("stacked_right", False),
        ("top_offset_too_far", False),
    ],
)
def test_success_on_hand_placed_states(state_env, case, expect):
    state_env.reset(seed=5)
    u = state_env.unwrapped
    lf = u.bin_poses["left"][0].numpy()
    rt = u.bin_poses["right"][0].numpy()
    base_l = lf + [0, 0, HALF]
    base_r = rt + [0, 0, HALF]
    if case == "stacked_left":
        _place(state_env, base_l, base_l + [0.005, -0.004, 2 * HALF])
    elif case == "side_by_side_left":
        _place(state_env, base_l, base_l + [0, 2 * HALF + 0.01, 0])
    elif case == "stacked_right":
        _place(state_env, base_r, base_r + [0, 0, 2 * HALF])
    else:  # upper block overhangs by more than half: it topples off
        _place(state_env, base_l, base_l + [0, 0.03, 2 * HALF])
    for _ in range(5):  # let physics settle; the gripper stays open above the bins
        _, _, _, _, info = state_env.step(torch.zeros(6))
    assert bool(info["success"]) is expect


def test_reward_and_termination():
    env = make_env(TASK, obs_mode="state")
    env.reset(seed=2)
    a = np.zeros(6, np.float32)
    for _ in range(49):
        _, r, te, tr, _ = env.step(a)
        assert r == pytest.approx(-itf.DEFAULT_STEP_PENALTY) and not te and not tr
    _, r, te, tr, info = env.step(a)
    assert tr and not te and not info["success"] and r == pytest.approx(-itf.DEFAULT_STEP_PENALTY)
    env.reset(seed=2)
    a[itf.TERMINATE] = 1.0
    _, r, te, tr, info = env.step(a)
    assert te and r == pytest.approx(-itf.DEFAULT_STEP_PENALTY)
    # a solved state: terminate pays 1 - penalty
    env.reset(seed=2)
    u = env.unwrapped
    base_l = u.bin_poses["left"][0].numpy() + [0, 0, HALF]
    _place(env, base_l, base_l + [0, 0, 2 * HALF])
    for _ in range(3):
        env.step(np.zeros(6, np.float32))
    _, r, te, tr, info = env.step(a)
    assert te and info["success"] and r == pytest.approx(1 - itf.DEFAULT_STEP_PENALTY)
    env.close()


@pytest.mark.parametrize("limit", [None, 12])
def test_success_at_the_time_limit_pays_the_reward(limit):
    kw = {} if limit is None else dict(max_episode_steps=limit)
    env = make_env(TASK, obs_mode="state", **kw)
    env.reset(seed=2)
    u = env.unwrapped
    base_l = u.bin_poses["left"][0].numpy() + [0, 0, HALF]
    _place(env, base_l, base_l + [0, 0, 2 * HALF])
    steps = limit or 50
    for t in range(steps):
        _, r, te, tr, info = env.step(np.zeros(6, np.float32))
        assert info["success"] and not te
        assert tr == (t == steps - 1)
        assert r == pytest.approx((1.0 if tr else 0.0) - itf.DEFAULT_STEP_PENALTY)
    env.close()


def test_nan_action_is_rejected(state_env):
    state_env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        state_env.step(torch.tensor([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="6 entries"):
        state_env.step(torch.zeros(4))


def test_observation_is_images_and_gripper_bit_only(rgbd_env):
    obs, _ = rgbd_env.reset(seed=0)
    assert set(obs) == {"rgb", "depth", "gripper"}
    assert obs["gripper"].item() == 0.0
    close = torch.zeros(6)
    close[itf.CLOSE] = 1
    obs, *_ = rgbd_env.step(close)
    assert obs["gripper"].item() == 1.0
    obs, *_ = rgbd_env.step(torch.zeros(6))  # neither command: stays closed
    assert obs["gripper"].item() == 1.0
    both = torch.zeros(6)
    both[itf.OPEN] = both[itf.CLOSE] = 1  # both: unchanged
    obs, *_ = rgbd_env.step(both)
    assert obs["gripper"].item() == 1.0
    opn = torch.zeros(6)
    opn[itf.OPEN] = 1
    obs, *_ = rgbd_env.step(opn)
    assert obs["gripper"].item() == 0.0


def test_same_seed_same_images_different_seed_different():
    env = make_env(TASK, obs_mode="rgb")
    o1, _ = env.reset(seed=21)
    o2, _ = env.reset(seed=22)
    o3, _ = env.reset(seed=21)
    np.testing.assert_array_equal(o1["rgb"], o3["rgb"])
    assert np.abs(o1["rgb"].astype(int) - o2["rgb"].astype(int)).mean() > 0.5
    env.close()


def test_gymnasium_check_env():
    # check_env re-creates the env from its spec only for the close check, which ManiSkill's own
    # TimeLimitWrapper does not support; closing twice is checked by hand instead
    for mode in ("rgb+depth", "state"):
        env = make_env(TASK, obs_mode=mode)
        check_env(env, skip_render_check=True, skip_close_check=True)
        env.close()
        env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cameras=("shoulder", "top")), "unknown camera 'top'; valid cameras are shoulder, left, right"),
        (dict(camera_noise=-0.01), "camera_noise must be"),
        (dict(bin_noise=float("nan")), "bin_noise must be"),
        (dict(resolution=0), "resolution must be an integer from 8 to 1024"),
        (dict(resolution=64.5), "resolution must be an integer"),
        (dict(control_mode="pd_joint_pos", paper_action=True), "paper's action needs"),
    ],
)
def test_bad_options_give_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(TASK, obs_mode="state", **kwargs)


def test_unknown_task_error():
    with pytest.raises(ValueError, match="unknown task 'MVStack-v9'; valid tasks are MVStackLarge-v1"):
        make_env("MVStack-v9")


def test_subset_of_cameras():
    env = make_env(TASK, obs_mode="rgb", cameras=("left", "right"))
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (2, 64, 64, 3)
    env.close()


def test_a_task_registers_once_with_maniskill_and_the_package_list():
    from mani_skill.utils.registration import REGISTERED_ENVS

    from mv_maniskill.envs import check_task
    from mv_maniskill.tasks import ALL_TASKS, TASKS, MVStackLargeEnv, register_task

    assert TASKS == ["MVStackLarge-v1", "MVStackSmall-v1", "MVInsertion-v1"]
    assert all(t in REGISTERED_ENVS and t in gym.registry for t in TASKS)
    try:

        @register_task("MVRegistryProbe-v0", max_episode_steps=7)
        class Probe(MVStackLargeEnv):
            pass

        assert TASKS[-1] == "MVRegistryProbe-v0" and check_task("MVRegistryProbe-v0")
        assert REGISTERED_ENVS["MVRegistryProbe-v0"].max_episode_steps == 7
        assert "MVRegistryProbe-v0" in gym.registry
    finally:
        TASKS.remove("MVRegistryProbe-v0")
        ALL_TASKS.remove("MVRegistryProbe-v0")
        REGISTERED_ENVS.pop("MVRegistryProbe-v0", None)
        gym.registry.pop("MVRegistryProbe-v0", None)


def test_the_synthetic_task_registers_on_import_and_makes_like_the_others():
    from mv_maniskill.envs import make_env, make_vec_env
    from mv_maniskill.tasks import ALL_TASKS, DEFAULT_RESOLUTION, TASKS, check_task

    assert ALL_TASKS == [*TASKS, "MVSynthetic-v0"] and DEFAULT_RESOLUTION["MVSynthetic-v0"] == 16
    env = make_env("MVSynthetic-v0", obs_mode="rgb+depth", cameras=("left", "right"))
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (2, 16, 16, 3) and env.observation_space.contains(obs)
    venv = make_vec_env("MVSynthetic-v0", 3)
    obs, _ = venv.reset(seed=0)
    assert obs["rgb"].shape == (3, 3, 16, 16, 3)
    with pytest.raises(ValueError, match="only the cpu backend"):
        make_vec_env("MVSynthetic-v0", 2, backend="gpu")
    # the robot-only tools take the simulated tasks, with one message naming them
    with pytest.raises(ValueError, match="unknown task 'MVSynthetic-v0'; valid tasks are MVStackLarge-v1, "):
        check_task("MVSynthetic-v0")
    with pytest.raises(ValueError, match="unknown task 'MVNope-v1'; valid tasks are .*MVSynthetic-v0"):
        make_env("MVNope-v1")
