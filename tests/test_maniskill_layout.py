"""The tasks speak ManiSkill's observation layout, so ManiSkill's own wrappers work on every task, and
the paper's compact dict (PaperObservationWrapper) carries only the images and the gripper bit."""

from __future__ import annotations

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper
from mani_skill.utils.wrappers.record import RecordEpisode

import mv_maniskill  # noqa: F401
from mv_maniskill import TASKS
from mv_maniskill import interface as itf
from mv_maniskill.envs import make_env

RES = 16


def _close():
    a = torch.zeros(6)
    a[itf.CLOSE] = 1
    return a


FAST_FIRST_TASK = [TASKS[0], *(pytest.param(t, marks=pytest.mark.heavy) for t in TASKS[1:])]
"""Every task, the first in the fast tier and the others in the full suite only (about 15 s each)."""


@pytest.mark.parametrize("task", FAST_FIRST_TASK)
def test_maniskill_layout_and_its_wrappers(task, tmp_path):
    raw = gym.make(task, obs_mode="rgb+depth", resolution=RES)
    obs, _ = raw.reset(seed=5)
    assert set(obs) == {"agent", "extra", "sensor_param", "sensor_data"}
    assert set(obs["agent"]) == {"gripper"} and obs["extra"] == {}  # nothing privileged beside the images
    assert list(obs["sensor_data"]) == list(itf.CAMERAS)
    for cam in itf.CAMERAS:
        assert obs["sensor_data"][cam]["rgb"].shape == (1, RES, RES, 3)
        assert obs["sensor_data"][cam]["depth"].shape == (1, RES, RES, 1)
    raw.close()

    # FlattenRGBDObservationWrapper, as ManiSkill's RGB baselines use it: the views side by side in
    # channels, and the "state" it builds from agent / extra is the gripper bit alone
    flat = FlattenRGBDObservationWrapper(gym.make(task, obs_mode="rgb+depth", resolution=RES))
    fo, _ = flat.reset(seed=5)
    assert set(fo) == {"state", "rgb", "depth"}
    assert fo["rgb"].shape == (1, RES, RES, 9) and fo["depth"].shape == (1, RES, RES, 3)
    assert fo["state"].shape == (1, 1) and fo["state"].item() == 0.0
    fo, *_ = flat.step(_close())
    assert fo["state"].item() == 1.0
    assert flat.observation_space.contains({k: v.numpy() for k, v in fo.items()})
    flat.close()

    # RecordEpisode writes ManiSkill's trajectory file with our observations in it
    rec = RecordEpisode(
        gym.make(task, obs_mode="rgb", resolution=RES),
        output_dir=str(tmp_path),
        save_video=False,
        source_type="test",
    )
    rec.reset(seed=5)
    for _ in range(3):
        rec.step(_close())
    rec.close()
    (h5,) = tmp_path.glob("*.h5")
    with h5py.File(h5, "r") as f:
        traj = f["traj_0"]
        assert traj["actions"].shape == (3, 6)
        rgb = traj["obs"]["sensor_data"]["left"]["rgb"]
        assert rgb.shape == (4, RES, RES, 3) and rgb[:].std() > 0  # reset + 3 steps, a rendered scene
        np.testing.assert_array_equal(traj["obs"]["agent"]["gripper"][:, 0], [0, 1, 1, 1])


@pytest.mark.parametrize("task", FAST_FIRST_TASK)
def test_paper_observation_is_the_images_and_the_gripper_bit(task):
    raw = gym.make(task, obs_mode="rgb+depth", resolution=RES)
    layout, _ = raw.reset(seed=8)
    raw.close()
    env = make_env(task, obs_mode="rgb+depth", resolution=RES)
    obs, _ = env.reset(seed=8)
    assert set(obs) == {"rgb", "depth", "gripper"}  # no object pose, no camera pose, no joint angle
    assert env.observation_space.contains(obs)
    assert env.observation_space["gripper"] == gym.spaces.Box(0.0, 1.0, (1,), np.float32)
    for v, cam in enumerate(itf.CAMERAS):  # the same seeded scene, camera by camera
        np.testing.assert_array_equal(obs["rgb"][v], layout["sensor_data"][cam]["rgb"][0].numpy())
        d = layout["sensor_data"][cam]["depth"][0].numpy().astype(np.int64)
        np.testing.assert_array_equal(obs["depth"][v].astype(np.int64), np.clip(d, 0, None))
    obs, *_ = env.step(_close().numpy())
    assert obs["gripper"][0] == 1.0 and env.observation_space.contains(obs)
    env.close()
    state = make_env(task, obs_mode="state")  # state modes pass through: ManiSkill's flat vector
    s, _ = state.reset(seed=8)
    assert s.ndim == 1 and s.dtype == np.float32 and state.observation_space.contains(s)
    state.close()


MODES_AND_SUBSETS = [
    ("rgb", itf.CAMERAS),
    ("rgb+depth", itf.CAMERAS),
    ("rgb+depth", ("left",)),
    ("rgb+depth", ("right", "shoulder")),  # another order than the rig's
]


@pytest.mark.heavy
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize(
    ("obs_mode", "cameras"), MODES_AND_SUBSETS, ids=lambda x: "+".join(x) if isinstance(x, tuple) else x
)
def test_every_task_mode_and_camera_subset(task, obs_mode, cameras):
    env = make_env(task, obs_mode=obs_mode, cameras=cameras, resolution=RES)
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    v = len(cameras)
    assert set(a) == ({"rgb", "gripper", "depth"} if obs_mode == "rgb+depth" else {"rgb", "gripper"})
    assert a["rgb"].shape == (v, RES, RES, 3) and a["rgb"].dtype == np.uint8
    assert a["gripper"].shape == (1,) and a["gripper"].dtype == np.float32
    if obs_mode == "rgb+depth":
        assert a["depth"].shape == (v, RES, RES, 1) and a["depth"].dtype == np.uint16
    assert env.observation_space.contains(a)
    for k in a:  # a seeded reset is the same scene, seen the same way
        np.testing.assert_array_equal(a[k], b[k])
    c, *_ = env.step(np.zeros(6, np.float32))
    assert env.observation_space.contains(c)
    env.close()
