"""Config sections of ABB EGM: the sensor side (rtdom's servo) and the robot-side emulator.

EGM (Externally Guided Motion) in joint mode: the robot controller starts each session and
sends ``EgmRobot`` every 4 ms per mechanical unit; the sensor replies to the sender with
``EgmSensor`` carrying joint references in degrees. One UDP channel per arm: by default the
left arm (mechanical unit ``rob_l``) on port 6511 and the right arm (``rob_r``) on 6512.

Who may talk to the servo: each arm's session is bound to the robot's address and port
(:mod:`rtdom.hal.egm` says how, and what feedback is refused). ``robot_host`` fixes the
robot's address; it may stay empty (first sender learned) only while ``bind_host`` is a
loopback address (the emulator on this machine), so a servo reachable from a network always
names the controller it obeys. The defaults bind loopback.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from rtdom.motion.description import ARMS
from rtdom.motion.smoothing import SmootherConfig
from rtdom.schema import param

__all__ = ["EgmConfig", "EgmEmulatorConfig", "FaultConfig"]


def _check_ipv4(field: str, host: str, *, allow_empty: bool = False) -> None:
    if allow_empty and host == "":
        return
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise ValueError(f"{field}: must be an IPv4 address (got {host!r})") from None


_BROADCAST = ipaddress.IPv4Address("255.255.255.255")


def _check_arms(arms: tuple[str, ...]) -> None:
    if not arms or len(set(arms)) != len(arms) or any(a not in ARMS for a in arms):
        raise ValueError(f"arms: must be distinct names among {', '.join(ARMS)} (got {list(arms)})")


def _check_ports(arms: tuple[str, ...], left: int, right: int) -> None:
    if "left" in arms and "right" in arms and left != 0 and left == right:
        raise ValueError(f"right_port: must differ from left_port (both {left})")


@dataclass(frozen=True)
class EgmConfig:
    """rtdom's EGM backend (sensor side): sockets, timeouts, watchdog and smoothing limits."""

    bind_host: str = param(
        "127.0.0.1",
        "IPv4 address the per-arm sockets bind to (the robot PC's interface toward the "
        "controller); not loopback requires robot_host",
    )
    left_port: int = param(
        6511, "UDP port of the left arm (rob_l) channel; 0 = an ephemeral port", ge=0, le=65535
    )
    right_port: int = param(
        6512, "UDP port of the right arm (rob_r) channel; 0 = an ephemeral port", ge=0, le=65535
    )
    left_mech_unit: str = param("rob_l", "RobotWare mechanical unit of the left arm (for logs)")
    right_mech_unit: str = param("rob_r", "RobotWare mechanical unit of the right arm (for logs)")
    arms: tuple[str, ...] = param(ARMS, "arms served, among left and right")
    robot_host: str = param(
        "",
        "the robot controller's IPv4 address: only it may start EGM sessions; empty learns "
        "the first sender (only with a loopback bind_host)",
    )
    cycle_s: float = param(
        0.004, "the robot's EGM sample time; Ruckig steps this much per message [s]", gt=0.0, le=0.1
    )
    comm_timeout_s: float = param(
        0.05, "no robot message for this long during a session is a communication loss [s]", gt=0.0
    )
    target_timeout_s: float = param(
        0.2,
        "watchdog: no new target for this long stops the arm through Ruckig [s]",
        gt=0.0,
        le=10.0,
    )
    stop_timeout_s: float = param(
        2.0, "deactivate() serves at most this long while the arms brake to rest [s]", gt=0.0
    )
    send_speed_ref: bool = param(
        True, "also send the Ruckig velocity as EGM's speed reference (speedRef) [deg/s]"
    )
    latency_capacity: int = param(
        8192, "reply-latency samples kept per arm (fixed-size ring)", ge=16, le=10_000_000
    )
    event_capacity: int = param(256, "backend events kept (fixed-size ring)", ge=8, le=100_000)
    smoother: SmootherConfig = param(SmootherConfig(), "Ruckig limits per joint")

    def port(self, arm: str) -> int:
        return self.left_port if arm == "left" else self.right_port

    def mech_unit(self, arm: str) -> str:
        return self.left_mech_unit if arm == "left" else self.right_mech_unit

    def validate(self) -> None:
        _check_ipv4("bind_host", self.bind_host)
        _check_ipv4("robot_host", self.robot_host, allow_empty=True)
        if self.robot_host:
            robot = ipaddress.IPv4Address(self.robot_host)
            if robot.is_unspecified or robot.is_multicast or robot == _BROADCAST:
                raise ValueError(
                    f"robot_host: must be the robot controller's unicast address "
                    f"(got {self.robot_host!r})"
                )
        elif not ipaddress.IPv4Address(self.bind_host).is_loopback:
            raise ValueError(
                f"robot_host: must be set when bind_host is not a loopback address "
                f"(bind_host = {self.bind_host!r} takes EGM datagrams from the network, and any "
                "sender could start a session): set robot_host to the robot controller's IPv4 "
                "address, or bind_host to 127.0.0.1 for the emulator on this machine"
            )
        _check_arms(self.arms)
        _check_ports(self.arms, self.left_port, self.right_port)
        if self.comm_timeout_s < 2.0 * self.cycle_s:
            raise ValueError(
                f"comm_timeout_s: must span at least two EGM cycles ({2.0 * self.cycle_s:g} s)"
            )
        if self.target_timeout_s <= self.cycle_s:
            raise ValueError("target_timeout_s: must be longer than cycle_s")


@dataclass(frozen=True)
class FaultConfig:
    """Network faults the emulator injects (seeded, reproducible per direction)."""

    loss_rate: float = param(
        0.0, "probability a datagram is dropped, each direction independently", ge=0.0, lt=1.0
    )
    delay_s: float = param(0.0, "added delay of every robot message [s]", ge=0.0, le=1.0)
    jitter_s: float = param(
        0.0, "extra delay of each robot message, uniform in [0, jitter_s] [s]", ge=0.0, le=1.0
    )
    duplicate_rate: float = param(0.0, "probability a robot message is sent twice", ge=0.0, lt=1.0)
    seed: int = param(0, "seed of the fault draws", ge=0)

    @property
    def any(self) -> bool:
        return bool(self.loss_rate or self.delay_s or self.jitter_s or self.duplicate_rate)


@dataclass(frozen=True)
class EgmEmulatorConfig:
    """The EGM emulator (robot side): plays the YuMi controller for hardware-in-the-loop runs."""

    sensor_host: str = param("127.0.0.1", "IPv4 address of the sensor (rtdom's servo)")
    left_port: int = param(6511, "sensor UDP port of the left arm (rob_l)", ge=1, le=65535)
    right_port: int = param(6512, "sensor UDP port of the right arm (rob_r)", ge=1, le=65535)
    robot_host: str = param(
        "127.0.0.1", "IPv4 address the emulator's own sockets bind to (ephemeral ports)"
    )
    arms: tuple[str, ...] = param(ARMS, "arms emulated, among left and right")
    cycle_s: float = param(0.004, "EGM sample time: one EgmRobot per arm per cycle [s]", gt=0.0)
    comm_timeout_s: float = param(
        1.0,
        "the session stops after this long without a reference (RAPID \\CommTimeout) [s]",
        gt=0.0,
    )
    ref_filter_hz: float = param(
        20.0,
        "bandwidth of the low-pass filter on references (EGM \\LpFilter) [Hz]; 0 = off",
        ge=0.0,
    )
    convergence_tol_rad: float = param(
        0.0017,
        "|feedback - reference| below this on every joint sets mciConvergenceMet [rad]",
        gt=0.0,
    )
    bounds_tolerance_rad: float = param(
        1e-6,
        "references beyond the joint limits by more than this stop the session with an error [rad]",
        ge=0.0,
        le=0.01,
    )
    auto_restart_s: float = param(
        0.0,
        "restart a session this long after it stopped (not after an error) [s]; 0 = never",
        ge=0.0,
    )
    faults: FaultConfig = param(FaultConfig(), "injected network faults")

    def port(self, arm: str) -> int:
        return self.left_port if arm == "left" else self.right_port

    def validate(self) -> None:
        _check_ipv4("sensor_host", self.sensor_host)
        _check_ipv4("robot_host", self.robot_host)
        _check_arms(self.arms)
        _check_ports(self.arms, self.left_port, self.right_port)
        if self.comm_timeout_s < 2.0 * self.cycle_s:
            raise ValueError("comm_timeout_s: must span at least two EGM cycles")
