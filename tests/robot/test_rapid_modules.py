"""The RAPID side of EGM (robot/rapid/) carries rtdom's numbers: a drift here is a test failure.

The modules and the controller configuration are text that the YuMi controller loads; nothing
in rtdom reads them. So this test parses them and compares every number that rtdom also knows
with rtdom's config defaults and robot description: ports, mechanical units, the EGM cycle,
``\\CommTimeout``, the reference filter, the convergence band and the joint limits.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from rtdom.config import load
from rtdom.hal.egm_config import EgmConfig, EgmEmulatorConfig
from rtdom.motion.description import YUMI

ROOT = Path(__file__).resolve().parents[2]
RAPID_DIR = ROOT / "robot" / "rapid"
MODULES = {"left": RAPID_DIR / "EgmJointL.mod", "right": RAPID_DIR / "EgmJointR.mod"}
#: The module prints limits with one decimal [deg]; rtdom's are exact radians.
LIMIT_ATOL_DEG = 0.05


def _source(arm: str) -> str:
    # RAPID comments run from "!" to the end of the line (no "!" appears inside our strings).
    lines = MODULES[arm].read_text(encoding="utf-8").splitlines()
    return "\n".join(line.split("!", 1)[0] for line in lines)


def _const(src: str, name: str) -> str:
    match = re.search(rf"CONST\s+\w+\s+{name}(?:\{{\d+\}})?\s*:=\s*(.+?);", src, re.S)
    assert match, f"no CONST {name} in the module"
    return match.group(1).strip()


def _num(src: str, name: str) -> float:
    return float(_const(src, name))


def _nums(src: str, name: str) -> np.ndarray:
    return np.array([float(v) for v in _const(src, name).strip("[]").split(",")])


@pytest.mark.parametrize("arm", ["left", "right"])
def test_module_numbers_match_rtdom_config(arm: str) -> None:
    egm, emu = EgmConfig(), EgmEmulatorConfig()
    src = _source(arm)
    assert _num(src, "EGM_PORT") == egm.port(arm) == emu.port(arm)
    assert _num(src, "SAMPLE_RATE_MS") == pytest.approx(egm.cycle_s * 1000.0)
    assert _num(src, "COMM_TIMEOUT_S") == pytest.approx(emu.comm_timeout_s)
    assert _num(src, "LP_FILTER_HZ") == pytest.approx(emu.ref_filter_hz)
    band = _nums(src, "CONVERGENCE_DEG")
    tol_deg = math.degrees(emu.convergence_tol_rad)
    np.testing.assert_allclose(band, [-tol_deg, tol_deg], atol=0.005)


@pytest.mark.parametrize("arm", ["left", "right"])
def test_module_joint_limits_match_the_robot_description(arm: str) -> None:
    src = _source(arm)
    spec = YUMI.arm(arm)
    np.testing.assert_allclose(
        _nums(src, "Q_MIN_DEG"), np.degrees(spec.lower_rad), atol=LIMIT_ATOL_DEG
    )
    np.testing.assert_allclose(
        _nums(src, "Q_MAX_DEG"), np.degrees(spec.upper_rad), atol=LIMIT_ATOL_DEG
    )
    # ABB order 1..6 in robax, joint 7 (the arm angle) as eax_a, as on the EGM wire.
    assert re.search(r"rax_6\s*,\s*q\.extax\.eax_a\s*\]", src)


@pytest.mark.parametrize("arm", ["left", "right"])
def test_module_uses_its_arm_and_the_egm_joint_instructions(arm: str) -> None:
    egm = EgmConfig()
    src = _source(arm)
    unit = egm.mech_unit(arm).upper()
    assert re.search(rf"^MODULE EgmJoint{arm[0].upper()}\s*$", src, re.M)
    setup = re.search(
        r"EGMSetupUC\s+(\w+)\s*,\s*egm_id\s*,\s*EGM_PROFILE\s*,\s*EGM_DEVICE(.*?);", src, re.S
    )
    assert setup and setup.group(1).upper() == unit
    assert "\\Joint" in setup.group(2) and "\\CommTimeout:=COMM_TIMEOUT_S" in setup.group(2)
    assert _const(src, "EGM_DEVICE") == f'"{unit}"'
    act = re.search(r"EGMActJoint\s+egm_id(.*?);", src, re.S)
    assert act, "no EGMActJoint"
    for flag in (
        "\\J7:=CONVERGENCE_DEG",
        "\\LpFilter:=LP_FILTER_HZ",
        "\\SampleRate:=SAMPLE_RATE_MS",
        "\\StreamStart",
    ):
        assert flag in act.group(1)
    run = re.search(r"EGMRunJoint\s+egm_id(.*?);", src, re.S)
    assert run, "no EGMRunJoint"
    for flag in ("\\J7", "\\CondTime:=COND_TIME_S", "\\RampInTime:=RAMP_IN_S"):
        assert flag in run.group(1)


def test_the_two_modules_differ_only_in_the_arm() -> None:
    left = MODULES["left"].read_text(encoding="utf-8")
    right = MODULES["right"].read_text(encoding="utf-8")
    swapped = (
        left.replace("EgmJointL", "EgmJointR")
        .replace("ROB_L", "ROB_R")
        .replace("6511", "6512")
        .replace("left_port", "right_port")
        .replace('left_mech_unit = "rob_l"', 'right_mech_unit = "rob_r"')
        .replace("LEFT", "RIGHT")
        .replace("left arm", "right arm")
    )
    # The one line naming the other module says "left" in the right arm's file.
    assert swapped.replace(
        "EgmJointR.mod is the same routine for the right arm", ""
    ) == right.replace("EgmJointL.mod is the same routine for the left arm", "")


def test_udpuc_devices_match_the_modules_and_ports() -> None:
    text = (RAPID_DIR / "SIOC_UDPUC.cfg").read_text(encoding="utf-8").replace("\\\n", " ")
    devices = dict(
        re.findall(r'-Name\s+"(\w+)"\s+-Type\s+"UDPUC".*?-RemotePortNumber\s+(\d+)', text)
    )
    egm = EgmConfig()
    assert devices == {egm.mech_unit(a).upper(): str(egm.port(a)) for a in ("left", "right")}


def test_the_real_robot_config_uses_the_same_ports_units_and_tasks() -> None:
    # configs/yumi.toml is what runs against these files on the robot.
    cfg = load(ROOT / "configs" / "yumi.toml")
    for arm in ("left", "right"):
        src = _source(arm)
        assert _num(src, "EGM_PORT") == cfg.egm.port(arm)
        assert _const(src, "EGM_DEVICE") == f'"{cfg.egm.mech_unit(arm).upper()}"'
        assert re.search(rf"T_ROB_{arm[0].upper()}\b", MODULES[arm].read_text(encoding="utf-8"))
        assert cfg.rws.task(arm) == f"T_ROB_{arm[0].upper()}"
    assert _num(_source("left"), "SAMPLE_RATE_MS") == pytest.approx(cfg.egm.cycle_s * 1000.0)
