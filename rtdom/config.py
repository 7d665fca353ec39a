"""The rtdom config: one frozen dataclass tree, loaded from TOML and validated up front.

``load(path)`` returns a :class:`Config` or raises :class:`~rtdom.schema.ConfigError` naming
the file and the field. ``Config()`` is the embedded default: the simulated world with the
rolled towel and the FO-GPR controller, which is what ``rtdom demo`` (``make demo``) runs
when no file is given.
Sections live beside the code they configure (``rtdom/world/config.py`` …); this module
composes them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtdom.control.config import ControllerConfig
from rtdom.hal.egm_config import EgmConfig, EgmEmulatorConfig
from rtdom.hal.rws_config import RwsConfig
from rtdom.motion.config import EnvelopeConfig, IKConfig
from rtdom.perception.config import PerceptionConfig
from rtdom.runtime.config import DaemonConfig, LoopConfig, ViewConfig
from rtdom.runtime.proc_config import CameraConfig, ServoConfig, SimConfig
from rtdom.schema import ConfigError, build, param
from rtdom.transport.config import ZenohConfig
from rtdom.world.config import HumanConfig, WorldConfig

__all__ = ["Config", "ConfigError", "load", "loads"]


#: The embedded default is the paper's FO-GPR rolled-towel task: the robot holds a rolled
#: towel by both ends and servos its 4-D feature [centroid of the marked points, squared
#: distance between the first two] to a goal. (``configs/cloth.toml`` is the 35 × 30 cm
#: cloth world of the random-forest experiments.) Both differ from the sections' own
#: defaults only in the fields set here.
DEFAULT_WORLD = WorldConfig(object="towel", human=HumanConfig(enabled=False))
DEFAULT_PERCEPTION = PerceptionConfig(features=("centroid", "distance(0,1)"))


@dataclass(frozen=True)
class Config:
    """Top-level rtdom configuration."""

    robot: str = param("yumi", "robot name; the {robot} part of every Zenoh key")
    world: WorldConfig = param(DEFAULT_WORLD, "simulated world")
    ik: IKConfig = param(IKConfig(), "inverse kinematics")
    controller: ControllerConfig = param(ControllerConfig(), "controller and its parameters")
    perception: PerceptionConfig = param(DEFAULT_PERCEPTION, "feature extraction and markers")
    egm: EgmConfig = param(EgmConfig(), "EGM sensor side (the servo talking to the YuMi)")
    egm_emulator: EgmEmulatorConfig = param(
        EgmEmulatorConfig(), "EGM robot emulator (rtdom sim --egm, hardware-in-the-loop)"
    )
    rws: RwsConfig = param(RwsConfig(), "the controller's Robot Web Services (rtdom robot ...)")
    zenoh: ZenohConfig = param(ZenohConfig(), "Zenoh session: endpoints, scouting, security file")
    loop: LoopConfig = param(LoopConfig(), "controller loop: rate, clock mode, budgets, watchdogs")
    daemon: DaemonConfig = param(DaemonConfig(), "the controller daemon process")
    servo: ServoConfig = param(ServoConfig(), "the servo process (Ruckig at the backend's rate)")
    sim: SimConfig = param(SimConfig(), "the simulated world process (rtdom sim)")
    camera: CameraConfig = param(CameraConfig(), "the RealSense camera process (rtdom camera)")
    envelope: EnvelopeConfig = param(EnvelopeConfig(), "safety envelope applied to every δr")
    view: ViewConfig = param(ViewConfig(), "rtdom view: the live Foxglove server (read-only)")

    def validate(self) -> None:
        if not self.robot or not self.robot.replace("_", "").replace("-", "").isalnum():
            raise ValueError("robot: must be a non-empty name of letters, digits, '-' or '_'")


def loads(text: str, *, source: str = "<string>") -> Config:
    """Parse and validate TOML text. Raises ConfigError."""
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"not valid TOML: {exc}") from None
    return build(Config, data, source=source)


def load(path: str | Path | None) -> Config:
    """Load a TOML config file; ``None`` gives the embedded default. Raises ConfigError."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            str(p), "", f"not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})"
        ) from None
    return loads(text, source=str(p))
