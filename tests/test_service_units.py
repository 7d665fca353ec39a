"""The systemd units in configs/ start real rtdom commands with the robot's config.

The README's bring-up checklist installs them as they are; a unit whose ExecStart names a
command or flag the CLI does not have would fail only on the robot PC.
"""

from __future__ import annotations

import configparser
import shlex
from pathlib import Path

import pytest

from rtdom.cli import build_parser
from rtdom.config import load

ROOT = Path(__file__).resolve().parent.parent
UNITS = sorted((ROOT / "configs").glob("*.service"))
PROCESSES = {"run", "servo", "perception", "camera"}


def _unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read(path)
    return parser


def test_there_is_a_unit_for_every_process_of_the_robot_pc() -> None:
    commands = {shlex.split(_unit(u)["Service"]["ExecStart"])[1] for u in UNITS}
    assert commands == PROCESSES


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_each_unit_runs_an_rtdom_command_on_the_robot_config(path: Path) -> None:
    service = _unit(path)["Service"]
    argv = shlex.split(service["ExecStart"])
    assert argv[0] == "/opt/rtdom/.venv/bin/rtdom"
    args = build_parser().parse_args(argv[1:])  # exits (fails the test) on an unknown flag
    assert args.config == "/etc/rtdom/yumi.toml"
    load(ROOT / "configs" / "yumi.toml")  # the config the units name is valid as shipped
    assert service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM"  # every process brings its part to rest on it
