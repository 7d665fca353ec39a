"""Config sections of motion: inverse kinematics and the safety envelope before IK."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from rtdom.schema import param

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class IKConfig:
    """TCP-position IK, orientation held at a configured value."""

    damping: float = param(
        1e-4,
        "damped least-squares damping lambda (on J J^T, orientation rows weighted) [m^2]; "
        "damps singular values below about sqrt(lambda)",
        gt=0.0,
        le=1.0,
    )
    max_iterations: int = param(100, "iteration cap per solve", ge=1, le=10000)
    tolerance_m: float = param(1e-4, "position tolerance for 'converged' [m]", gt=0.0, le=0.01)
    orientation_tolerance_rad: float = param(
        1e-3,
        "orientation tolerance for 'converged' when orientation is held [rad]",
        gt=0.0,
        le=0.5,
    )
    orientation_weight_m: float = param(
        0.1, "weight of the orientation error relative to position [m/rad]", ge=0.0, le=10.0
    )
    nullspace_gain: float = param(
        0.1, "pull toward the comfortable posture per iteration", ge=0.0, le=1.0
    )
    max_step_rad: float = param(0.2, "largest joint change per iteration [rad]", gt=0.0, le=1.0)
    #: TCP orientation held by IK, as roll-pitch-yaw in the robot base frame [rad].
    #: Default: gripper pointing forward-down toward the object.
    tcp_rpy_rad: tuple[float, float, float] = param(
        (3.14159265359, 0.0, 0.0), "TCP orientation held by IK, base-frame rpy [rad]", length=3
    )


@dataclass(frozen=True)
class EnvelopeConfig:
    """Safety envelope on δr before IK, robot base frame [m].

    Defaults: a box of about ±0.12 m around each TCP's home position (0.40 m in front of
    the base, ±0.15 m to the side, 0.20 m up; the grasped points are 0.30 m apart), the
    region the paper's tasks use. A wider box lets an exploring controller carry the object
    into poses where the camera loses its markers; widen it per task in the config.
    """

    max_step_m: float = param(
        0.005, "largest TCP displacement per arm per tick [m] (0.15 m/s at 30 Hz)", gt=0.0, le=0.1
    )
    left_box_min_m: Vec3 = param(
        (0.28, 0.03, 0.08), "left TCP workspace box, lower corner, base frame [m]", length=3
    )
    left_box_max_m: Vec3 = param(
        (0.56, 0.27, 0.36), "left TCP workspace box, upper corner, base frame [m]", length=3
    )
    right_box_min_m: Vec3 = param(
        (0.28, -0.27, 0.08), "right TCP workspace box, lower corner, base frame [m]", length=3
    )
    right_box_max_m: Vec3 = param(
        (0.56, -0.03, 0.36), "right TCP workspace box, upper corner, base frame [m]", length=3
    )
    max_separation_m: float = param(
        0.34,
        "largest distance between the two TCPs so the object is never torn [m] "
        "(cloth edge 0.30 m held)",
        gt=0.0,
        le=2.0,
    )
    min_separation_m: float = param(
        0.08, "smallest distance between the two TCPs so the grippers never collide [m]", ge=0.0
    )

    def validate(self) -> None:
        # build() checks finiteness, but a directly constructed config skips build().
        for f in fields(self):
            values = getattr(self, f.name)
            for v in values if isinstance(values, tuple) else (values,):
                if not math.isfinite(v):
                    raise ValueError(f"{f.name}: must be finite (got {v})")
        for arm in ("left", "right"):
            lo = getattr(self, f"{arm}_box_min_m")
            hi = getattr(self, f"{arm}_box_max_m")
            for axis, a, b in zip("xyz", lo, hi, strict=True):
                if not a < b:
                    raise ValueError(
                        f"{arm}_box_max_m: {axis} upper bound {b:g} must be > lower bound {a:g}"
                    )
        if self.min_separation_m >= self.max_separation_m:
            raise ValueError(
                f"min_separation_m: {self.min_separation_m:g} m must be < max_separation_m "
                f"({self.max_separation_m:g} m)"
            )
