"""The MuJoCo world: long episodes per object, grasps, determinism, robot API, camera geometry."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rtdom.hal.config import HumanConfig, WorldConfig
from rtdom.hal.scene import HOME_TCP_POS_BASE_M
from rtdom.hal.world import World
from rtdom.motion.description import ARMS, YUMI, compose_flange_pose, flange_to_tcp
from rtdom.tasks.objects import MARKER_RADIUS_M, OBJECT_NAMES

GRASP_TOL_M = 0.002  # grasped vertices stay within 2 mm of their holders
EPISODE_S = 60.0
DEPTH_TOL_M = 0.002  # rendered depth vs. ground truth ("a few mm")
COLOUR_TOL = 40  # per channel, the perception config's default marker tolerance
JOINT_TRACK_TOL_RAD = 0.01
#: Slow joint-target sinusoid around home: amplitude per joint [rad], frequency [Hz].
AMPLITUDE_RAD = np.array([0.08, 0.08, 0.05, 0.1, 0.1, 0.1, 0.05])
FREQUENCY_HZ = 0.05


def _drive_arms(world: World, home: dict[str, np.ndarray]) -> None:
    t = world.time_s
    for i, arm in enumerate(ARMS):
        phase = 2.0 * np.pi * FREQUENCY_HZ * t + np.arange(7) + i
        world.set_joint_targets(arm, home[arm] + AMPLITUDE_RAD * np.sin(phase))


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_60_s_episode_is_finite_and_keeps_the_grasps(name: str) -> None:
    """Arms moving slowly, the human moving (cloth): no NaN, grasps within 2 mm, human legal."""
    cfg = WorldConfig(object=name)  # type: ignore[arg-type]
    with World(cfg) as world:
        home = {arm: world.home_q(arm) for arm in ARMS}
        n_ticks = round(EPISODE_S * cfg.control_rate_hz)
        worst_grasp = 0.0
        hands_prev = world.human_positions()
        max_hand_speed = 0.0
        sep_range = [np.inf, -np.inf]
        max_joint_excursion = 0.0
        for k in range(n_ticks):
            _drive_arms(world, home)
            world.step()
            worst_grasp = max(worst_grasp, world.max_grasp_error_m())
            q, _ = world.joint_state("left")
            max_joint_excursion = max(max_joint_excursion, float(np.abs(q - home["left"]).max()))
            if k % round(cfg.control_rate_hz) == 0:
                assert world.is_finite(), f"non-finite state at t={world.time_s:.2f} s"
            hands = world.human_positions()
            if hands is not None and hands_prev is not None:
                step = np.linalg.norm(hands - hands_prev, axis=1).max()
                max_hand_speed = max(max_hand_speed, step / cfg.control_period_s)
                sep = float(np.linalg.norm(hands[0] - hands[1]))
                sep_range = [min(sep_range[0], sep), max(sep_range[1], sep)]
                hands_prev = hands
        assert world.is_finite()
        assert np.all(np.isfinite(world.vertex_positions()))
        assert world.time_s == pytest.approx(EPISODE_S)
        assert worst_grasp < GRASP_TOL_M, f"worst grasp error {worst_grasp * 1e3:.2f} mm"
        # The arms really moved (most of the 0.1 rad sinusoid) while holding the object.
        assert max_joint_excursion > 0.07
        if name == "cloth":
            assert world.human is not None
            assert 0.0 < max_hand_speed < cfg.human.max_speed_m_s
            assert cfg.human.min_separation_m <= sep_range[0]
            assert sep_range[1] <= cfg.human.max_separation_m + 1e-9
            assert sep_range[1] - sep_range[0] > 0.01  # the human moved the corners
        else:
            assert world.human is None and world.human_positions() is None


def _trajectory(seed: int, n_ticks: int = 60) -> np.ndarray:
    cfg = WorldConfig(object="cloth", seed=seed)
    with World(cfg) as world:
        home = {arm: world.home_q(arm) for arm in ARMS}
        out = []
        for _ in range(n_ticks):
            _drive_arms(world, home)
            world.step()
            out.append(np.concatenate([world.data.qpos, world.data.qvel]))
        return np.array(out)


def test_same_seed_is_bitwise_identical_and_different_seeds_differ() -> None:
    a, b, c = _trajectory(3), _trajectory(3), _trajectory(4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_reset_replays_the_episode() -> None:
    cfg = WorldConfig(object="cloth", seed=8)
    with World(cfg) as world:
        home = {arm: world.home_q(arm) for arm in ARMS}

        def run() -> np.ndarray:
            for _ in range(30):
                _drive_arms(world, home)
                world.step()
            return np.concatenate([world.data.qpos, world.data.qvel, world.data.mocap_pos.ravel()])

        first = run()
        world.reset(8)
        assert world.time_s == 0.0
        assert np.array_equal(run(), first)


def test_reset_state_time_and_home_pose() -> None:
    cfg = WorldConfig()
    with World(cfg) as world:
        assert world.time_s == 0.0
        for arm in ARMS:
            q, qd = world.joint_state(arm)
            np.testing.assert_allclose(q, world.home_q(arm), atol=2e-3)
            assert q.shape == qd.shape == (7,)
            np.testing.assert_allclose(world.joint_targets(arm), world.home_q(arm))
            T = world.tcp_pose(arm)
            expected = (
                world.T_world_base[:3, :3] @ HOME_TCP_POS_BASE_M[arm] + world.T_world_base[:3, 3]
            )
            np.testing.assert_allclose(T[:3, 3], expected, atol=GRASP_TOL_M)
            np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=5e-3)  # tool z down
        world.step()
        world.step()
        assert world.time_s == pytest.approx(2 * cfg.control_period_s, abs=1e-12)
        g = world.grasp_positions()
        assert set(g) == {f"{v}{s}" for v in ("v0", "v1", "v2", "v3") for s in ("", "_holder")}
        assert all(p.shape == (3,) for p in g.values())
        np.testing.assert_allclose(g["v0_holder"], world.tcp_pose("left")[:3, 3])


def test_positions_are_current_after_step() -> None:
    """Readers report the state at the end of the step (not the step before it)."""
    with World(WorldConfig()) as world:
        home = {arm: world.home_q(arm) for arm in ARMS}
        for _ in range(5):
            _drive_arms(world, home)
            world.step()
        for arm in ARMS:
            q, _ = world.joint_state(arm)
            T = world.T_world_base @ compose_flange_pose(arm, q) @ flange_to_tcp()
            np.testing.assert_allclose(world.tcp_pose(arm)[:3, 3], T[:3, 3], atol=1e-6)
        qpos = world.data.qpos
        body = world.model.body(f"cloth_{world.layout.object.markers[0].vertex}")
        adr = world.model.jnt_qposadr[body.jntadr[0]]
        rest = world.model.body_pos[body.id]
        np.testing.assert_allclose(
            world.marker_positions()[0], rest + qpos[adr : adr + 3], atol=1e-12
        )


def test_arms_track_joint_targets_and_targets_are_clipped() -> None:
    cfg = replace(WorldConfig(), human=replace(HumanConfig(), enabled=False))
    with World(cfg) as world:
        target = world.home_q("left")
        target[0] += 0.1
        world.set_joint_targets("left", target)
        for _ in range(30):
            world.step()
        q, qd = world.joint_state("left")
        np.testing.assert_allclose(q, target, atol=JOINT_TRACK_TOL_RAD)
        assert np.abs(qd).max() < 0.05
        upper = YUMI.arm("right").upper_rad
        world.set_joint_targets("right", upper + 1.0)
        np.testing.assert_allclose(world.joint_targets("right"), upper)


@pytest.mark.parametrize(
    ("arm", "q", "field"),
    [
        ("middle", np.zeros(7), "arm"),
        ("left", np.zeros(6), "q_rad"),
        ("left", np.array([0.0] * 6 + [np.nan]), "q_rad"),
    ],
)
def test_bad_joint_targets_are_rejected(arm: str, q: np.ndarray, field: str) -> None:
    with (
        World(WorldConfig(object="towel", settle_s=0.0)) as world,
        pytest.raises(ValueError, match=field),
    ):
        world.set_joint_targets(arm, q)


def test_reset_rejects_a_bad_seed() -> None:
    with (
        World(WorldConfig(object="towel", settle_s=0.0)) as world,
        pytest.raises(ValueError, match="seed"),
    ):
        world.reset(-3)


def test_marker_positions_sit_on_their_vertices() -> None:
    with World(WorldConfig()) as world:
        obj = world.layout.object
        assert world.marker_names == tuple(mk.name for mk in obj.markers)
        buf = np.zeros((len(obj.markers), 3))
        out = world.marker_positions(out=buf)
        assert out is buf
        verts = world.vertex_positions()
        np.testing.assert_array_equal(out, verts[[mk.vertex for mk in obj.markers]])
        assert out.shape == (4, 3)


def _project(world: World, p_world: np.ndarray) -> tuple[float, float, float]:
    fx, fy, cx, cy = world.camera_intrinsics
    T_cw = np.linalg.inv(world.T_world_camera)
    x, y, z = T_cw[:3, :3] @ p_world + T_cw[:3, 3]
    return fx * x / z + cx, fy * y / z + cy, z


def test_render_shapes_dtypes_and_buffers() -> None:
    cfg = WorldConfig()
    with World(cfg) as world:
        rgb, depth = world.render_rgbd()
        h, w = cfg.camera.height_px, cfg.camera.width_px
        assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
        assert depth.shape == (h, w) and depth.dtype == np.float32
        valid = depth > 0
        assert valid.mean() > 0.9  # the table fills the view
        assert depth[valid].min() > 0.3 and depth.max() <= cfg.camera.depth_max_m
        rgb_buf = np.empty_like(rgb)
        depth_buf = np.empty_like(depth)
        rgb2, depth2 = world.render_rgbd(rgb_buf, depth_buf)
        assert rgb2 is rgb_buf and depth2 is depth_buf
        np.testing.assert_array_equal(rgb2, rgb)
        np.testing.assert_array_equal(depth2, depth)
        with pytest.raises(ValueError, match="depth_out"):
            world.render_rgbd(rgb_buf, np.empty((h, w), dtype=np.float64))
    # close() freed the GL context; a closed world can render again (new context).
    rgb3, _ = world.render_rgbd()
    np.testing.assert_array_equal(rgb3, rgb)
    world.close()


def test_camera_geometry_matches_the_rendered_depth() -> None:
    """Intrinsics + extrinsics: the look-at point is the principal point, markers project onto
    their own colour with the sphere's depth, and table pixels have the ray-plane depth."""
    cfg = WorldConfig()
    with World(cfg) as world:
        rgb, depth = world.render_rgbd()
        fx, fy, cx, cy = world.camera_intrinsics
        assert (cx, cy) == ((cfg.camera.width_px - 1) / 2, (cfg.camera.height_px - 1) / 2)
        u, v, _ = _project(world, np.asarray(cfg.camera.lookat_m))
        # 1e-3 px: the saved MJCF keeps the camera axes to 6 significant digits.
        assert u == pytest.approx(cx, abs=1e-3) and v == pytest.approx(cy, abs=1e-3)
        R = world.T_world_camera[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert R[2, 1] < 0.0  # image y (down) points downward in the world
        for p, rgba in zip(world.marker_positions(), world.marker_rgba, strict=True):
            u, v, z = _project(world, p)
            iu, iv = round(u), round(v)
            assert 0 <= iu < cfg.camera.width_px and 0 <= iv < cfg.camera.height_px
            # Front of the marker sphere along the ray through its centre.
            ray = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
            cos_theta = 1.0 / np.linalg.norm(ray)
            expected = z - MARKER_RADIUS_M * cos_theta
            assert abs(float(depth[iv, iu]) - expected) < DEPTH_TOL_M
            assert np.abs(rgb[iv, iu].astype(int) - np.round(255 * rgba[:3])).max() <= COLOUR_TOL
        # Table pixels near the bottom corners: depth of the ray's intersection with z = 0.
        T = world.T_world_camera
        for iu, iv in (
            (30, cfg.camera.height_px - 20),
            (cfg.camera.width_px - 30, cfg.camera.height_px - 20),
        ):
            ray_w = T[:3, :3] @ np.array([(iu - cx) / fx, (iv - cy) / fy, 1.0])
            z_table = -T[2, 3] / ray_w[2]
            assert abs(float(depth[iv, iu]) - z_table) < 1e-3
