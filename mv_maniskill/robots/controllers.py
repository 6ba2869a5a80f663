"""ManiSkill's end-effector position controller with its CPU step in numpy.

:class:`NumpyEEPosController` is ManiSkill's ``PDEEPosController`` (``pd_ee_delta_pos``: a tool
displacement in the root frame, applied to the tool's pose now, one Pinocchio IK a step) whose
``set_action`` on the CPU backend computes the same numbers without ManiSkill's torch pose objects:
the tool's pose in the root frame, the target pose, the IK and the joint drive targets come out
equal bit for bit (tests/test_controllers.py compares both on the same states), at a fraction of the
cost (ManiSkill's version spends most of a state-mode step in about a hundred tiny torch calls of
its quaternion arithmetic). Every other case (the GPU backend, a target-relative, interpolating,
normalised or body-frame configuration) is ManiSkill's own code.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
from mani_skill.utils.structs.pose import Pose

_INVERT = np.array([1, -1, -1, -1], dtype=np.float32)
"""rotation_conversions.quaternion_invert's factors."""


def quaternion_raw_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) float32 products ``a b``: ManiSkill's ``quaternion_raw_multiply``, the same operations
    in the same order in float32, so the same bits."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    ow = aw * bw - ax * bx - ay * by - az * bz
    ox = aw * bx + ax * bw + ay * bz - az * by
    oy = aw * by - ax * bz + ay * bw + az * bx
    oz = aw * bz + ax * by - ay * bx + az * bw
    return np.stack((ow, ox, oy, oz), -1)


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ManiSkill's ``quaternion_multiply``: the product with a non-negative real part."""
    ab = quaternion_raw_multiply(a, b)
    return np.where(ab[:, 0:1] < 0, -ab, ab)


def quaternion_apply(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """ManiSkill's ``quaternion_apply``: (N, 3) points ``p`` rotated by (N, 4) quaternions ``q``."""
    pq = np.concatenate((np.zeros((len(p), 1), dtype=p.dtype), p), axis=1)
    return quaternion_raw_multiply(quaternion_raw_multiply(q, pq), q * _INVERT)[:, 1:]


def pose_inv(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ManiSkill's ``Pose.inv`` of the pose ``(p, q)``, as ``(p, q)``."""
    qi = np.concatenate((q[:, :1], -q[:, 1:]), axis=1)
    return quaternion_apply(qi, -p), qi


def pose_mul(p1, q1, p2, q2) -> tuple[np.ndarray, np.ndarray]:
    """ManiSkill's ``Pose.__mul__`` of ``(p1, q1)`` and ``(p2, q2)`` (same batch size), as ``(p, q)``."""
    return p1 + quaternion_apply(q1, p2), quaternion_multiply(q1, q2)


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
