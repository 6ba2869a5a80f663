"""The Kuka-IIWA-14-like arm with a parallel-jaw gripper, registered with ManiSkill as ``kuka_iiwa14_gripper``."""

from __future__ import annotations

import math
from copy import deepcopy

import numpy as np
import sapien
import torch
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import (
    PDEEPosControllerConfig,
    PDJointPosControllerConfig,
    PDJointPosMimicControllerConfig,
    deepcopy_dict,
)
from mani_skill.agents.registration import register_agent
from mani_skill.utils import sapien_utils

from .controllers import NumpyEEPosController, NumpyMimicController
from .kuka_urdf import FINGER_TRAVEL, FLANGE_OFFSET, JOINTS, TCP_OFFSET, URDF_PATH

SHOULDER_HEIGHT = JOINTS[0][1] + JOINTS[1][1]  # base -> joint 2: 0.36 m
UPPER_ARM = JOINTS[2][1] + JOINTS[3][1]  # joint 2 -> joint 4: 0.42 m
FOREARM = JOINTS[4][1] + JOINTS[5][1]  # joint 4 -> joint 6: 0.40 m
WRIST_TO_TCP = JOINTS[6][1] + FLANGE_OFFSET + TCP_OFFSET  # joint 6 -> tool centre point


def top_down_qpos(x: float, z: float) -> np.ndarray:
    """Arm joint angles that put the tool centre point at ``(x, 0, z)`` in the base frame, gripper pointing down.

    Closed-form planar inverse kinematics of joints 2, 4, 6 (elbow up); joints 1, 3, 5, 7 are zero.
    """
    dx, dz = x, z + WRIST_TO_TCP - SHOULDER_HEIGHT
    d2 = dx * dx + dz * dz
    c4 = (d2 - UPPER_ARM**2 - FOREARM**2) / (2 * UPPER_ARM * FOREARM)
    if abs(c4) > 1:
        raise ValueError(f"tool centre point ({x}, 0, {z}) is out of reach")
    q4 = math.acos(c4)
    q2 = math.atan2(dx, dz) - math.atan2(FOREARM * math.sin(q4), UPPER_ARM + FOREARM * math.cos(q4))
    q6 = math.pi - q2 - q4
    return np.array([0.0, q2, 0.0, q4, 0.0, q6, 0.0])


HOME_TCP = (0.5, 0.35)
"""Home pose of the tool centre point (x, z) in the base frame: above and between the bins."""


@register_agent()
class KukaIiwa14Gripper(BaseAgent):
    """iiwa14-like 7-DoF arm (primitive shapes) with a two-finger prismatic gripper.

    Control modes: ``pd_joint_pos`` (7 arm joint targets + gripper), ``pd_joint_delta_pos`` (7 joint
    moves in ``[-1, 1]``, up to 0.1 rad, + gripper: what ManiSkill's SAC and PPO baselines act in),
    ``pd_ee_delta_pos`` (3-D tool
    displacement in metres, at most 0.1 per axis, in the robot base frame + gripper), ``pd_ee_target_delta_pos`` (the same, accumulated
    on the previous target). The gripper action in ``[-1, 1]`` maps to finger targets from slightly
    past closed (-1) to fully open (+1), so a grasp keeps squeezing.
    """

    uid = "kuka_iiwa14_gripper"
    urdf_path = str(URDF_PATH)
    urdf_config = dict(
        _materials=dict(gripper=dict(static_friction=2.0, dynamic_friction=2.0, restitution=0.0)),
        link=dict(
            gripper_left_finger=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
            gripper_right_finger=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
        ),
    )
    keyframes = dict(
        home=Keyframe(
            qpos=np.concatenate([top_down_qpos(*HOME_TCP), [FINGER_TRAVEL, FINGER_TRAVEL]]),
            pose=sapien.Pose(),
        )
    )

    arm_joint_names = [j[0] for j in JOINTS]
    gripper_joint_names = ["gripper_left_finger_joint", "gripper_right_finger_joint"]
    ee_link_name = "gripper_tcp"

    # Gravity is off for robot links in ManiSkill, so tracking is set by the stiffness/damping ratio:
    # 1e5/1e3 tracks a 2 cm end-effector step to well under 1 mm (tests/test_robot.py measures it).
    arm_stiffness = 1e5
    arm_damping = 1e3
    arm_force_limit = [float(j[5]) for j in JOINTS]
    gripper_stiffness = 1e3
    gripper_damping = 1e2
    gripper_force_limit = 100.0
    gripper_closed_target = -0.01
    """Finger target when closed: slightly past closed so the fingers keep squeezing a held block."""

    @property
    def _controller_configs(self):
        arm_pd_joint_pos = PDJointPosControllerConfig(
            self.arm_joint_names,
            lower=None,
            upper=None,
            stiffness=self.arm_stiffness,
            damping=self.arm_damping,
            force_limit=self.arm_force_limit,
            normalize_action=False,
        )
        # ManiSkill's baselines (SAC, PPO) act in joint deltas: up to 0.1 rad a step, the action in [-1, 1]
        arm_pd_joint_delta_pos = PDJointPosControllerConfig(
            self.arm_joint_names,
            lower=-0.1,
            upper=0.1,
            stiffness=self.arm_stiffness,
            damping=self.arm_damping,
            force_limit=self.arm_force_limit,
            use_delta=True,
        )
        arm_pd_ee_delta_pos = PDEEPosControllerConfig(
            joint_names=self.arm_joint_names,
            pos_lower=-0.1,
            pos_upper=0.1,
            stiffness=self.arm_stiffness,
            damping=self.arm_damping,
            force_limit=self.arm_force_limit,
            ee_link=self.ee_link_name,
            urdf_path=self.urdf_path,
            normalize_action=False,  # the action is the displacement in metres
        )
        arm_pd_ee_target_delta_pos = deepcopy(arm_pd_ee_delta_pos)
        arm_pd_ee_target_delta_pos.use_target = True
        # ManiSkill's controller, its CPU step in numpy: the same targets bit for bit (controllers.py)
        arm_pd_ee_delta_pos.controller_cls = NumpyEEPosController
        gripper = PDJointPosMimicControllerConfig(
            self.gripper_joint_names,
            lower=self.gripper_closed_target,
            upper=FINGER_TRAVEL,
            stiffness=self.gripper_stiffness,
            damping=self.gripper_damping,
            force_limit=self.gripper_force_limit,
            mimic={"gripper_right_finger_joint": {"joint": "gripper_left_finger_joint"}},
        )
        gripper.controller_cls = NumpyMimicController  # the same targets bit for bit (controllers.py)
        return deepcopy_dict(
            dict(
                pd_joint_pos=dict(arm=arm_pd_joint_pos, gripper=gripper),
                pd_joint_delta_pos=dict(arm=arm_pd_joint_delta_pos, gripper=gripper),
                pd_ee_delta_pos=dict(arm=arm_pd_ee_delta_pos, gripper=gripper),
                pd_ee_target_delta_pos=dict(arm=arm_pd_ee_target_delta_pos, gripper=gripper),
            )
        )

    def _after_init(self):
        links = self.robot.get_links()
        self.tcp = sapien_utils.get_obj_by_name(links, self.ee_link_name)
        self.finger1_link = sapien_utils.get_obj_by_name(links, "gripper_left_finger")
        self.finger2_link = sapien_utils.get_obj_by_name(links, "gripper_right_finger")

    @property
    def tcp_pos(self) -> torch.Tensor:
        """(N, 3) world position of the tool centre point (``tcp.pose.p``, read in one go)."""
        from ..scene import link_position

        return link_position(self.tcp)

    @property
    def tcp_pose(self):
        return self.tcp.pose

    def gripper_closed(self) -> torch.Tensor:
        """(N,) bool: the gripper is commanded closed (its finger target is below half open)."""
        target = self.controller.controllers["gripper"]._target_qpos
        return target[..., 0] < 0.5 * FINGER_TRAVEL

    def finger_opening(self) -> torch.Tensor:
        """(N,) distance between the finger inner faces in metres."""
        q = self.robot.get_qpos()
        return q[..., -2] + q[..., -1]

    def is_grasping(self, obj, min_force: float = 0.5) -> torch.Tensor:
        """(N,) bool: both fingers push on ``obj`` with at least ``min_force`` newtons."""
        return self.grasping([obj], min_force)[:, 0]

    def grasping(self, objs, min_force: float = 0.5, native: bool = False):
        """(N, K) bool: :meth:`is_grasping` of each of ``objs``, from one pass over the contacts
        (``native``: on the CPU backend a numpy array)."""
        from ..scene import contact_force_norms

        pairs = [(finger, obj) for obj in objs for finger in (self.finger1_link, self.finger2_link)]
        f = contact_force_norms(self.scene, pairs, native=native).reshape(-1, len(objs), 2)
        return (f[..., 0] >= min_force) & (f[..., 1] >= min_force)
