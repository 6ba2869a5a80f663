"""The arm's and the gripper's numpy controllers (mv_maniskill.robots.controllers) set exactly what
ManiSkill's own PDEEPosController and PDJointPosMimicController set, bit for bit, on the states of
real episodes: the target pose, the IK's joint targets and the joints' drive targets, an unreachable
target (IK failure) included; and the numpy pose arithmetic (mv_maniskill.npgeom) equals
ManiSkill's torch one."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
from mani_skill.agents.controllers.pd_joint_pos import PDJointPosMimicController
from mani_skill.utils.geometry import rotation_conversions as rc
from mani_skill.utils.structs.pose import Pose

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import npgeom as ng
from mv_maniskill.robots import controllers as ctl
from mv_maniskill.scripted import make_policy


def _set(ctrl, action: torch.Tensor, impl) -> dict[str, np.ndarray]:
    impl(ctrl, action)
    pose = getattr(ctrl, "_target_pose", None)
    return dict(
        target_pose=pose.raw_pose.numpy().copy() if pose is not None else np.zeros(0),
        target_qpos=ctrl._target_qpos.numpy().copy(),
        start_qpos=ctrl._start_qpos.numpy().copy(),
        drive=np.concatenate([j._objs[0].drive_target for j in ctrl.joints]),
    )


def test_numpy_controller_sets_what_maniskills_sets():
    env = gym.make("MVStackLarge-v1", obs_mode="state")
    u = env.unwrapped
    ctrl, grip = u.agent.controller.controllers["arm"], u.agent.controller.controllers["gripper"]
    assert isinstance(ctrl, ctl.NumpyEEPosController) and isinstance(grip, ctl.NumpyMimicController)
    policy = make_policy("MVStackLarge-v1", "demo", seed=3)
    rng = np.random.default_rng(0)
    compared = failed = 0
    try:
        for seed in (0, 1):
            env.reset(seed=seed)
            policy.reset(seed=seed)
            for step in range(40):
                actions = [rng.uniform(-0.1, 0.1, (1, 3)), np.zeros((1, 3)), rng.uniform(-2, 2, (1, 3))]
                for a in actions:
                    a = torch.tensor(a, dtype=torch.float32)
                    want = _set(ctrl, a, PDEEPosController.set_action)
                    got = _set(ctrl, a, ctl.NumpyEEPosController.set_action)
                    for k in want:
                        assert want[k].dtype == got[k].dtype and want[k].shape == got[k].shape, k
                        assert want[k].tobytes() == got[k].tobytes(), (k, step, a)
                    compared += 1
                    failed += bool(np.array_equal(want["target_qpos"], want["start_qpos"]))
                for g in (-1.0, 1.0, float(rng.uniform(-1.5, 1.5))):  # the gripper: closed, open, any
                    g = torch.tensor([[g]])
                    want = _set(grip, g, PDJointPosMimicController.set_action)
                    got = _set(grip, g, ctl.NumpyMimicController.set_action)
                    for k in ("target_qpos", "start_qpos", "drive"):
                        assert want[k].tobytes() == got[k].tobytes(), (k, step, g)
                _, _, term, trunc, _ = env.step(policy.act(env)[0])
                if term or trunc:
                    break
    finally:
        env.close()
    assert compared > 60 and failed > 0  # the IK failed on some far targets, and that case matched too


def test_quaternion_helpers_equal_maniskills():
    g = torch.Generator().manual_seed(0)
    q1, q2 = (torch.nn.functional.normalize(torch.randn(64, 4, generator=g), dim=1) for _ in range(2))
    q1[:4] = torch.tensor([1.0, 0, 0, 0])  # identity and signed zeros, as the controller meets them
    q1[4:8] = torch.tensor([1.0, -0.0, 0.0, -0.0])
    p1, p2 = torch.rand(64, 3, generator=g) - 0.5, torch.rand(64, 3, generator=g) - 0.5
    n = {k: v.numpy() for k, v in dict(q1=q1, q2=q2, p1=p1, p2=p2).items()}
    assert np.array_equal(ng.quaternion_multiply(n["q1"], n["q2"]), rc.quaternion_multiply(q1, q2).numpy())
    assert np.array_equal(ng.quaternion_apply(n["q1"], n["p2"]), rc.quaternion_apply(q1, p2).numpy())
    a, b = Pose.create_from_pq(p1, q1), Pose.create_from_pq(p2, q2)
    ip, iq = ng.pose_inv(n["p1"], n["q1"])
    want = a.inv().raw_pose.numpy()
    assert np.concatenate([ip, iq], 1).tobytes() == want.tobytes()
    mp, mq = ng.pose_mul(n["p1"], n["q1"], n["p2"], n["q2"])
    assert np.concatenate([mp, mq], 1).tobytes() == (a * b).raw_pose.numpy().tobytes()
    assert np.array_equal(ng.quaternion_to_matrix(n["q1"]), rc.quaternion_to_matrix(q1).numpy())
    for k in (1, 2, 3, 7):  # the batch shapes of the success tests: one env, K objects
        rot = torch.randn(1, 3, 3, generator=g)
        pos = torch.randn(1, k, 3, generator=g)
        want = torch.einsum("nij,nkj->nki", rot, pos).numpy()
        assert ng.rotate_points(rot.numpy(), pos.numpy()).tobytes() == want.tobytes()
