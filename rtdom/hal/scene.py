"""The MJCF scene of the simulated world: table, YuMi, one deformable object, human, camera.

:func:`build_scene_xml` returns one complete, self-contained MJCF document (compile it with
``mujoco.MjModel.from_xml_string``); :func:`scene_layout` returns the same layout as plain
numbers (no MuJoCo) for the world and for tests. Both are pure functions of the
:class:`~rtdom.world.config.WorldConfig`.

Frames and layout (all [m], [rad])
----------------------------------
- **World frame**: z up, origin on the table top (the table top is the plane z = 0), x pointing
  away from the robot across the table, y to the robot's left.
- **Robot base** ``yumi_base_link`` stands on the table at ``cfg.robot_base_pos_m`` (default the
  world origin), axes parallel to the world's: ``T_world_base`` is a pure translation. The
  YuMi's body occupies x ∈ [−0.17, 0.07] of the base frame; its arms reach forward (+x).
- **Home**: at :data:`HOME_Q_RAD` the TCPs are at :data:`HOME_TCP_POS_BASE_M` (0.40, ±0.15,
  0.20) in the base frame, 0.30 m apart, with the tool z axis pointing down
  (:data:`HOME_TCP_RPY_BASE_RAD` = (π, 0, 0), the IK's default orientation). Found offline by
  least squares on :func:`~rtdom.motion.description.compose_flange_pose` ·
  :func:`~rtdom.motion.description.flange_to_tcp` maximising the smallest joint-limit margin
  (0.71 rad, joint_3); ``tests/hal/test_scene.py`` checks the numbers against the FK.
- **Object frame** (:mod:`rtdom.world.objects`): origin at the left TCP's home position, x
  toward the right TCP (world −y), z up, y = z × x away from the robot (world +x). Every object
  rests flat (or straight) at the TCP height, 0.20 m above the table: the cloth spans world
  x ∈ [0.40, 0.75], y ∈ [−0.15, 0.15]; the human's hands hold v2, v3 at x = 0.75. The table
  start is the exception (below): the cloth lies on the table at the lowered TCPs' height.
- **Camera** ``camera``: fixed at ``cfg.camera.pos_m`` looking at ``cfg.camera.lookat_m`` with
  the image's "up" toward world +z, vertical field of view ``cfg.camera.fovy_deg``. MuJoCo's
  camera frame is x right, y up, z backward; the world's ``T_world_camera`` converts to OpenCV.

Physics (why these settings)
----------------------------
- Arms: position actuators (``cfg.joint_kp``) with gravity compensation on every arm link
  (``gravcomp=1``), as the YuMi's own controller compensates gravity: without it the 2 kg
  links would sag a few hundredths of a radian below their targets and the TCP would miss the
  home grasp points by centimetres.
- Grasps: ``connect`` equality constraints between a site at the holder (the TCP, a clamp
  point beside it, or a human hand) and a site on the grasped vertex's body. Site semantics
  make the anchors independent of ``qpos0`` (the robot compiles at zero joint angles, the world
  resets it to home). ``solref = (max(5 ms, 2.5 dt), 1)`` and ``solimp = (0.99, 0.999, …)``
  keep a held vertex within ~1 mm of its holder under the cloth's tension; softer grasps let
  it trail by 3–5 mm.
- cloth, fabric: inextensible, no bending stiffness — flex edge equality constraints
  (``solref`` as the grasps, default ``solimp``: edge strain ≤ 4 % at the held corners) and a
  little edge damping, ``integrator="implicitfast"`` (edge damping and the joints' damping
  implicit) with the ``CG`` solver: 13×15 cloth, robot and four grasps take ≈ 3–4 ms of CPU
  per 33 ms control period (``rtdom.benchmarks.sim``); ``Newton`` on the same model takes
  about three times longer. MuJoCo 4.0 integrates flex elasticity only under ``discrete`` (it
  refuses ``young`` under implicit/implicitfast), and edge constraints make elasticity
  unnecessary for cloth.
- fabric, ``fabric_material`` "unstretchable" / "stretchable" / "drape" (the peg-in-hole tasks): an
  elastic shell with stretching and bending (:data:`FABRIC_MATERIALS`), ``integrator=
  "discrete"``, clamped corners. The limp fabric hangs 105 mm below the grasp line; edge
  equality constraints yield to the arms (17–18 mm of a 20 mm pull), so neither fabric uses
  them (measurements in :mod:`rtdom.tasks.peg_in_hole`). The pegs stand where
  :func:`~rtdom.world.objects.peg_positions_world` puts them (``peg_offset``).
- towel: 1-D discrete elastic rod (bending, ``young`` 2e5 Pa, radius 2 cm) with edge equality
  (rods have no stretching elasticity), ``integrator="discrete"``, ``CG``. Each end is clamped:
  the end vertex and its neighbour are both connected to the gripper, so turning a gripper
  bends the towel.
- sheet: 2-D shell with stretching and bending (``elastic2d="both"``, 1 GPa, 0.8 mm, a PET-like
  sheet), ``integrator="discrete"`` (the only integrator that takes flex elasticity
  implicitly), ``CG``; 9×7 vertices keep it ≈ 4 ms per control period. Corners clamped as the
  towel's ends.
- Solver: ``CG``, at most 50 iterations with tolerance 1e-6 (warm-started, it usually stops
  after a few); timestep exactly ``1 / cfg.physics_rate_hz`` (480 Hz default; 300 and 960 Hz
  were checked stable with the grasps within 2 mm).
- Contacts: the object's flex collides with the table and the pegs (no self-collision, but
  the table start's cloth collides with itself, and that world is solved by ``Newton``:
  see below); robot,
  markers and hands are visual only (``contype = conaffinity = 0``).
- Rendering: shadows off (``<quality shadowsize="0"/>``; with shadows a frame costs ~115 ms)
  and no multisampling (``offsamples="0"``): the resolved depth of a multisampled buffer is
  one sub-sample, 0.3–0.4 mm off the pixel centre on the tilted table, while single-sampled
  depth is exact at the pixel centre, and a 640×480 RGB-D frame drops from ≈ 12 ms to ≈ 4 ms.
  ``statistic extent = 1`` so ``znear`` (0.02) and ``zfar`` (20) are metres. Markers use an
  emissive material so their pixels keep their exact colour under any lighting.

The table start (``cfg.object_start = "table"``, the cloth only; the paper's benchmarks 4-6,
:mod:`rtdom.tasks.table_tasks`): the arms reset to :data:`HOME_Q_TABLE_RAD`, TCPs at
:data:`TABLE_TCP_POS_BASE_M` (5 mm above the table top, x = 0.30 m), and the cloth lies flat
on the table (x ∈ [0.30, 0.65]) with only its near corners v0, v1 in the grippers (no human).
Its ~1000 table contacts make the physics ≈ 26-37 ms of CPU per control period on the loaded
2-core machine (the in-air cloth ≈ 4-7 ms); ``CG`` leaves the lying cloth jittering at ≈ 4 mm/s where ``Newton`` settles it to
< 0.1 mm/s; flex self-collision (``selfcollide="auto"``) keeps a folded-over layer on top.
Measured by ``tools/table_cloth_probe.py``.

The scripted human's two mocap bodies ``human/hand_v2`` and ``human/hand_v3`` exist for the
cloth only; the other objects are held by the robot alone.

The calibration board (:class:`BoardMount`, only when a caller passes one: ``rtdom calibrate
camera``; never from a config file, so the default world never has it) is a thin box with the
ChArUco texture of :func:`rtdom.perception.charuco.board_texture`, visual only, fixed to the
holding arm's last link where :meth:`BoardMount.T_tcp_board` puts it. The texture is written
as a PNG into a folder the caller gives (a temporary one: nothing binary is in the repository)
and compiled into the model. The arms then hold the board instead of the object: the scene has
no grasp constraints and the object lies where it falls.

The occluder (``cfg.occluder.enabled``, off by default) is one mocap body
:data:`OCCLUDER_BODY` with an opaque grey box geom, visual only (``contype = conaffinity =
0``: it never touches the object or the robot); the world moves it along its scripted path
(:mod:`rtdom.world.occluder`). It is built out of view, at the path's start.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

# mujoco picks its GL backend when first imported; the world renders headless (EGL).
os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import mujoco
import numpy as np

from rtdom.motion.description import (
    ARMS,
    compose_flange_pose,
    flange_to_tcp,
    mjcf_robot_xml,
)
from rtdom.perception.charuco import board_texture
from rtdom.perception.config import CharucoBoardConfig
from rtdom.world.config import WorldConfig
from rtdom.world.objects import ObjectSpec, object_spec, peg_positions_world

__all__ = [
    "BOARD_GEOM",
    "CAMERA_NAME",
    "FABRIC_MATERIALS",
    "FabricMaterial",
    "HOME_Q_RAD",
    "HOME_Q_TABLE_RAD",
    "HOME_TCP_POS_BASE_M",
    "TABLE_TCP_POS_BASE_M",
    "HOME_TCP_RPY_BASE_RAD",
    "HUMAN_MOCAP_BODIES",
    "OCCLUDER_BODY",
    "TABLE_TOP_Z_M",
    "BoardMount",
    "GraspPoint",
    "SceneLayout",
    "build_scene_xml",
    "home_q_rad",
    "scene_layout",
    "vertex_body_name",
]

#: Height of the table top in the world frame [m] (the world's z = 0 plane).
TABLE_TOP_Z_M = 0.0
#: Table box half-sizes [m] and centre (x, y) in the world frame [m]: x ∈ [−0.25, 1.05].
_TABLE_HALF_M = (0.65, 0.75, 0.025)
_TABLE_CENTER_XY_M = (0.40, 0.0)

#: Home TCP positions in the robot base frame [m]: 0.30 m apart, in front of the body.
HOME_TCP_POS_BASE_M: dict[str, tuple[float, float, float]] = {
    "left": (0.40, 0.15, 0.20),
    "right": (0.40, -0.15, 0.20),
}
#: Home TCP orientation, base-frame roll-pitch-yaw [rad]: tool z axis pointing down.
HOME_TCP_RPY_BASE_RAD: tuple[float, float, float] = (math.pi, 0.0, 0.0)
#: Home joint configuration per arm, ABB order joint_1 … joint_7 [rad]. At these angles the
#: TCP is at HOME_TCP_POS_BASE_M with HOME_TCP_RPY_BASE_RAD (FK residual < 1e-9 m); smallest
#: margin to a joint limit 0.709 rad (joint_3, upper limit).
HOME_Q_RAD: dict[str, tuple[float, ...]] = {
    "left": (
        0.3877585347,
        -0.1943684315,
        0.6874128327,
        -1.5649821655,
        -0.2797383008,
        -1.2792263211,
        0.2342893972,
    ),
    "right": (
        -0.3891530786,
        -0.1942881811,
        0.6873378291,
        1.5646327476,
        -0.2803546591,
        1.2793121176,
        -0.2365148373,
    ),
}

#: The table start (``WorldConfig.object_start = "table"``): TCPs 5 mm above the table top,
#: 0.30 m apart, 0.10 m nearer the robot than at home (the YuMi reaches the table with the
#: tool pointing down up to x ≈ 0.62 m, so the cloth's 0.35 m must start near:
#: ``tools/table_cloth_probe.py``), tool z down as at home.
TABLE_TCP_POS_BASE_M: dict[str, tuple[float, float, float]] = {
    "left": (0.30, 0.15, 0.005),
    "right": (0.30, -0.15, 0.005),
}
#: Joint configuration per arm (ABB order [rad]) with the TCP at TABLE_TCP_POS_BASE_M and
#: HOME_TCP_RPY_BASE_RAD: the project's IK from 60 seeds around HOME_Q_RAD, polished by least
#: squares (FK residual < 1e-9 m), the one with the largest smallest joint-limit margin
#: (0.23 rad). ``tests/hal/test_table_world.py`` checks them against the FK.
HOME_Q_TABLE_RAD: dict[str, tuple[float, ...]] = {
    "left": (
        0.5104050004,
        0.5283644764,
        0.3879961644,
        -3.0475170502,
        0.3935899987,
        0.1127902376,
        0.3876285188,
    ),
    "right": (
        -0.5080649258,
        0.5296605654,
        0.3879224969,
        3.0426202389,
        0.3937259010,
        -0.1049414121,
        -0.3950543915,
    ),
}


def home_q_rad(cfg: WorldConfig) -> dict[str, tuple[float, ...]]:
    """The joint configuration a reset puts the arms in: :data:`HOME_Q_RAD`, or
    :data:`HOME_Q_TABLE_RAD` for ``cfg.object_start == "table"``."""
    return HOME_Q_TABLE_RAD if cfg.object_start == "table" else HOME_Q_RAD


CAMERA_NAME = "camera"
#: Holder name (world.objects) → mocap body of the scripted human.
HUMAN_MOCAP_BODIES: dict[str, str] = {"human_v2": "human/hand_v2", "human_v3": "human/hand_v3"}
_HAND_RADIUS_M = 0.03
#: The occluder's mocap body (and its geom).
OCCLUDER_BODY = "occluder"
_SITE_GROUP_HIDDEN = 5  # sites the camera must not see (grasp anchors)
#: The calibration board's geom (scenes built with a :class:`BoardMount` only).
BOARD_GEOM = "calibration_board"
_BOARD_THICKNESS_M = 0.003
#: Resolution of the board's texture [px/m]: 0.25 mm per texel, finer than a pixel at 0.3 m.
_BOARD_PX_PER_M = 4000.0


@dataclass(frozen=True)
class BoardMount:
    """A ChArUco ``board`` held by ``arm``'s gripper, ``hang_m`` [m] beyond the TCP.

    The mount of :class:`~rtdom.perception.config.CalibrationConfig`: the board lies in the
    TCP's x–z plane, its long side along the tool x axis, centred on the TCP's z axis, its
    top edge (the margin's outer edge) ``hang_m`` along tool z; the printed face looks along
    tool +y. :meth:`T_tcp_board` is that pose of the board frame of
    :mod:`rtdom.perception.charuco` (the truth a simulated calibration is checked against).
    """

    board: CharucoBoardConfig
    arm: str = "left"
    hang_m: float = 0.015

    def __post_init__(self) -> None:
        if self.arm not in ARMS:
            raise ValueError(f"arm: unknown arm {self.arm!r}; valid arms: {', '.join(ARMS)}")
        if not self.hang_m >= 0.0:
            raise ValueError(f"hang_m: must be >= 0 (got {self.hang_m!r})")

    def T_tcp_board(self) -> np.ndarray:
        """Pose of the board frame in the TCP frame (4×4 [m]): x_b = tool x, y_b = tool z,
        z_b = −tool y (into the board, away from the printed face)."""
        b = self.board
        T = np.eye(4)
        T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
        T[:3, 3] = (-0.5 * b.squares_x * b.square_m, 0.0, self.hang_m + b.margin_m)
        return T


@dataclass(frozen=True)
class GraspPoint:
    """One grasp of the built scene: vertex ``vertex`` of the object held by ``holder``.

    ``holder_site`` is the MJCF site the vertex is connected to (the TCP site, a clamp site on
    the gripper's link, or the human hand's site); ``vertex_site`` is on the vertex's body;
    ``rest_world_m`` is the vertex's rest position in the world frame [m].
    """

    name: str
    vertex: int
    holder: str
    primary: bool
    holder_site: str
    vertex_site: str
    rest_world_m: tuple[float, float, float]


@dataclass(frozen=True)
class SceneLayout:
    """Where everything is, in the world frame [m] (4×4 transforms, positions (3,))."""

    object: ObjectSpec
    T_world_base: np.ndarray
    T_world_object: np.ndarray
    T_world_tcp_home: dict[str, np.ndarray]
    points_world_m: np.ndarray
    grasps: tuple[GraspPoint, ...]
    has_human: bool
    integrator: str
    solver: str

    def human_rest_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest positions of the human's hands (v2, v3) in the world frame [m]."""
        if not self.has_human:
            raise ValueError(f"object {self.object.name!r} has no human")
        by = {g.holder: np.array(g.rest_world_m) for g in self.grasps}
        return by["human_v2"], by["human_v3"]


def vertex_body_name(object_name: str, vertex: int) -> str:
    """The MuJoCo body of vertex ``vertex`` (flexcomp naming ``<name>_<i>``)."""
    return f"{object_name}_{vertex}"


def _home_tcp_base(arm: str, q: dict[str, tuple[float, ...]] = HOME_Q_RAD) -> np.ndarray:
    return compose_flange_pose(arm, np.asarray(q[arm])) @ flange_to_tcp()


def scene_layout(cfg: WorldConfig) -> SceneLayout:
    """The scene's layout for ``cfg`` (pure numpy; see the module docstring for the frames)."""
    obj = object_spec(cfg.object, cfg.cloth_grid)
    if cfg.object_start == "table":  # the grippers hold the near corners; no human
        obj = dataclasses.replace(obj, grasps=tuple(g for g in obj.grasps if g.holder in ARMS))
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = cfg.robot_base_pos_m
    T_tcp = {arm: T_world_base @ _home_tcp_base(arm, home_q_rad(cfg)) for arm in ARMS}
    p_left, p_right = T_tcp["left"][:3, 3], T_tcp["right"][:3, 3]
    x = p_right - p_left
    x[2] = 0.0  # the home TCPs are level; keep the object frame exactly horizontal
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    T_world_object = np.eye(4)
    T_world_object[:3, :3] = np.column_stack([x, y, z])
    T_world_object[:3, 3] = p_left
    pts = obj.points_m @ T_world_object[:3, :3].T + T_world_object[:3, 3]
    grasps = []
    for g in obj.grasps:
        if g.holder in ARMS:
            holder_site = f"{g.holder}/tcp" if g.primary else f"{g.holder}/grasp_{g.name}"
        else:
            holder_site = HUMAN_MOCAP_BODIES[g.holder]
        grasps.append(
            GraspPoint(
                name=g.name,
                vertex=g.vertex,
                holder=g.holder,
                primary=g.primary,
                holder_site=holder_site,
                vertex_site=f"{obj.name}/grasp_{g.name}",
                rest_world_m=tuple(float(v) for v in pts[g.vertex]),  # type: ignore[arg-type]
            )
        )
    has_human = any(g.holder in HUMAN_MOCAP_BODIES for g in obj.grasps)
    edge_only = obj.name == "cloth" or (obj.name == "fabric" and cfg.fabric_material == "limp")
    integrator = "implicitfast" if edge_only else "discrete"
    return SceneLayout(
        object=obj,
        T_world_base=T_world_base,
        T_world_object=T_world_object,
        T_world_tcp_home=T_tcp,
        points_world_m=pts,
        grasps=tuple(grasps),
        has_human=has_human,
        integrator=integrator,
        # On the table 195 vertices make ~1000 contacts; CG leaves them jittering at ~4 mm/s,
        # Newton settles them (0.02 mm/s) and is no slower (tools/table_cloth_probe.py).
        solver="Newton" if cfg.object_start == "table" else "CG",
    )


@dataclass(frozen=True)
class FabricMaterial:
    """Flex physics of a peg-in-hole fabric (``WorldConfig.fabric_material``).

    An elastic shell with stretching and bending (``elastic2d="both"``): ``young_pa`` [Pa],
    ``poisson``, ``thickness_m`` [m] (the shell thickness in its stiffness, not the collision
    radius), ``damping_s`` [s] (MuJoCo's flex elasticity damping). MuJoCo takes one Young's
    modulus for both, so the in-plane stiffness E·t and the bending stiffness E·t³/12 are
    set through E and t together: both fabrics bend alike (E·t³/12 ≈ 0.068 N·m) and differ
    in stretch by 100× (E·t 1e5 against 900 N/m). Measurements: :mod:`rtdom.tasks.peg_in_hole`.
    """

    young_pa: float
    poisson: float
    thickness_m: float
    damping_s: float

    @property
    def stretch_n_per_m(self) -> float:
        """In-plane stiffness E·t [N/m]."""
        return self.young_pa * self.thickness_m

    @property
    def bending_n_m(self) -> float:
        """Bending stiffness E·t³/12 [N·m]."""
        return self.young_pa * self.thickness_m**3 / 12.0


#: The peg-in-hole fabrics (chosen and measured in :mod:`rtdom.tasks.peg_in_hole`).
FABRIC_MATERIALS: dict[str, FabricMaterial] = {
    "unstretchable": FabricMaterial(3.5e7, 0.3, 0.00285, 0.002),
    "stretchable": FabricMaterial(3.0e4, 0.3, 0.03, 0.002),
    # Unstretchable (E·t 1e5 N/m) with 8× less bending (8.3e-3 N·m): the fabric drapes.
    "drape": FabricMaterial(1.0e8, 0.3, 0.001, 0.002),
}


def _f(v: np.ndarray | tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _grasp_timeconst_s(cfg: WorldConfig) -> float:
    """Time constant of grasp and edge constraints [s]: stiff, but ≥ 2.5 physics steps."""
    return max(0.005, 2.5 * cfg.physics_dt_s)


def _camera_xyaxes(cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(cfg.camera.pos_m, dtype=float)
    forward = np.asarray(cfg.camera.lookat_m, dtype=float) - pos
    forward /= np.linalg.norm(forward)
    up_hint = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up_hint)
    if np.linalg.norm(right) < 1e-6:  # looking straight down or up: image up = world +x
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up


def _object_xml(layout: SceneLayout, cfg: WorldConfig) -> str:
    obj = layout.object
    tc = _grasp_timeconst_s(cfg)
    points = " ".join(_f(p) for p in layout.points_world_m)
    elements = " ".join(str(int(i)) for i in obj.elements.ravel())
    rgba = _f(obj.rgba)
    head = (
        f'<flexcomp name="{obj.name}" type="direct" dim="{obj.dim}" point="{points}" '
        f'element="{elements}" radius="{obj.radius_m}" mass="{obj.mass_kg}" rgba="{rgba}">'
    )
    # The cloth on the table folds onto itself: without self-collision a laid-over layer sinks
    # through the one below to the table (tools/table_cloth_probe.py).
    selfcollide = "auto" if cfg.object_start == "table" else "none"
    contact = f'<contact selfcollide="{selfcollide}" condim="3" friction="0.6"/>'
    if obj.name == "fabric" and cfg.fabric_material != "limp":
        m = FABRIC_MATERIALS[cfg.fabric_material]
        body = (
            f'<elasticity young="{m.young_pa:g}" poisson="{m.poisson:g}" '
            f'thickness="{m.thickness_m:g}" damping="{m.damping_s:g}" elastic2d="both"/>'
        )
    elif obj.name in ("cloth", "fabric"):
        body = (
            f'<edge equality="true" damping="0.002" solref="{tc:.6g} 1"/>'
            # A flat, inextensible cloth held at its corners: no elasticity (see module doc).
        )
    elif obj.name == "towel":
        body = (
            f'<edge equality="true" solref="{tc:.6g} 1"/>'
            '<elasticity young="2e5" poisson="0.3" damping="0.01"/>'
        )
    elif obj.name == "sheet":
        body = (
            '<elasticity young="1e9" poisson="0.3" thickness="0.0008" damping="0.002" '
            'elastic2d="both"/>'
        )
    else:  # pragma: no cover - object_spec already rejected unknown names
        raise ValueError(f"object: no physics for {obj.name!r}")
    return f"{head}{contact}{body}</flexcomp>"


def _base_xml(cfg: WorldConfig, layout: SceneLayout) -> str:
    robot_body, robot_act = mjcf_robot_xml(
        base_pos_m=tuple(float(v) for v in cfg.robot_base_pos_m),  # type: ignore[arg-type]
        kp=cfg.joint_kp,
    )
    cam = cfg.camera
    right, up = _camera_xyaxes(cfg)
    tx, ty, tz = _TABLE_HALF_M
    table = (
        f'<geom name="table" type="box" pos="{_TABLE_CENTER_XY_M[0]} {_TABLE_CENTER_XY_M[1]} '
        f'{TABLE_TOP_Z_M - tz}" size="{tx} {ty} {tz}" material="table" friction="0.6"/>'
    )
    floor_z = TABLE_TOP_Z_M - 0.75
    human = ""
    if layout.has_human:
        v2, v3 = layout.human_rest_m()
        for name, p in (("hand_v2", v2), ("hand_v3", v3)):
            human += (
                f'<body name="human/{name}" mocap="true" pos="{_f(p)}">'
                f'<site name="human/{name}" size="0.005" group="{_SITE_GROUP_HIDDEN}"/>'
                # The hand sphere sits behind the held corner (away from the robot) so it
                # does not cover the cloth's top surface.
                f'<geom name="human/{name}" type="sphere" size="{_HAND_RADIUS_M}" '
                f'pos="{_f(layout.T_world_object[:3, 1] * (_HAND_RADIUS_M + 0.005))}" '
                'rgba="0.85 0.65 0.55 1" contype="0" conaffinity="0" mass="0"/></body>'
            )
    pegs = ""
    peg_xy = peg_positions_world(layout.object, layout.T_world_object, cfg.peg_offset)
    for peg, p in zip(layout.object.pegs, peg_xy, strict=True):
        pegs += (
            f'<geom name="{peg.name}" type="cylinder" size="{peg.radius_m} {peg.height_m / 2}" '
            f'pos="{p[0]:.10g} {p[1]:.10g} {TABLE_TOP_Z_M + peg.height_m / 2:.10g}" '
            'rgba="0.25 0.25 0.28 1"/>'
        )
    occluder = ""
    if cfg.occluder.enabled:
        occ = cfg.occluder
        start = np.asarray(occ.centre_m) + np.array([0.0, occ.away_offset_m, 0.0])
        occluder = (
            f'<body name="{OCCLUDER_BODY}" mocap="true" pos="{_f(start)}">'
            f'<geom name="{OCCLUDER_BODY}" type="box" size="{_f(occ.half_size_m)}" '
            'rgba="0.55 0.55 0.58 1" contype="0" conaffinity="0" mass="0"/></body>'
        )
    dt = cfg.physics_dt_s
    return f"""<mujoco model="rtdom_{cfg.object}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.12g}" integrator="{layout.integrator}" solver="{layout.solver}"
          iterations="50" ls_iterations="20" tolerance="1e-6" cone="pyramidal"/>
  <statistic extent="1" center="0.4 0 0.2"/>
  <visual>
    <global offwidth="{max(cam.width_px, 640)}" offheight="{max(cam.height_px, 480)}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.02" zfar="20"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.25 0.25 0.25" specular="0 0 0"/>
  </visual>
  <asset>
    <material name="table" rgba="0.32 0.28 0.26 1" specular="0.1"/>
    <material name="floor" rgba="0.18 0.18 0.2 1" specular="0"/>
    <material name="marker" emission="1" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light name="top" directional="true" castshadow="false" pos="0.5 0 2" dir="0 0 -1"
           diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" pos="0 0 {floor_z}" size="3 3 0.1" material="floor"
          contype="0" conaffinity="0"/>
    {table}
    {pegs}
    <camera name="{CAMERA_NAME}" mode="fixed" pos="{_f(cam.pos_m)}" xyaxes="{_f(right)} {_f(up)}"
            fovy="{cam.fovy_deg}" resolution="{cam.width_px} {cam.height_px}"/>
    {robot_body}
    {human}
    {occluder}
    {_object_xml(layout, cfg)}
  </worldbody>
  <actuator>
    {robot_act}
  </actuator>
</mujoco>
"""


def build_spec(
    cfg: WorldConfig, board: BoardMount | None = None, texture_dir: str | Path | None = None
) -> tuple[mujoco.MjSpec, SceneLayout]:
    """The scene as an editable :class:`mujoco.MjSpec` plus its layout.

    The flexcomp is expanded by the parser, so its vertex bodies ``<name>_<i>`` exist here and
    receive the grasp sites, marker geoms and grasp equality constraints. With ``board`` the
    gripper holds a calibration board (module docstring) instead of the object; its texture
    PNG is written into ``texture_dir``, which must exist until the model is compiled.
    """
    if board is not None and texture_dir is None:
        raise ValueError("texture_dir: a scene with a board needs a folder for its texture")
    layout = scene_layout(cfg)
    spec = mujoco.MjSpec.from_string(_base_xml(cfg, layout))
    obj = layout.object
    for body in spec.bodies:
        if body.name.startswith(tuple(f"{arm}/" for arm in ARMS)):
            body.gravcomp = 1.0
    for marker in obj.markers:
        spec.body(vertex_body_name(obj.name, marker.vertex)).add_geom(
            name=f"marker/{marker.name}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[obj.marker_radius_m, 0.0, 0.0],
            rgba=list(marker.rgba),
            material="marker",
            contype=0,
            conaffinity=0,
            mass=0.0,
        )
    tc = _grasp_timeconst_s(cfg)
    for g in layout.grasps:
        spec.body(vertex_body_name(obj.name, g.vertex)).add_site(
            name=g.vertex_site, size=[0.003, 0.0, 0.0], group=_SITE_GROUP_HIDDEN
        )
        if g.holder in ARMS and not g.primary:
            # A clamp point: fixed beside the TCP at the vertex's rest offset in the TCP frame.
            tcp_site = spec.site(f"{g.holder}/tcp")
            T_world_tcp = layout.T_world_tcp_home[g.holder]
            offset_tcp = T_world_tcp[:3, :3].T @ (np.asarray(g.rest_world_m) - T_world_tcp[:3, 3])
            R_link_tcp = _quat_to_matrix(np.asarray(tcp_site.quat))
            tcp_site.parent.add_site(
                name=g.holder_site,
                pos=list(np.asarray(tcp_site.pos) + R_link_tcp @ offset_tcp),
                size=[0.003, 0.0, 0.0],
                group=_SITE_GROUP_HIDDEN,
            )
        if board is not None:
            continue  # the gripper holds the board, not the object
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_CONNECT,
            name=f"grasp/{g.name}",
            name1=g.holder_site,
            name2=g.vertex_site,
            objtype=mujoco.mjtObj.mjOBJ_SITE,
            solref=[tc, 1.0],
            solimp=[0.99, 0.999, 0.001, 0.5, 2.0],
        )
    if board is not None:
        _add_board(spec, board, Path(texture_dir).resolve())  # type: ignore[arg-type]
    return spec, layout


def _add_board(spec: mujoco.MjSpec, mount: BoardMount, texture_dir: Path) -> None:
    """The board's texture, material and geom on the holding arm's last link."""
    b = mount.board
    path = texture_dir / "charuco_board.png"
    # Seen from outside the box's -z face, MuJoCo's 2-D texture runs with the image's rows
    # along the geom's -y: pre-flip it top-bottom so the camera sees the board as printed,
    # in the board frame (a mirrored ChArUco board does not decode; tests/hal/
    # test_calibration_board.py checks the detected pose against the mount).
    if not cv2.imwrite(str(path), cv2.flip(board_texture(b, _BOARD_PX_PER_M), 0)):
        raise OSError(f"texture_dir: cannot write {path}")
    spec.add_texture(name=BOARD_GEOM, type=mujoco.mjtTexture.mjTEXTURE_2D, file=str(path))
    mat = spec.add_material(name=BOARD_GEOM)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = BOARD_GEOM
    mat.texuniform = False
    mat.texrepeat = [1.0, 1.0]
    # Matte and self-lit like the markers: black squares stay black, white stays white.
    mat.emission = 0.6
    mat.specular = 0.0
    mat.shininess = 0.0
    tcp = spec.site(f"{mount.arm}/tcp")
    T_link_tcp = np.eye(4)
    T_link_tcp[:3, :3] = _quat_to_matrix(np.asarray(tcp.quat))
    T_link_tcp[:3, 3] = tcp.pos
    w_m, h_m = b.size_m
    # Geom frame = board frame, moved to the board's centre and half a thickness behind the
    # printed face (the face is the box's -z side, at the board frame's z = 0).
    centre_board = np.array(
        [0.5 * b.squares_x * b.square_m, 0.5 * b.squares_y * b.square_m, 0.5 * _BOARD_THICKNESS_M]
    )
    T_link_board = T_link_tcp @ mount.T_tcp_board()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, T_link_board[:3, :3].ravel())
    tcp.parent.add_geom(
        name=BOARD_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * w_m, 0.5 * h_m, 0.5 * _BOARD_THICKNESS_M],
        pos=list(T_link_board[:3, :3] @ centre_board + T_link_board[:3, 3]),
        quat=list(quat),
        material=BOARD_GEOM,
        contype=0,
        conaffinity=0,
        mass=0.0,
    )


def _quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, quat_wxyz / np.linalg.norm(quat_wxyz))
    return m.reshape(3, 3)


def build_scene_xml(
    cfg: WorldConfig, board: BoardMount | None = None, texture_dir: str | Path | None = None
) -> str:
    """A complete MJCF document of the world for ``cfg`` (see the module docstring).

    The document is self-contained (no includes, no assets on disk): the flexcomp is written
    out as explicit vertex bodies and a flex, with the marker geoms, grasp sites and grasp
    ``connect`` constraints attached. ``mujoco.MjModel.from_xml_string`` compiles it. The one
    exception is a scene with a calibration ``board``: its texture is the PNG written into
    ``texture_dir`` (absolute path in the document), needed until the model is compiled.
    """
    spec, _ = build_spec(cfg, board, texture_dir)
    spec.compile()  # surfaces model errors here, with the spec's own message
    xml = str(spec.to_xml())
    # to_xml writes 6 significant digits; the physics step must be exact so that
    # substeps × timestep is the control period (no drift of the simulated clock).
    xml, n = re.subn(
        r'(<option\b[^>]*?\btimestep=")[^"]*(")', rf"\g<1>{cfg.physics_dt_s!r}\g<2>", xml, count=1
    )
    if n != 1:
        raise RuntimeError("build_scene_xml: no <option timestep> in the saved MJCF")
    return xml
