"""The Kuka-like arm: generated URDF, kinematics, end-effector tracking and a grasp that holds."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import mv_maniskill  # noqa: F401
from mv_maniskill.robots import kuka_urdf
from mv_maniskill.robots.kuka import HOME_TCP, top_down_qpos
from mv_maniskill.scripted import LIFT, PickPlaceOracle

TASK = "MVStackLarge-v1"


def test_committed_urdf_matches_generator():
    assert kuka_urdf.URDF_PATH.read_text() == kuka_urdf.make_urdf()


def test_iiwa14_link_offsets():
    # published iiwa14: 0.36 m base->J2, 0.42 m J2->J4, 0.40 m J4->J6, 0.126 m J6->flange
    z = np.cumsum([j[1] for j in kuka_urdf.JOINTS] + [kuka_urdf.FLANGE_OFFSET])
    assert z[1] == pytest.approx(0.36)
    assert z[3] - z[1] == pytest.approx(0.42)
    assert z[5] - z[3] == pytest.approx(0.40)
    assert z[7] - z[5] == pytest.approx(0.126)


@pytest.fixture(scope="module")
def raw_env():
    env = gym.make(TASK, obs_mode="state", paper_action=False)
    yield env
    env.close()


def test_home_pose_puts_the_tool_where_the_closed_form_says(raw_env):
    raw_env.reset(seed=0)
    u = raw_env.unwrapped
    np.testing.assert_allclose(u.agent.tcp_pos[0].numpy(), [HOME_TCP[0], 0.0, HOME_TCP[1]], atol=1e-4)
    # the gripper points straight down: the tool frame's z axis is world -z
    rot = u.agent.tcp.pose.to_transformation_matrix()[0, :3, :3]
    assert float(rot[2, 2]) == pytest.approx(-1.0, abs=1e-4)
    with pytest.raises(ValueError, match="out of reach"):
        top_down_qpos(2.0, 0.3)


def test_ee_delta_pos_tracks_2cm_steps_within_1mm(raw_env):
    raw_env.reset(seed=0)
    u = raw_env.unwrapped
    errs = []
    for d in ([0.02, 0, 0], [0, 0.02, 0], [0, 0, -0.02], [-0.02, 0, 0], [0, -0.02, 0], [0, 0, 0.02]) * 2:
        p0 = u.agent.tcp_pos.clone()
        raw_env.step(torch.tensor([*d, 1.0]))
        errs.append(float(torch.linalg.norm(u.agent.tcp_pos - p0 - torch.tensor(d))))
    assert max(errs) < 1e-3, errs


def test_pd_joint_pos_reaches_the_target():
    env = gym.make(TASK, obs_mode="state", paper_action=False, control_mode="pd_joint_pos")
    env.reset(seed=0)
    u = env.unwrapped
    target = torch.tensor(np.r_[top_down_qpos(0.45, 0.3), 1.0], dtype=torch.float32)
    for _ in range(10):
        env.step(target)
    np.testing.assert_allclose(u.agent.robot.get_qpos()[0, :7].numpy(), target[:7].numpy(), atol=2e-3)
    np.testing.assert_allclose(u.agent.tcp_pos[0].numpy(), [0.45, 0.0, 0.3], atol=3e-3)
    env.close()


def test_pd_joint_delta_pos_moves_a_joint_by_a_tenth_of_a_radian_per_unit_as_maniskill_baselines_act():
    # ManiSkill's SAC and PPO baselines pass control_mode="pd_joint_delta_pos" and nothing else: the
    # task then takes that controller's own action, 7 joint moves in [-1, 1] (0.1 rad each) + gripper
    env = gym.make(TASK, obs_mode="state", control_mode="pd_joint_delta_pos")
    u = env.unwrapped
    assert not u.paper_action and env.action_space.shape == (8,)
    assert env.action_space.low.min() == -1.0 and env.action_space.high.max() == 1.0
    env.reset(seed=0)
    q0 = u.agent.robot.get_qpos()[0, :7].clone()
    action = torch.zeros(8)
    action[0], action[3], action[7] = 0.5, -0.3, 1.0
    env.step(action)
    moved = (u.agent.robot.get_qpos()[0, :7] - q0).numpy()
    np.testing.assert_allclose(moved, [0.05, 0, 0, -0.03, 0, 0, 0], atol=1e-3)  # within one step
    env.close()
    # unset, paper_action follows the control mode: the paper's 6 numbers with the paper's mode
    assert gym.make(TASK, obs_mode="state").action_space.shape == (6,)
    assert gym.make(TASK, obs_mode="state", control_mode="pd_joint_pos").action_space.shape == (8,)


def test_gripper_holds_a_5cm_cube_while_the_arm_moves():
    env = gym.make(TASK, obs_mode="state")
    env.reset(seed=4)
    u = env.unwrapped
    pol = PickPlaceOracle(1)
    pol.reset()
    for _ in range(40):  # oracle until the block is grasped and lifted
        env.step(pol.act(env)[0])
        if pol.phase[0] > LIFT:
            break
    assert bool(u.agent.is_grasping(u.right_block)[0])
    rel0 = (u.right_block.pose.p - u.agent.tcp_pos)[0].clone()
    close = np.zeros(6, np.float32)
    close[4] = 1.0
    for d in ([1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]) * 2:  # full 5 cm steps
        a = close.copy()
        a[:3] = d
        env.step(a)
    slip = float(torch.linalg.norm((u.right_block.pose.p - u.agent.tcp_pos)[0] - rel0))
    assert slip < 2e-3, f"block slipped {slip * 1000:.1f} mm"
    assert bool(u.agent.is_grasping(u.right_block)[0])
    env.close()
