"""NAO V6 arm and head kinematics: joint names, limits, link offsets, forward kinematics, URDF.

Every number is from Aldebaran's published NAO V6 documentation ("NAO - Links" and "NAO -
Joints" pages of the NAOqi 2.8 developer guide, doc.aldebaran.com/2-8/family/nao_technical/),
which list the same arm/head geometry as the generated V5 URDF of ros-naoqi/nao_robot
(nao_description/urdf/naoV50_generated_urdf): NeckOffsetZ 126.5 mm, ShoulderOffsetY 98 mm,
ShoulderOffsetZ 100 mm, UpperArmLength 105 mm, ElbowOffsetY 15 mm, LowerArmLength 55.95 mm,
HandOffsetX 57.75 mm, HandOffsetZ 12.31 mm, HipOffsetZ 85 mm, HipOffsetY 50 mm, ThighLength
100 mm, TibiaLength 102.9 mm, FootHeight 45.19 mm. Joint limits and maximum speeds are the
documented ones (e.g. LShoulderRoll -18°..76°, LElbowRoll -88.5°..-2°).

Frames: ``torso`` is NAO's torso frame (x forward, y to the robot's left, z up, metres). The
simulation and the 3D view stand the torso ``TORSO_HEIGHT_M`` above the floor (legs straight).
The geometry in the URDF is our own primitive shapes (boxes, cylinders, spheres), not
Aldebaran's meshes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Actuated joints in the order every joint vector in robot_bridge uses.
JOINT_NAMES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch",
    "LShoulderPitch", "LShoulderRoll", "LElbowYaw", "LElbowRoll", "LWristYaw",
    "RShoulderPitch", "RShoulderRoll", "RElbowYaw", "RElbowRoll", "RWristYaw",
)  # fmt: skip
N_JOINTS = len(JOINT_NAMES)
LEFT_ARM = slice(2, 7)
RIGHT_ARM = slice(7, 12)
# The four arm joints the inverse kinematics solves for (wrist yaw is not observable from
# hand/elbow positions, so it is held).
IK_JOINTS_PER_ARM = 4

_DEG = np.pi / 180.0
# (lower_rad, upper_rad, max_velocity_rad_s) from the NAO V6 joints page.
JOINT_LIMITS: dict[str, tuple[float, float, float]] = {
    "HeadYaw": (-119.5 * _DEG, 119.5 * _DEG, 8.26797),
    "HeadPitch": (-38.5 * _DEG, 29.5 * _DEG, 7.19407),
    "LShoulderPitch": (-119.5 * _DEG, 119.5 * _DEG, 8.26797),
    "LShoulderRoll": (-18.0 * _DEG, 76.0 * _DEG, 7.19407),
    "LElbowYaw": (-119.5 * _DEG, 119.5 * _DEG, 8.26797),
    "LElbowRoll": (-88.5 * _DEG, -2.0 * _DEG, 7.19407),
    "LWristYaw": (-104.5 * _DEG, 104.5 * _DEG, 24.6229),
    "RShoulderPitch": (-119.5 * _DEG, 119.5 * _DEG, 8.26797),
    "RShoulderRoll": (-76.0 * _DEG, 18.0 * _DEG, 7.19407),
    "RElbowYaw": (-119.5 * _DEG, 119.5 * _DEG, 8.26797),
    "RElbowRoll": (2.0 * _DEG, 88.5 * _DEG, 7.19407),
    "RWristYaw": (-104.5 * _DEG, 104.5 * _DEG, 24.6229),
}
LOWER_RAD = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
UPPER_RAD = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])
MAX_VELOCITY_RAD_S = np.array([JOINT_LIMITS[n][2] for n in JOINT_NAMES])

# Link offsets (metres), NAO V6 links page.
NECK_OFFSET_Z_M = 0.1265
SHOULDER_OFFSET_Y_M = 0.098
SHOULDER_OFFSET_Z_M = 0.100
UPPER_ARM_LENGTH_M = 0.105
ELBOW_OFFSET_Y_M = 0.015
LOWER_ARM_LENGTH_M = 0.05595
HAND_OFFSET_X_M = 0.05775
HAND_OFFSET_Z_M = 0.01231
HIP_OFFSET_Z_M = 0.085
HIP_OFFSET_Y_M = 0.050
THIGH_LENGTH_M = 0.100
TIBIA_LENGTH_M = 0.1029
FOOT_HEIGHT_M = 0.04519
TORSO_HEIGHT_M = HIP_OFFSET_Z_M + THIGH_LENGTH_M + TIBIA_LENGTH_M + FOOT_HEIGHT_M

# Shoulder-to-elbow and elbow-to-hand distances of the NAO arm (hand = the gripper point).
NAO_UPPER_ARM_M = float(np.hypot(UPPER_ARM_LENGTH_M, ELBOW_OFFSET_Y_M))
NAO_FOREARM_M = float(np.hypot(LOWER_ARM_LENGTH_M + HAND_OFFSET_X_M, HAND_OFFSET_Z_M))
NAO_ARM_LENGTH_M = NAO_UPPER_ARM_M + NAO_FOREARM_M

# A relaxed standing pose (arms down, forearms slightly forward), like NAOqi's "Stand" posture.
REST_POSE_RAD: dict[str, float] = {
    "HeadYaw": 0.0,
    "HeadPitch": 0.0,
    "LShoulderPitch": 1.45,
    "LShoulderRoll": 0.15,
    "LElbowYaw": -1.2,
    "LElbowRoll": -0.45,
    "LWristYaw": 0.0,
    "RShoulderPitch": 1.45,
    "RShoulderRoll": -0.15,
    "RElbowYaw": 1.2,
    "RElbowRoll": 0.45,
    "RWristYaw": 0.0,
}
REST_POSITIONS_RAD = np.array([REST_POSE_RAD[n] for n in JOINT_NAMES])


@dataclass(frozen=True)
class ArmGeometry:
    """One arm's fixed offsets in the torso frame; ``side`` is +1 for left, -1 for right."""

    side: int

    @property
    def prefix(self) -> str:
        return "L" if self.side > 0 else "R"

    @property
    def shoulder_torso_m(self) -> np.ndarray:
        return np.array([0.0, self.side * SHOULDER_OFFSET_Y_M, SHOULDER_OFFSET_Z_M])

    @property
    def elbow_offset_m(self) -> np.ndarray:
        return np.array([UPPER_ARM_LENGTH_M, self.side * ELBOW_OFFSET_Y_M, 0.0])

    @property
    def joint_slice(self) -> slice:
        return LEFT_ARM if self.side > 0 else RIGHT_ARM

    @property
    def lower_rad(self) -> np.ndarray:
        return LOWER_RAD[self.joint_slice][:IK_JOINTS_PER_ARM]

    @property
    def upper_rad(self) -> np.ndarray:
        return UPPER_RAD[self.joint_slice][:IK_JOINTS_PER_ARM]


LEFT = ArmGeometry(side=1)
RIGHT = ArmGeometry(side=-1)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(*a.shape, 3, 3)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(*a.shape, 3, 3)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(*a.shape, 3, 3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of ``(..., 3)`` arrays, the same products in the same order: np.cross's
    axis handling costs several times the arithmetic on the IK's small arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def arm_forward_kinematics(
    arm: ArmGeometry, q_rad: np.ndarray, *, wrist_yaw_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and hand (gripper point) positions in the torso frame, metres.

    ``q_rad``: ``(..., 4)`` = ShoulderPitch, ShoulderRoll, ElbowYaw, ElbowRoll. Returns two
    ``(..., 3)`` arrays.
    """
    q_rad = np.asarray(q_rad, dtype=np.float64)
    r_shoulder = _rot_y(q_rad[..., 0]) @ _rot_z(q_rad[..., 1])
    elbow = arm.shoulder_torso_m + r_shoulder @ arm.elbow_offset_m
    r_forearm = r_shoulder @ _rot_x(q_rad[..., 2]) @ _rot_z(q_rad[..., 3])
    wrist_to_hand = _rot_x(np.full(q_rad.shape[:-1], wrist_yaw_rad)) @ np.array(
        [HAND_OFFSET_X_M, 0.0, -HAND_OFFSET_Z_M]
    )
    forearm = np.array([LOWER_ARM_LENGTH_M, 0.0, 0.0]) + wrist_to_hand
    hand = elbow + (r_forearm @ forearm[..., :, None])[..., 0]
    return elbow, hand


def arm_jacobians(
    arm: ArmGeometry, q_rad: np.ndarray, *, wrist_yaw_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Elbow, hand ``(n, 3)`` and their Jacobians ``(n, 3, 4)`` w.r.t. the four arm joints.

    Geometric Jacobian of revolute joints: column ``j`` is ``axis_j × (point - origin_j)``.
    """
    q_rad = np.asarray(q_rad, dtype=np.float64)
    ry = _rot_y(q_rad[:, 0])
    r_shoulder = ry @ _rot_z(q_rad[:, 1])
    shoulder = arm.shoulder_torso_m
    elbow = shoulder + r_shoulder @ arm.elbow_offset_m
    r_yaw = r_shoulder @ _rot_x(q_rad[:, 2])
    r_forearm = r_yaw @ _rot_z(q_rad[:, 3])
    forearm = np.array([LOWER_ARM_LENGTH_M, 0.0, 0.0]) + _rot_x(np.array(wrist_yaw_rad)) @ np.array(
        [HAND_OFFSET_X_M, 0.0, -HAND_OFFSET_Z_M]
    )
    hand = elbow + r_forearm @ forearm
    axes = (
        np.broadcast_to(np.array([0.0, 1.0, 0.0]), elbow.shape),
        ry[:, :, 2],
        r_shoulder[:, :, 0],
        r_yaw[:, :, 2],
    )
    origins = (shoulder, shoulder, elbow, elbow)
    jac_h = np.stack([_cross(a, hand - o) for a, o in zip(axes, origins, strict=True)], axis=2)
    jac_e = np.stack(
        [_cross(axes[0], elbow - shoulder), _cross(axes[1], elbow - shoulder)]
        + [np.zeros_like(elbow)] * 2,
        axis=2,
    )
    return elbow, hand, jac_e, jac_h


# ---------------------------------------------------------------------------------------------
# URDF: our own primitive-shape NAO, generated from the constants above so the simulation, the
# 3D view and the inverse kinematics share one geometry.


def _inertial(mass_kg: float, size_m: float = 0.05) -> str:
    # A solid-sphere-ish inertia: the simulation is position-controlled, so only plausibility
    # matters here, not Aldebaran's exact inertia tensors.
    i = 0.4 * mass_kg * (size_m / 2) ** 2
    return (
        f'<inertial><mass value="{mass_kg}"/><origin xyz="0 0 0"/>'
        f'<inertia ixx="{i:.3g}" ixy="0" ixz="0" iyy="{i:.3g}" iyz="0" izz="{i:.3g}"/></inertial>'
    )


def _visual(geometry: str, xyz: str = "0 0 0", rpy: str = "0 0 0", material: str = "white") -> str:
    return (
        f'<visual><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{geometry}</geometry>'
        f'<material name="{material}"/></visual>'
    )


def _link(name: str, mass_kg: float, *visuals: str) -> str:
    return f'<link name="{name}">{_inertial(mass_kg)}{"".join(visuals)}</link>'


def _joint(name: str, parent: str, child: str, xyz: str, axis: str | None) -> str:
    if axis is None:
        return (
            f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="0 0 0"/></joint>'
        )
    lo, hi, vel = JOINT_LIMITS[name]
    return (
        f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="{axis}"/>'
        f'<limit lower="{lo:.6f}" upper="{hi:.6f}" velocity="{vel}" effort="5.0"/></joint>'
    )


def _arm_urdf(arm: ArmGeometry) -> list[str]:
    p, s = arm.prefix, arm.side
    lower = LOWER_ARM_LENGTH_M
    cyl_x = "0 1.5708 0"  # a URDF cylinder runs along z; turn it onto the link's x axis
    return [
        _joint(f"{p}ShoulderPitch", "torso", f"{p}Shoulder", f"0 {s * SHOULDER_OFFSET_Y_M} {SHOULDER_OFFSET_Z_M}", "0 1 0"),
        _link(f"{p}Shoulder", 0.09304, _visual('<sphere radius="0.03"/>', material="orange")),
        _joint(f"{p}ShoulderRoll", f"{p}Shoulder", f"{p}Bicep", "0 0 0", "0 0 1"),
        _link(
            f"{p}Bicep",
            0.15777,
            _visual('<cylinder radius="0.024" length="0.09"/>', xyz=f"0.05 {s * 0.0075} 0", rpy=cyl_x),
        ),
        _joint(f"{p}ElbowYaw", f"{p}Bicep", f"{p}Elbow", f"{UPPER_ARM_LENGTH_M} {s * ELBOW_OFFSET_Y_M} 0", "1 0 0"),
        _link(f"{p}Elbow", 0.06483, _visual('<sphere radius="0.022"/>', material="grey")),
        _joint(f"{p}ElbowRoll", f"{p}Elbow", f"{p}ForeArm", "0 0 0", "0 0 1"),
        _link(
            f"{p}ForeArm",
            0.07761,
            _visual('<cylinder radius="0.02" length="0.05"/>', xyz=f"{lower / 2} 0 0", rpy=cyl_x),
        ),
        _joint(f"{p}WristYaw", f"{p}ForeArm", f"{p.lower()}_wrist", f"{lower} 0 0", "1 0 0"),
        _link(
            f"{p.lower()}_wrist",
            0.18533,
            _visual('<box size="0.06 0.035 0.03"/>', xyz=f"0.03 0 {-HAND_OFFSET_Z_M / 2}", material="orange"),
        ),
        _joint(f"{p}Gripper", f"{p.lower()}_wrist", f"{p.lower()}_gripper", f"{HAND_OFFSET_X_M} 0 {-HAND_OFFSET_Z_M}", None),
        _link(f"{p.lower()}_gripper", 0.001),
    ]  # fmt: skip


def nao_urdf() -> str:
    """The project's NAO V6 URDF (arms and head actuated, legs fixed and straight)."""
    legs: list[str] = []
    for p, s in (("L", 1), ("R", -1)):
        legs += [
            _joint(
                f"{p}Hip", "torso", f"{p}Leg", f"0 {s * HIP_OFFSET_Y_M} {-HIP_OFFSET_Z_M}", None
            ),
            _link(
                f"{p}Leg",
                1.0,
                _visual(
                    f'<box size="0.07 0.07 {THIGH_LENGTH_M + TIBIA_LENGTH_M:.4f}"/>',
                    xyz=f"0 0 {-(THIGH_LENGTH_M + TIBIA_LENGTH_M) / 2:.4f}",
                ),
                _visual(
                    f'<box size="0.15 0.08 {FOOT_HEIGHT_M}"/>',
                    xyz=f"0.02 0 {-(THIGH_LENGTH_M + TIBIA_LENGTH_M + FOOT_HEIGHT_M / 2):.4f}",
                    material="grey",
                ),
            ),
        ]
    parts = [
        '<?xml version="1.0"?>',
        "<!-- Generated by robot_bridge.kinematics.nao_urdf() from the NAO V6 numbers cited there"
        " (Aldebaran NAO V6 links/joints documentation); primitive shapes, not Aldebaran meshes."
        " Regenerate with: python -m robot_bridge.kinematics -->",
        '<robot name="nao_v6_tlfd">',
        '<material name="white"><color rgba="0.93 0.93 0.93 1"/></material>',
        '<material name="grey"><color rgba="0.45 0.47 0.5 1"/></material>',
        '<material name="orange"><color rgba="0.95 0.55 0.15 1"/></material>',
        '<material name="black"><color rgba="0.1 0.1 0.12 1"/></material>',
        _link(
            "torso",
            1.05,
            _visual('<box size="0.10 0.15 0.17"/>', xyz="-0.005 0 0.03"),
            _visual('<cylinder radius="0.035" length="0.04"/>', xyz="0.035 0 0.02", rpy="0 1.5708 0", material="grey"),
        ),
        _joint("HeadYaw", "torso", "Neck", f"0 0 {NECK_OFFSET_Z_M}", "0 0 1"),
        _link("Neck", 0.07842, _visual('<cylinder radius="0.02" length="0.03"/>', xyz="0 0 -0.012", material="grey")),
        _joint("HeadPitch", "Neck", "Head", "0 0 0", "0 1 0"),
        _link(
            "Head",
            0.60533,
            _visual('<sphere radius="0.065"/>', xyz="0 0 0.058"),
            _visual('<box size="0.01 0.09 0.025"/>', xyz="0.062 0 0.06", material="black"),
        ),
        *_arm_urdf(LEFT),
        *_arm_urdf(RIGHT),
        *legs,
        "</robot>",
    ]  # fmt: skip
    return "\n".join(parts) + "\n"


ASSET_URDF_PATH = Path(__file__).resolve().parent / "assets" / "nao_v6.urdf"


def urdf_path() -> Path:
    """Path of the shipped URDF asset (written by ``python -m robot_bridge.kinematics``)."""
    return ASSET_URDF_PATH


if __name__ == "__main__":
    ASSET_URDF_PATH.parent.mkdir(parents=True, exist_ok=True)
    ASSET_URDF_PATH.write_text(nao_urdf())
    print(ASSET_URDF_PATH)
