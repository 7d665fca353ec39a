"""The MJCF scene: home configuration, every object compiles, layout and frames."""

from __future__ import annotations

import os
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco's first import picks a GL backend

import mujoco
import numpy as np
import pytest

from rtdom.hal.scene import (
    CAMERA_NAME,
    HOME_Q_RAD,
    HOME_TCP_POS_BASE_M,
    HOME_TCP_RPY_BASE_RAD,
    build_scene_xml,
    scene_layout,
    vertex_body_name,
)
from rtdom.motion.description import (
    ARMS,
    YUMI,
    compose_flange_pose,
    flange_to_tcp,
    rpy_to_matrix,
)
from rtdom.world.config import WorldConfig
from rtdom.world.objects import OBJECT_NAMES

GRASP_ATOL_M = 0.002  # home TCPs on the grasp points (the 2 mm)
FK_ATOL_M = 1e-6
ROT_ATOL = 1e-6
MIN_LIMIT_MARGIN_RAD = 0.5


def _compiled(cfg: WorldConfig) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(build_scene_xml(cfg))
    d = mujoco.MjData(m)
    for arm in ARMS:
        for n, q in zip(YUMI.arm(arm).joint_names(), HOME_Q_RAD[arm], strict=True):
            d.qpos[m.joint(n).qposadr[0]] = q
    mujoco.mj_forward(m, d)
    return m, d


@pytest.mark.parametrize("arm", ARMS)
def test_home_configuration_puts_the_tcp_on_its_grasp_point(arm: str) -> None:
    q = np.asarray(HOME_Q_RAD[arm])
    T = compose_flange_pose(arm, q) @ flange_to_tcp()
    np.testing.assert_allclose(T[:3, 3], HOME_TCP_POS_BASE_M[arm], atol=FK_ATOL_M)
    np.testing.assert_allclose(T[:3, :3], rpy_to_matrix(HOME_TCP_RPY_BASE_RAD), atol=ROT_ATOL)
    spec = YUMI.arm(arm)
    margin = np.minimum(q - spec.lower_rad, spec.upper_rad - q)
    assert margin.min() >= MIN_LIMIT_MARGIN_RAD


def test_home_tcps_are_0_30_m_apart_in_front_of_the_robot() -> None:
    left, right = (np.asarray(HOME_TCP_POS_BASE_M[a]) for a in ARMS)
    assert np.linalg.norm(left - right) == pytest.approx(0.30)
    assert left[0] > 0.3 and right[0] > 0.3  # in front of the body (x < 0.07)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_scene_compiles_with_everything_in_place(name: str) -> None:
    cfg = WorldConfig(object=name)  # type: ignore[arg-type]
    m, d = _compiled(cfg)
    layout = scene_layout(cfg)
    obj = layout.object
    assert m.opt.timestep == cfg.physics_dt_s  # exact: substeps × dt = control period
    assert m.vis.quality.shadowsize == 0
    assert m.nu == 14
    assert m.camera(CAMERA_NAME).id >= 0
    for i in range(obj.n_vertices):
        assert m.body(vertex_body_name(obj.name, i)).id > 0
    for mk in obj.markers:
        np.testing.assert_allclose(m.geom(f"marker/{mk.name}").rgba, mk.rgba)
    assert m.neq == len(obj.grasps) + (1 if obj.name in ("cloth", "fabric", "towel") else 0)
    expected_integrator = {
        "cloth": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        "fabric": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        "towel": mujoco.mjtIntegrator.mjINT_DISCRETE,
        "sheet": mujoco.mjtIntegrator.mjINT_DISCRETE,
    }[name]
    assert m.opt.integrator == expected_integrator
    # Gravity compensation on every arm link, none on the object.
    for arm in ARMS:
        assert m.body_gravcomp[m.body(f"{arm}/link_3").id] == 1.0
    assert m.body_gravcomp[m.body(vertex_body_name(obj.name, 0)).id] == 0.0
    # Human mocap bodies for the cloth only.
    assert (m.nmocap == 2) == (name == "cloth")
    # At home, every grasped vertex coincides with its holder (TCP, clamp point or hand).
    for g in layout.grasps:
        err = np.linalg.norm(d.site(g.holder_site).xpos - d.site(g.vertex_site).xpos)
        assert err < GRASP_ATOL_M, (g.name, err)
    for arm, g in (("left", "v0"), ("right", "v1")):
        np.testing.assert_allclose(
            d.site(f"{arm}/tcp").xpos, layout.points_world_m[obj.grasp(g).vertex], atol=GRASP_ATOL_M
        )


def test_layout_frames_follow_the_robot_base() -> None:
    base = (0.1, -0.05, 0.0)
    cfg = replace(WorldConfig(), robot_base_pos_m=base)
    layout = scene_layout(cfg)
    np.testing.assert_allclose(layout.T_world_base[:3, 3], base)
    np.testing.assert_allclose(
        layout.T_world_object[:3, 3], np.asarray(HOME_TCP_POS_BASE_M["left"]) + base, atol=1e-6
    )
    # Object x toward the right gripper (world -y), y away from the robot (world +x), z up.
    np.testing.assert_allclose(
        layout.T_world_object[:3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-6
    )
    v2, v3 = layout.human_rest_m()
    np.testing.assert_allclose(v2, np.array([0.75, 0.15, 0.20]) + base, atol=1e-6)
    np.testing.assert_allclose(v3, np.array([0.75, -0.15, 0.20]) + base, atol=1e-6)
    m, d = _compiled(cfg)
    np.testing.assert_allclose(d.body("yumi_base_link").xpos, base)
    np.testing.assert_allclose(
        d.site("left/tcp").xpos, layout.T_world_object[:3, 3], atol=GRASP_ATOL_M
    )


def test_table_top_is_the_world_z0_plane() -> None:
    m, d = _compiled(WorldConfig())
    g = m.geom("table")
    assert d.geom_xpos[g.id][2] + m.geom_size[g.id][2] == pytest.approx(0.0)
