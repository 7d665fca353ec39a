"""The YuMi IRB 14000 robot description: the one table both kinematic models are built from.

Every number here is transcribed from the BSD-3-Clause YuMi URDF (OrebroUniversity/yumi,
``yumi_description/urdf/yumi.urdf``, Copyright 2016 Robert Krug & Todor Stoyanov). URDF
conventions: a joint origin is the parent-link → joint frame transform, ``rpy`` is fixed-axis
X-Y-Z (R = Rz(yaw)·Ry(pitch)·Rx(roll)), lengths in metres, angles in radians. Nothing in
rtdom reads the URDF or any external file at run time; the MuJoCo model
(:mod:`rtdom.hal.scene`) and the pinocchio model (:mod:`rtdom.motion.kinematics`) are both
generated from :data:`YUMI` through :func:`urdf_xml` and :func:`mjcf_robot_xml`.

Joint naming and ordering
-------------------------
ABB numbers the seven arm joints 1, 2, 7, 3, 4, 5, 6 in physical order from the body
(joint 7 is the "arm angle", third from the body). rtdom names them ``left/joint_1`` …
``left/joint_7`` and ``right/…`` in ABB numbering, and **every per-arm joint vector in
rtdom's API is ordered by ABB number** (joint_1, …, joint_7), so EGM's mapping is a slice:
``q[0:6]`` travels in ``joints`` and ``q[6]`` in ``externalJoints[0]``. The physical chain
order is internal to the model builders; :data:`CHAIN_ORDER` maps between the two.

Frames
------
``{arm}/flange`` is the link-7 frame (the frame of ABB joint 6's child link).
``{arm}/tcp`` is the gripper point that holds the object: the gripper base (7 mm along the
flange z axis, turned π about z) plus :data:`TCP_OFFSET_M` along z, between the fingertips.
Links are named after the joint that moves them: ``{arm}/link_7`` is the third link from the
body (below the arm-angle joint 7), and the flange is on ``{arm}/link_6``.

The robot base frame ``yumi_base_link`` sits :data:`BASE_HEIGHT_M` above the world origin
in the URDF; the world places the base frame on the table (see :mod:`rtdom.hal.scene`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ARMS: tuple[str, str] = ("left", "right")
N_ARM_JOINTS = 7
#: Measured joints may read this far beyond a joint limit and still be a YuMi pose [rad]
#: (2 deg): room for calibration offsets and a small overshoot of a real arm at a limit, and
#: for MuJoCo's soft joint limits, while anything wild (1e9 deg, a wrapped angle) is not.
#: One number for every place that checks measured joints: the EGM wire, the sim backend,
#: the daemon's servo link and the loop (a reading one of them accepts, none refuses).
FEEDBACK_LIMIT_MARGIN_RAD = math.radians(2.0)

#: ABB joint numbers in physical order from the body (index into the ABB-ordered vector is
#: ``number - 1``).
CHAIN_ORDER: tuple[int, ...] = (1, 2, 7, 3, 4, 5, 6)
#: ``q_chain = q_abb[ABB_TO_CHAIN]`` reorders an ABB-ordered vector into chain order.
ABB_TO_CHAIN: np.ndarray = np.array([n - 1 for n in CHAIN_ORDER], dtype=np.intp)
#: ``q_abb = q_chain[CHAIN_TO_ABB]`` reorders a chain-ordered vector into ABB order.
CHAIN_TO_ABB: np.ndarray = np.argsort(ABB_TO_CHAIN).astype(np.intp)

#: Height of ``yumi_base_link`` above the URDF world frame [m] (URDF ``world_joint``).
BASE_HEIGHT_M = 0.1
#: Gripper base offset from the flange along flange z [m], turned π about z.
GRIPPER_BASE_Z_M = 0.007
#: TCP offset from the gripper base along its z axis [m]: finger joint origin (0.0837 m)
#: plus 0.02 m to the middle of the fingertip pads, where the object is held.
TCP_OFFSET_M = 0.0837 + 0.02


@dataclass(frozen=True)
class JointSpec:
    """One revolute arm joint: origin in the parent link frame, axis in the joint frame."""

    name: str  # rtdom name, e.g. "left/joint_7"
    abb_number: int  # 1..7
    xyz_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    effort_nm: float


@dataclass(frozen=True)
class ArmSpec:
    """One YuMi arm: its seven joints in chain (physical) order."""

    name: str  # "left" | "right"
    joints: tuple[JointSpec, ...]

    def joint_names(self) -> list[str]:
        """Joint names in ABB order (joint_1 … joint_7)."""
        return [f"{self.name}/joint_{n}" for n in range(1, N_ARM_JOINTS + 1)]

    def by_abb(self, number: int) -> JointSpec:
        return next(j for j in self.joints if j.abb_number == number)

    @property
    def lower_rad(self) -> np.ndarray:
        """Lower joint limits in ABB order [rad]."""
        return np.array([self.by_abb(n).lower_rad for n in range(1, 8)])

    @property
    def upper_rad(self) -> np.ndarray:
        """Upper joint limits in ABB order [rad]."""
        return np.array([self.by_abb(n).upper_rad for n in range(1, 8)])

    @property
    def velocity_rad_s(self) -> np.ndarray:
        """Joint velocity limits in ABB order [rad/s]."""
        return np.array([self.by_abb(n).velocity_rad_s for n in range(1, 8)])


@dataclass(frozen=True)
class RobotSpec:
    name: str
    arms: dict[str, ArmSpec]
    #: body → joint_1 origin per arm (xyz [m], rpy [rad]), from the URDF.
    base_xyz_m: float = BASE_HEIGHT_M

    def arm(self, name: str) -> ArmSpec:
        try:
            return self.arms[name]
        except KeyError:
            raise KeyError(f"unknown arm {name!r}; valid arms: {', '.join(self.arms)}") from None


_HALF_PI = 1.57079632679
# (abb number, xyz, rpy, lower, upper, velocity) after joint_1, identical for both arms.
_DISTAL: tuple[tuple[int, tuple[float, ...], tuple[float, ...], float, float, float], ...] = (
    (2, (0.03, 0.0, 0.1), (_HALF_PI, 0.0, 0.0), -2.50454747661, 0.759218224618, 3.14159265359),
    (7, (-0.03, 0.17283, 0.0), (-_HALF_PI, 0.0, 0.0), -2.94087978961, 2.94087978961, 3.14159265359),
    (3, (-0.04188, 0.0, 0.07873), (_HALF_PI, -_HALF_PI, 0.0), -2.15548162621, 1.3962634016,
     3.14159265359),
    (4, (0.0405, 0.16461, 0.0), (-_HALF_PI, 0.0, 0.0), -5.06145483078, 5.06145483078, 6.98131700798),
    (5, (-0.027, 0.0, 0.10039), (_HALF_PI, 0.0, 0.0), -1.53588974176, 2.40855436775, 6.98131700798),
    (6, (0.027, 0.029, 0.0), (-_HALF_PI, 0.0, 0.0), -3.99680398707, 3.99680398707, 6.98131700798),
)  # fmt: skip
_J1_ORIGIN = {
    "left": ((0.05355, 0.0725, 0.41492), (0.9781, -0.5716, 2.318)),
    "right": ((0.05355, -0.0725, 0.41492), (-0.9795, -0.5682, -2.3155)),
}
_J1_LIMITS = (-2.94087978961, 2.94087978961, 3.14159265359)


def _build_arm(arm: str) -> ArmSpec:
    xyz, rpy = _J1_ORIGIN[arm]
    joints = [
        JointSpec(f"{arm}/joint_1", 1, xyz, rpy, (0.0, 0.0, 1.0), *_J1_LIMITS, 300.0)  # type: ignore[arg-type]
    ]
    for number, jxyz, jrpy, lo, hi, vel in _DISTAL:
        joints.append(
            JointSpec(
                f"{arm}/joint_{number}",
                number,
                jxyz,  # type: ignore[arg-type]
                jrpy,  # type: ignore[arg-type]
                (0.0, 0.0, 1.0),
                lo,
                hi,
                vel,
                300.0,
            )
        )
    return ArmSpec(arm, tuple(joints))


#: The robot description. Link masses (URDF): body 15 kg, each arm link 2 kg, gripper 0.2 kg.
YUMI = RobotSpec("yumi", {arm: _build_arm(arm) for arm in ARMS})
LINK_MASS_KG = 2.0
BODY_MASS_KG = 15.0
GRIPPER_MASS_KG = 0.2


# --------------------------------------------------------------------------- transforms
def rpy_to_matrix(rpy: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw [rad] → rotation matrix R = Rz(y)·Ry(p)·Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z), w ≥ 0 (MuJoCo's convention)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


def homogeneous(R: np.ndarray, p: np.ndarray | tuple[float, ...]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def flange_to_tcp() -> np.ndarray:
    """T_flange_tcp: the fixed transform from ``{arm}/flange`` to ``{arm}/tcp`` (4×4, m)."""
    return homogeneous(rot_z(np.pi), (0.0, 0.0, GRIPPER_BASE_Z_M + TCP_OFFSET_M))


def compose_flange_pose(arm: str, q_abb_rad: np.ndarray, spec: RobotSpec = YUMI) -> np.ndarray:
    """T_base_flange by composing the table's transforms directly (reference FK, 4×4).

    ``q_abb_rad`` is the arm's joint vector in ABB order [rad]; the result is in the robot
    base frame ``yumi_base_link`` [m]. This is the ground truth that the pinocchio and MuJoCo
    models are tested against.
    """
    q = np.asarray(q_abb_rad, dtype=float)
    T = np.eye(4)
    for joint in spec.arm(arm).joints:
        T = T @ homogeneous(rpy_to_matrix(joint.rpy_rad), joint.xyz_m)
        axis = np.asarray(joint.axis)
        angle = q[joint.abb_number - 1]
        T = T @ homogeneous(_axis_angle(axis, angle), (0.0, 0.0, 0.0))
    return T


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


# --------------------------------------------------------------------------- export
def _fmt(v: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def _link_capsule(joint_next: JointSpec | None) -> tuple[np.ndarray, float]:
    """Segment end for a link's capsule: the next joint's origin, or a short stub."""
    if joint_next is None:
        return np.array([0.0, 0.0, 0.02]), 0.03
    return np.asarray(joint_next.xyz_m, dtype=float), 0.04


def urdf_xml(spec: RobotSpec = YUMI) -> str:
    """The robot description as URDF (kinematics, limits, simple capsule-like geometry).

    Frames ``{arm}/flange`` and ``{arm}/tcp`` are links attached by fixed joints; the
    grippers' finger joints are omitted (rtdom holds the object by the TCP point).
    """
    out = ['<?xml version="1.0"?>', f'<robot name="{spec.name}">', '  <link name="world"/>']
    out.append(
        '  <link name="yumi_base_link"/>\n'
        '  <joint name="world_joint" type="fixed"><parent link="world"/>'
        f'<child link="yumi_base_link"/><origin xyz="0 0 {spec.base_xyz_m}" rpy="0 0 0"/>'
        "</joint>"
    )
    out.append(
        f'  <link name="yumi_body"><inertial><mass value="{BODY_MASS_KG}"/>'
        '<origin xyz="0 0 0"/><inertia ixx="0.6" iyy="0.5" izz="0.3" ixy="0" ixz="0" iyz="0"/>'
        '</inertial><visual><origin xyz="0 0 0.2"/><geometry><box size="0.3 0.4 0.4"/></geometry>'
        "</visual></link>"
    )
    out.append(
        '  <joint name="yumi_base_link_to_body" type="fixed"><parent link="yumi_base_link"/>'
        '<child link="yumi_body"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>'
    )
    for arm in spec.arms.values():
        parent = "yumi_body"
        for idx, j in enumerate(arm.joints):
            link = f"{arm.name}/link_{j.abb_number}"
            nxt = arm.joints[idx + 1] if idx + 1 < len(arm.joints) else None
            end, _radius = _link_capsule(nxt)
            length = float(np.linalg.norm(end))
            out.append(
                f'  <link name="{link}"><inertial><mass value="{LINK_MASS_KG}"/>'
                f'<origin xyz="{_fmt(end / 2)}"/>'
                '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'
                f'<visual><origin xyz="{_fmt(end / 2)}"/><geometry><sphere radius="{max(length / 2, 0.03):.4f}"/>'
                "</geometry></visual></link>"
            )
            out.append(
                f'  <joint name="{j.name}" type="revolute"><parent link="{parent}"/>'
                f'<child link="{link}"/><origin xyz="{_fmt(j.xyz_m)}" rpy="{_fmt(j.rpy_rad)}"/>'
                f'<axis xyz="{_fmt(j.axis)}"/><limit lower="{j.lower_rad:.12g}" '
                f'upper="{j.upper_rad:.12g}" velocity="{j.velocity_rad_s:.12g}" '
                f'effort="{j.effort_nm:.12g}"/></joint>'
            )
            parent = link
        T = flange_to_tcp()
        out.append(f'  <link name="{arm.name}/flange"/>')
        out.append(
            f'  <joint name="{arm.name}/flange_joint" type="fixed"><parent link="{parent}"/>'
            f'<child link="{arm.name}/flange"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>'
        )
        out.append(
            f'  <link name="{arm.name}/tcp"><inertial><mass value="{GRIPPER_MASS_KG}"/>'
            '<origin xyz="0 0 0"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/>'
            "</inertial></link>"
        )
        out.append(
            f'  <joint name="{arm.name}/tcp_joint" type="fixed"><parent link="{arm.name}/flange"/>'
            f'<child link="{arm.name}/tcp"/><origin xyz="{_fmt(T[:3, 3])}" rpy="0 0 {np.pi:.12g}"/>'
            "</joint>"
        )
    out.append("</robot>")
    return "\n".join(out) + "\n"


def mjcf_robot_xml(
    spec: RobotSpec = YUMI,
    *,
    base_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    kp: float = 400.0,
    damping: float = 8.0,
    armature: float = 0.1,
) -> tuple[str, str]:
    """The robot as MJCF fragments: (worldbody XML, actuator XML).

    The worldbody fragment is one body ``yumi_base_link`` at ``base_pos_m`` in the world
    frame with both arms below it; bodies are named like the URDF links, joints
    ``{arm}/joint_{n}``, and sites ``{arm}/flange`` and ``{arm}/tcp``. The actuator fragment
    has one position actuator per joint (name = joint name, ``ctrlrange`` = joint limits,
    gain ``kp`` [N·m/rad]). Geometry is capsules between joint origins.

    Angles (hinge ``range``, ``ctrlrange``) are written in radians: the enclosing MJCF must
    declare ``<compiler angle="radian"/>``, or MuJoCo reads them as degrees.
    """
    body: list[str] = [
        f'<body name="yumi_base_link" pos="{_fmt(base_pos_m)}">',
        '  <body name="yumi_body">',
        f'    <inertial pos="0 0 0.15" mass="{BODY_MASS_KG}" diaginertia="0.6 0.5 0.3"/>',
        '    <geom name="yumi_body_geom" type="box" pos="-0.05 0 0.2" size="0.12 0.18 0.2" '
        'rgba="0.75 0.75 0.78 1" contype="0" conaffinity="0"/>',
    ]
    actuators: list[str] = []
    for arm in spec.arms.values():
        depth = 0
        for idx, j in enumerate(arm.joints):
            nxt = arm.joints[idx + 1] if idx + 1 < len(arm.joints) else None
            end, radius = _link_capsule(nxt)
            quat = matrix_to_quat_wxyz(rpy_to_matrix(j.rpy_rad))
            ind = "    " + "  " * depth
            body.append(
                f'{ind}<body name="{arm.name}/link_{j.abb_number}" pos="{_fmt(j.xyz_m)}" '
                f'quat="{_fmt(quat)}">'
            )
            body.append(
                f'{ind}  <inertial pos="{_fmt(end / 2)}" mass="{LINK_MASS_KG}" '
                'diaginertia="0.01 0.01 0.01"/>'
            )
            body.append(
                f'{ind}  <joint name="{j.name}" type="hinge" axis="{_fmt(j.axis)}" '
                f'range="{j.lower_rad:.12g} {j.upper_rad:.12g}" limited="true" '
                f'damping="{damping}" armature="{armature}"/>'
            )
            if float(np.linalg.norm(end)) > 1e-6:
                body.append(
                    f'{ind}  <geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="{radius * 0.8:.4f}" '
                    'rgba="0.85 0.85 0.88 1" contype="0" conaffinity="0"/>'
                )
            actuators.append(
                f'<position name="{j.name}" joint="{j.name}" kp="{kp}" '
                f'ctrlrange="{j.lower_rad:.12g} {j.upper_rad:.12g}" ctrllimited="true"/>'
            )
            depth += 1
        ind = "    " + "  " * depth
        T = flange_to_tcp()
        quat_tcp = matrix_to_quat_wxyz(T[:3, :3])
        body.append(f'{ind}<site name="{arm.name}/flange" pos="0 0 0" size="0.005"/>')
        body.append(
            f'{ind}<body name="{arm.name}/gripper" pos="0 0 {GRIPPER_BASE_Z_M}" quat="0 0 0 1">'
        )
        body.append(
            f'{ind}  <inertial pos="0 0 0.04" mass="{GRIPPER_MASS_KG}" diaginertia="1e-4 1e-4 1e-4"/>'
        )
        body.append(
            f'{ind}  <geom type="box" pos="0 0 0.04" size="0.02 0.035 0.04" rgba="0.2 0.2 0.22 1" '
            'contype="0" conaffinity="0"/>'
        )
        body.append(
            f'{ind}  <geom type="box" pos="0 0.008 {TCP_OFFSET_M - 0.01:.4f}" size="0.008 0.004 0.02" '
            'rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>'
        )
        body.append(
            f'{ind}  <geom type="box" pos="0 -0.008 {TCP_OFFSET_M - 0.01:.4f}" size="0.008 0.004 0.02" '
            'rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>'
        )
        body.append(f"{ind}</body>")
        body.append(
            f'{ind}<site name="{arm.name}/tcp" pos="{_fmt(T[:3, 3])}" quat="{_fmt(quat_tcp)}" '
            'size="0.006" rgba="1 0.2 0.2 1"/>'
        )
        for d in range(depth - 1, -1, -1):
            body.append("    " + "  " * d + "</body>")
    body.append("  </body>")
    body.append("</body>")
    return "\n".join(body), "\n".join(actuators)
