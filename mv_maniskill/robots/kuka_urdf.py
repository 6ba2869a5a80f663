"""Writes the Kuka-IIWA-14-like arm with a parallel-jaw gripper as a URDF made of primitive shapes.

Link offsets follow the published iiwa14 geometry: 0.36 m base to joint 2, 0.42 m joint 2 to 4,
0.40 m joint 4 to 6, 0.126 m joint 6 to flange. Joint limits, speeds and torques are iiwa14's.
Primitives keep the render cost at a few thousand triangles (a stock Panda has 135k), which is what
makes three CPU-rendered cameras fast. The arm links carry visual shapes only; the wrist, palm and
fingers also collide (the arm works above the bins, and PhysX is cheaper without the rest).

Run ``python -m mv_maniskill.robots.kuka_urdf`` to regenerate ``assets/kuka_iiwa14_primitive.urdf``;
a test checks the committed file matches this generator.
"""

from __future__ import annotations

import math
from pathlib import Path

URDF_PATH = Path(__file__).parent / "assets" / "kuka_iiwa14_primitive.urdf"

# (name, parent->joint offset z [m], axis, limit [deg], velocity [deg/s], effort [Nm])
JOINTS = [
    ("iiwa_joint_1", 0.1575, "0 0 1", 170, 85, 320),
    ("iiwa_joint_2", 0.2025, "0 1 0", 120, 85, 320),
    ("iiwa_joint_3", 0.2045, "0 0 1", 170, 100, 176),
    ("iiwa_joint_4", 0.2155, "0 1 0", 120, 75, 176),
    ("iiwa_joint_5", 0.1845, "0 0 1", 170, 130, 110),
    ("iiwa_joint_6", 0.2155, "0 1 0", 120, 135, 40),
    ("iiwa_joint_7", 0.0810, "0 0 1", 175, 135, 40),
]
FLANGE_OFFSET = 0.045  # joint 7 to flange: 0.081 + 0.045 = 0.126 m from joint 6
# link visuals: (radius, length) of the cylinder that runs from this joint to the next one
LINK_RADIUS = [0.09, 0.075, 0.075, 0.07, 0.065, 0.06, 0.045, 0.04]
LINK_MASS = [5.0, 4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3]

PALM_SIZE = (0.05, 0.13, 0.04)  # x, y (closing direction), z (approach)
FINGER_SIZE = (0.02, 0.012, 0.06)  # x, y (thickness), z (length)
FINGER_TRAVEL = 0.035  # each finger opens up to 3.5 cm from the centre: 7 cm max opening
TCP_OFFSET = PALM_SIZE[2] + FINGER_SIZE[2] - 0.015  # flange -> tool centre point (between fingertips)

LIGHT = "0.93 0.93 0.95 1"
GREY = "0.75 0.75 0.78 1"
DARK = "0.2 0.2 0.22 1"
_MATERIAL = {LIGHT: "light", GREY: "grey", DARK: "dark"}


def _inertial(mass: float, r: float, length: float) -> str:
    ixx = mass * (3 * r * r + length * length) / 12
    izz = mass * r * r / 2
    return (
        f'<inertial><origin xyz="0 0 {length / 2:.4f}"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx:.5f}" iyy="{ixx:.5f}" izz="{izz:.5f}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _cyl(r: float, length: float, color: str, collide: bool) -> str:
    geo = f'<geometry><cylinder radius="{r}" length="{length:.4f}"/></geometry>'
    org = f'<origin xyz="0 0 {length / 2:.4f}"/>'
    out = f'<visual>{org}{geo}<material name="{_MATERIAL[color]}"><color rgba="{color}"/></material></visual>'
    if collide:
        out += f"<collision>{org}{geo}</collision>"
    return out


def _box(size, xyz, color: str) -> str:
    geo = f'<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry>'
    org = f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}"/>'
    return (
        f'<visual>{org}{geo}<material name="{_MATERIAL[color]}"><color rgba="{color}"/></material></visual>'
        f"<collision>{org}{geo}</collision>"
    )


def make_urdf() -> str:
    lines = ['<?xml version="1.0"?>', '<robot name="kuka_iiwa14_primitive">']
    offsets = [j[1] for j in JOINTS] + [FLANGE_OFFSET]
    links = [f"iiwa_link_{i}" for i in range(8)]
    for i, name in enumerate(links):
        length = offsets[i]
        color = GREY if i in (2, 4, 6) else LIGHT
        collide = i >= 6
        body = _cyl(LINK_RADIUS[i], length, color, collide)
        if i == 0:  # base plate
            body += _box((0.24, 0.24, 0.02), (0, 0, 0.01), DARK)
        lines.append(f'<link name="{name}">{_inertial(LINK_MASS[i], LINK_RADIUS[i], length)}{body}</link>')
    for i, (jname, off, axis, lim, vel, eff) in enumerate(JOINTS):
        lines.append(
            f'<joint name="{jname}" type="revolute"><parent link="{links[i]}"/><child link="{links[i + 1]}"/>'
            f'<origin xyz="0 0 {off}"/><axis xyz="{axis}"/>'
            f'<limit lower="{-math.radians(lim):.5f}" upper="{math.radians(lim):.5f}" '
            f'velocity="{math.radians(vel):.5f}" effort="{eff}"/></joint>'
        )
    # gripper: palm on the flange, two prismatic fingers closing along the palm's y axis
    px, py, pz = PALM_SIZE
    fx, fy, fz = FINGER_SIZE
    lines.append(
        f'<link name="gripper_palm"><inertial><origin xyz="0 0 {pz / 2}"/><mass value="0.5"/>'
        f'<inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>'
        f"{_box(PALM_SIZE, (0, 0, pz / 2), DARK)}</link>"
    )
    lines.append(
        f'<joint name="flange_to_palm" type="fixed"><parent link="{links[7]}"/><child link="gripper_palm"/>'
        f'<origin xyz="0 0 {FLANGE_OFFSET}"/></joint>'
    )
    for side, sign in (("left", 1), ("right", -1)):
        lines.append(
            f'<link name="gripper_{side}_finger"><inertial><origin xyz="0 0 {fz / 2}"/><mass value="0.1"/>'
            f'<inertia ixx="0.0001" iyy="0.0001" izz="0.0001" ixy="0" ixz="0" iyz="0"/></inertial>'
            f"{_box(FINGER_SIZE, (0, sign * fy / 2, fz / 2), GREY)}</link>"
        )
        lines.append(
            f'<joint name="gripper_{side}_finger_joint" type="prismatic"><parent link="gripper_palm"/>'
            f'<child link="gripper_{side}_finger"/><origin xyz="0 0 {pz}"/><axis xyz="0 {sign} 0"/>'
            f'<limit lower="0" upper="{FINGER_TRAVEL}" velocity="0.3" effort="100"/></joint>'
        )
    lines.append('<link name="gripper_tcp"/>')
    lines.append(
        '<joint name="palm_to_tcp" type="fixed"><parent link="gripper_palm"/><child link="gripper_tcp"/>'
        f'<origin xyz="0 0 {TCP_OFFSET:.4f}"/></joint>'
    )
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_urdf(path: Path = URDF_PATH) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(make_urdf())
    return path


if __name__ == "__main__":
    print(write_urdf())
