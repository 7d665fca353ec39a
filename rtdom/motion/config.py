"""Config section of the inverse kinematics (damped least squares with a null-space pull)."""

from __future__ import annotations

from dataclasses import dataclass

from rtdom.schema import param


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
