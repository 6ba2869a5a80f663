"""ManiSkill's end-effector position and gripper controllers with their CPU step in numpy.

:class:`NumpyEEPosController` is ManiSkill's ``PDEEPosController`` (``pd_ee_delta_pos``: a tool
displacement in the root frame, applied to the tool's pose now, one Pinocchio IK a step) whose
``set_action`` on the CPU backend computes the same numbers without ManiSkill's torch pose objects:
the tool's pose in the root frame, the target pose, the IK and the joint drive targets come out
equal bit for bit (tests/test_controllers.py compares both on the same states; the arithmetic is
:mod:`mv_maniskill.npgeom`), at a fraction of the cost (ManiSkill's version spends most of a
state-mode step in about a hundred tiny torch calls of its quaternion arithmetic).
:class:`NumpyMimicController` does the same for the gripper's controller. Every other case (the GPU
backend, a target-relative, interpolating, normalised or body-frame configuration) is ManiSkill's
own code.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
from mani_skill.agents.controllers.pd_joint_pos import PDJointPosMimicController
from mani_skill.utils.structs.pose import Pose

from ..npgeom import pose_inv, pose_mul


def _link_pq(link) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3), (N, 4) float32 world pose of an articulation link on the CPU backend (``link.pose``)."""
    poses = [obj.entity_pose for obj in link._objs]
    return (
        np.array([x.p for x in poses], dtype=np.float32),
        np.array([x.q for x in poses], dtype=np.float32),
    )


class NumpyEEPosController(PDEEPosController):
    """``PDEEPosController`` whose CPU ``set_action`` runs in numpy (see the module docstring)."""

    def _numpy_step(self) -> bool:
        c = self.config
        return (
            not self.scene.gpu_sim_enabled
            and c.use_delta
            and not c.use_target
            and not c.interpolate
            and not c.normalize_action
            and c.frame == "root_translation"
        )

    def set_action(self, action):
        if not self._numpy_step():
            return super().set_action(action)
        action = self._preprocess_action(action)  # checks the shape (no scaling: normalize_action off)
        kin = self.kinematics
        if not hasattr(self, "_np_indices"):
            self._np_indices = (
                self.active_joint_indices.cpu().numpy(),
                kin.pmodel_active_joint_indices.cpu().numpy(),
                kin.pmodel_controlled_joint_indices.cpu().numpy(),
            )
        active, pm_active, pm_controlled = self._np_indices
        self._step = 0
        qpos = self.articulation._objs[0].qpos  # (dof,) float32, as articulation.get_qpos()[0]
        self._start_qpos = torch.from_numpy(qpos[None, active])
        # the tool's pose in the root frame (ee_pose_at_base), then the displacement applied to it
        root_p, root_q = _link_pq(self.root_link)
        ee_p, ee_q = _link_pq(self.ee_link)
        base_p, base_q = pose_inv(root_p, root_q)
        prev_p, prev_q = pose_mul(base_p, base_q, ee_p, ee_q)
        a = action.cpu().numpy() if isinstance(action, torch.Tensor) else np.asarray(action)
        a = a.astype(np.float32, copy=False)
        ident = np.zeros((len(a), 4), dtype=np.float32)
        ident[:, 0] = 1
        tp, tq = pose_mul(a, ident, prev_p, prev_q)
        raw = np.concatenate((tp, tq), axis=1)
        self._target_pose = Pose(raw_pose=torch.from_numpy(raw))
        result, success, _ = kin.pmodel.compute_inverse_kinematics(
            kin.end_link_idx,
            sapien.Pose(raw[0, :3], raw[0, 3:]),
            initial_qpos=qpos[pm_active],
            active_qmask=kin.qmask,
            max_iterations=100,
        )
        if success:
            target = np.asarray(result)[pm_controlled].astype(np.float32)[None]
            self._target_qpos = torch.from_numpy(target)
        else:
            target = qpos[None, active]
            self._target_qpos = self._start_qpos
        for i, joint in enumerate(self.joints):
            joint._objs[0].drive_target = target[0, i : i + 1]


class NumpyMimicController(PDJointPosMimicController):
    """ManiSkill's ``PDJointPosMimicController`` (the gripper: one normalised finger target, the other
    finger mimicking it) whose CPU ``set_action`` computes the same targets in numpy: the clip and
    scale of the action (``gym_utils.clip_and_scale_action``), the mimic joints' ``q * multiplier +
    offset`` written into the same target tensor, and the drive targets, bit for bit. Other
    configurations and the GPU backend use ManiSkill's code."""

    def _numpy_step(self) -> bool:
        c = self.config
        return not self.scene.gpu_sim_enabled and not c.use_delta and not c.interpolate

    def set_action(self, action):
        if not self._numpy_step() or self._target_qpos is None:
            return super().set_action(action)
        if not hasattr(self, "_np_consts"):
            self._np_consts = (
                self.active_joint_indices.cpu().numpy(),
                self.control_joint_indices.cpu().numpy(),
                self.mimic_joint_indices.cpu().numpy(),
                self.mimic_control_joint_indices.cpu().numpy(),
                self._multiplier.cpu().numpy()[None, :],
                self._offset.cpu().numpy()[None, :],
            )
        active, control, mimic, mimic_control, mult, off = self._np_consts
        n = self.scene.num_envs
        dim = self.action_space.shape[1] if n > 1 else self.action_space.shape[0]
        assert action.shape == (n, dim), (action.shape, dim)  # ManiSkill's _preprocess_action check
        a = action.cpu().numpy() if isinstance(action, torch.Tensor) else np.asarray(action, np.float32)
        if self._normalize_action:
            low, high = self.action_space_low.numpy(), self.action_space_high.numpy()
            a = 0.5 * (high + low) + 0.5 * (high - low) * np.clip(a, -1, 1)
        self._step = 0
        self._start_qpos = torch.from_numpy(self.articulation._objs[0].qpos[None, active])
        target = self._target_qpos.numpy()  # written in place, as ManiSkill does
        target[:, control] = a
        target[:, mimic] = target[:, mimic_control] * mult + off
        for i, joint in enumerate(self.joints):
            joint._objs[0].drive_target = target[0, i : i + 1]
