"""Config sections of the simulated world: physics, object, camera, scripted human, occluder.

They live with the world's facts rather than with the HAL that builds MuJoCo from them: they
say what the world *is* (which object, its grid, the rates, the camera, how the human moves),
the scripted human (:mod:`rtdom.world.human`) is configured by :class:`HumanConfig`, and
perception resolves the ``"auto"`` marker radius from :class:`WorldConfig` — neither needs
MuJoCo. Pure data (layer 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rtdom.schema import param

ObjectName = Literal["cloth", "towel", "sheet", "fabric"]
#: The fabric's material (the scene's physics for each: :mod:`rtdom.hal.scene`).
FabricMaterial = Literal["limp", "unstretchable", "stretchable", "drape"]
#: Where the object starts (:mod:`rtdom.hal.scene`): held between the grippers at 0.20 m, or
#: lying flat on the table with the grippers lowered onto its near corners.
ObjectStart = Literal["held", "table"]


@dataclass(frozen=True)
class CameraConfig:
    """The world's RGB-D camera (a RealSense-like 640×480 pinhole, looking at the object)."""

    width_px: int = param(640, "image width [px]", ge=16, le=4096)
    height_px: int = param(480, "image height [px]", ge=16, le=4096)
    fovy_deg: float = param(45.0, "vertical field of view [deg]", gt=1.0, lt=170.0)
    pos_m: tuple[float, float, float] = param(
        (0.98, 0.0, 0.80),
        "camera position in the world frame [m] (default: across the table, facing the robot)",
        length=3,
    )
    lookat_m: tuple[float, float, float] = param(
        (0.53, 0.0, 0.10), "point the optical axis passes through, world frame [m]", length=3
    )
    depth_max_m: float = param(3.0, "depth beyond this is reported invalid (0) [m]", gt=0.1)

    def validate(self) -> None:
        if self.pos_m == self.lookat_m:
            raise ValueError("lookat_m: must differ from pos_m")


@dataclass(frozen=True)
class HumanConfig:
    """The scripted "human" who holds cloth corners v2, v3 (paper, random-forest tasks)."""

    max_speed_m_s: float = param(
        0.08, "hand speed limit [m/s]; the paper requires < 0.1", gt=0.0, lt=0.1
    )
    max_separation_m: float = param(
        0.3, "upper bound on |v2 - v3| [m] (paper: 0.3)", gt=0.0, le=0.35
    )
    min_separation_m: float = param(0.05, "lower bound on |v2 - v3| [m] (paper: > 0)", gt=0.0)
    target_radius_m: float = param(
        0.08, "hand targets are sampled within this distance of the rest pose [m]", ge=0.0, le=0.3
    )
    dwell_s: float = param(1.0, "time a hand rests at a target before the next one [s]", ge=0.0)
    enabled: bool = param(True, "move the hands; false keeps them at rest")

    def validate(self) -> None:
        if self.min_separation_m >= self.max_separation_m:
            raise ValueError("min_separation_m: must be < max_separation_m")


@dataclass(frozen=True)
class OccluderConfig:
    """An opaque plate that slides between the camera and the object for part of an episode.

    It only blocks the view (no contact). Its path and timing (:mod:`rtdom.world.occluder`)
    are drawn per world seed; off by default (the occluded-sheet task turns it on).
    """

    enabled: bool = param(False, "put the occluder in the scene")
    centre_m: tuple[float, float, float] = param(
        (0.745, 0.0, 0.485),
        "world position [m] of the plate's centre when parked over the object's middle "
        "(default: halfway along the camera's ray to the sheet); it slides along world y",
        length=3,
    )
    half_size_m: tuple[float, float, float] = param(
        (0.005, 0.03, 0.1),
        "half sizes of the plate along world x, y, z [m] (default: 6 cm wide, 20 cm tall)",
        length=3,
        gt=0.0,
        le=0.5,
    )
    park_offset_m: float = param(
        0.0375,
        "lateral distance [m] of the parked plate from centre_m (toward the drawn side)",
        ge=0.0,
        le=0.5,
    )
    away_offset_m: float = param(
        0.3, "lateral distance [m] of the plate from centre_m when out of view", gt=0.0, le=2.0
    )
    speed_m_s: float = param(0.15, "sliding speed in and out [m/s]", gt=0.0, le=2.0)
    enter_s: tuple[float, float] = param(
        (0.3, 1.5),
        "interval the start of the slide-in is drawn from [s after reset]",
        length=2,
        ge=0.0,
    )
    dwell_s: tuple[float, float] = param(
        (1.0, 3.0), "interval the time parked is drawn from [s]", length=2, ge=0.0
    )

    def validate(self) -> None:
        if self.enter_s[0] > self.enter_s[1] or self.dwell_s[0] > self.dwell_s[1]:
            raise ValueError("enter_s, dwell_s: each interval must be (low, high) with low <= high")
        if self.park_offset_m >= self.away_offset_m:
            raise ValueError("park_offset_m: must be < away_offset_m")


@dataclass(frozen=True)
class WorldConfig:
    """The MuJoCo world: the YuMi on a table holding one deformable object."""

    object: ObjectName = param("cloth", "object held by the robot: cloth, towel, sheet, fabric")
    physics_rate_hz: float = param(
        480.0, "physics step rate [Hz] (step 1-4 ms)", ge=250.0, le=1000.0
    )
    control_rate_hz: float = param(30.0, "control (and camera) rate [Hz]", gt=0.0, le=250.0)
    seed: int = param(0, "seed of the scripted human and any world randomness", ge=0)
    cloth_grid: tuple[int, int] = param(
        (13, 15), "cloth vertices along its 0.30 m and 0.35 m edges", length=2, ge=5, le=60
    )
    fabric_material: FabricMaterial = param(
        "limp",
        "the fabric's material: limp (inextensible edges, no bending: hangs from its grasps), "
        "unstretchable (stiff elastic shell, E·t 1e5 N/m: peg-in-hole (d)), stretchable "
        "(soft elastic shell, E·t 900 N/m: peg-in-hole (e)); both shells bend alike; drape "
        "(E·t 1e5 N/m as unstretchable, 8× less bending: hangs 70 mm, peg_in_hole_drape)",
    )
    peg_offset: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0),
        "the fabric's pegs moved as a pair from their nominal place: (dx [m], dy [m], "
        "yaw [deg] about the pair's midpoint), world frame (peg-in-hole goals, per seed)",
        length=3,
        ge=-45.0,
        le=45.0,
    )
    object_start: ObjectStart = param(
        "held",
        "held: the object rests between the grippers at TCP height 0.20 m; table (cloth "
        "only): the cloth lies flat on the table, its near corners v0, v1 in the grippers, "
        "which reach down to it (the table tasks of rtdom.tasks.table_tasks)",
    )
    joint_kp: float = param(400.0, "position actuator gain of every arm joint [N·m/rad]", gt=0.0)
    robot_base_pos_m: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0),
        "robot base (yumi_base_link) position in the world frame [m]; the table top is z = 0",
        length=3,
        ge=-1.0,
        le=1.0,
    )
    settle_s: float = param(
        0.5,
        "simulated time reset() lets the object settle, human idle, before t = 0 [s]",
        ge=0.0,
        le=10.0,
    )
    camera: CameraConfig = param(CameraConfig(), "RGB-D camera")
    human: HumanConfig = param(HumanConfig(), "scripted human holding v2, v3")
    occluder: OccluderConfig = param(OccluderConfig(), "plate that hides part of the object")

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def substeps(self) -> int:
        """Physics steps per control period (validated to be an integer)."""
        return round(self.physics_rate_hz / self.control_rate_hz)

    def validate(self) -> None:
        if self.object_start == "table" and self.object != "cloth":
            raise ValueError(
                f"object_start: 'table' is built for the cloth only (object is {self.object!r})"
            )
        ratio = self.physics_rate_hz / self.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"control_rate_hz: the control period (1/{self.control_rate_hz:g} s) must be an integer multiple of "
                f"the physics step (1/{self.physics_rate_hz:g} s); ratio is {ratio:.4f}"
            )
