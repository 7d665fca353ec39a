"""CLI: model export writes loadable URDF and MJCF."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from rtdom.cli import main
from rtdom.motion.description import YUMI


def test_export_urdf_loads_in_pinocchio(tmp_path: Path) -> None:
    out = tmp_path / "yumi.urdf"
    assert main(["model", "export", "--format", "urdf", "-o", str(out)]) == 0
    model = pin.buildModelFromUrdf(str(out))
    assert model.nq == 14
    for arm in ("left", "right"):
        for n in range(1, 8):
            jid = model.getJointId(f"{arm}/joint_{n}")
            assert jid < model.njoints
            lo = model.lowerPositionLimit[model.joints[jid].idx_q]
            assert np.isclose(lo, YUMI.arm(arm).lower_rad[n - 1])
        assert model.existFrame(f"{arm}/flange") and model.existFrame(f"{arm}/tcp")


def test_export_mjcf_loads_in_mujoco(tmp_path: Path) -> None:
    out = tmp_path / "scene.xml"
    assert main(["model", "export", "--format", "mjcf", "-o", str(out)]) == 0
    model = mujoco.MjModel.from_xml_path(str(out))
    assert model.nu >= 14
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "left/joint_7") >= 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "right/tcp") >= 0
