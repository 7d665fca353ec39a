"""The rtdom config: one frozen dataclass tree, loaded from TOML and validated up front.

``load(path)`` returns a :class:`Config` or raises :class:`~rtdom.schema.ConfigError` naming
the file and the field. ``Config()`` is the embedded default: the simulated world with the
rolled towel and the FO-GPR controller, which is what ``rtdom demo`` (``make demo``) runs
when no file is given.
Sections live beside the code they configure (``rtdom/world/config.py`` …); this module
composes them.

Includes: a top-level ``include = ["fragment.toml", …]`` merges other TOML files into the
file, paths relative to the including file's folder (the current folder for text without a
file). It exists for generated fragments — ``rtdom calibrate camera`` writes the measured
camera pose to one (:mod:`rtdom.tasks.calibration`) — so a hand-written config names the
fragment instead of having numbers pasted into it. Deliberately small: a fragment may not
include further files, each fragment must be a valid config on its own (its errors name the
fragment), and a key set in two places (the file and a fragment, or two fragments) is an
error naming both, so no silent precedence decides which camera pose wins.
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
from rtdom.perception.config import CalibrationConfig, PerceptionConfig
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
    calibration: CalibrationConfig = param(
        CalibrationConfig(), "rtdom calibrate camera: eye-to-hand calibration with a ChArUco board"
    )

    def validate(self) -> None:
        if not self.robot or not self.robot.replace("_", "").replace("-", "").isalnum():
            raise ValueError("robot: must be a non-empty name of letters, digits, '-' or '_'")


def _parse(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"not valid TOML: {exc}") from None


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            str(path),
            "",
            f"not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})",
        ) from None


def _merge(
    into: dict[str, Any], data: dict[str, Any], owner: dict[str, str], src: str, prefix: str = ""
) -> None:
    """Merge table ``data`` (from ``src``) into ``into``; a leaf set twice is a ConfigError."""
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value, owner, src, dotted)
            continue
        if key in into:
            parts = dotted.split(".")
            first = next(
                (
                    owner[p]
                    for p in (".".join(parts[:i]) for i in range(len(parts), 0, -1))
                    if p in owner
                ),
                "the including file",
            )
            raise ConfigError(src, dotted, f"also set in {first}; set it once")
        into[key] = value
        owner[dotted] = src


def _resolve_includes(data: dict[str, Any], source: str, base_dir: Path) -> dict[str, Any]:
    includes = data.pop("include", None)
    if includes is None:
        return data
    if not isinstance(includes, list) or not all(isinstance(p, str) for p in includes):
        raise ConfigError(source, "include", "must be an array of file names")
    merged: dict[str, Any] = {}
    owner: dict[str, str] = {}
    _merge(merged, data, owner, source)
    for name in includes:
        path = base_dir / name
        frag = _parse(_read(path), str(path))
        if "include" in frag:
            raise ConfigError(str(path), "include", "an included file may not include others")
        build(Config, frag, source=str(path))  # its own errors name the fragment
        _merge(merged, frag, owner, str(path))
    return merged


def loads(text: str, *, source: str = "<string>", base_dir: str | Path | None = None) -> Config:
    """Parse and validate TOML text; ``include`` paths are relative to ``base_dir`` (default:
    the current folder). Raises ConfigError."""
    data = _parse(text, source)
    data = _resolve_includes(data, source, Path(base_dir) if base_dir is not None else Path())
    return build(Config, data, source=source)


def load(path: str | Path | None) -> Config:
    """Load a TOML config file; ``None`` gives the embedded default. Raises ConfigError."""
    if path is None:
        return Config()
    p = Path(path)
    return loads(_read(p), source=str(p), base_dir=p.parent)
