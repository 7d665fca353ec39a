"""The simulated world: the MuJoCo YuMi holding a deformable object, with an RGB-D camera.

:class:`World` is what the servo (simulation backend), the lockstep runner, perception tests
and training build on. It owns one ``MjModel``/``MjData`` compiled from
:func:`rtdom.hal.scene.build_scene_xml`, the scripted human (cloth only) and, created on the
first :meth:`World.render_rgbd`, one offscreen :class:`RgbdRenderer` (EGL by default:
``MUJOCO_GL`` must be chosen before ``mujoco`` is first imported, so this module and
:mod:`rtdom.hal.scene` default it to ``egl``).

Frames and units
----------------
Everything is in the **world frame** of :mod:`rtdom.hal.scene` (z up, table top at z = 0) in
metres and radians unless a name says otherwise: ``tcp_pose`` → ``T_world_tcp``,
``T_world_base`` (the robot base ``yumi_base_link``), ``T_world_object`` (the object frame of
:mod:`rtdom.world.objects`), ``T_world_camera`` in the **OpenCV** camera convention (x right,
y down, z forward), so a world point p projects to pixel
``u = fx·X/Z + cx, v = fy·Y/Z + cy`` with ``[X, Y, Z] = T_camera_world · p`` and pixel centres
at integer (u, v), row 0 at the top. Joint vectors are per arm in ABB order
(joint_1 … joint_7) [rad].

Timing and threads
------------------
Single-threaded: call everything from one thread (the simulation / lockstep thread). ``step``
advances one control period (``cfg.substeps`` physics steps of ``cfg.physics_dt_s``); the
human moves every physics step. Lockstep runs are deterministic: the same config and seed give
bit-identical trajectories. The one exception is rendering on another thread: the world's
thread copies its state with :meth:`World.snapshot_into`, and a renderer thread renders that
copy with its own :meth:`World.new_camera_renderer` (the world process's render thread).

Length: just over 500 lines: the MuJoCo world and its RGB-D renderer, which needs the
world's model and camera and nothing else.
"""

from __future__ import annotations

import math
import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco's GL backend is chosen (headless)

from types import TracebackType

import mujoco
import numpy as np

from rtdom.hal.scene import (
    CAMERA_NAME,
    HUMAN_MOCAP_BODIES,
    OCCLUDER_BODY,
    BoardMount,
    GraspPoint,
    SceneLayout,
    build_scene_xml,
    home_q_rad,
    scene_layout,
    vertex_body_name,
)
from rtdom.motion.description import ARMS, N_ARM_JOINTS, YUMI
from rtdom.world.config import WorldConfig
from rtdom.world.human import ScriptedHuman
from rtdom.world.occluder import OccluderPath

__all__ = ["RgbdRenderer", "World"]


class World:
    """The MuJoCo world for ``cfg`` (see the module docstring for frames and units).

    Construct, :meth:`reset`, then per control period: :meth:`set_joint_targets` for each arm,
    :meth:`step`, and read :meth:`joint_state`, :meth:`tcp_pose`, :meth:`marker_positions`,
    :meth:`render_rgbd`. Use as a context manager (or call :meth:`close`) to free the renderer.

    Attributes: ``cfg``; ``layout`` (:class:`~rtdom.hal.scene.SceneLayout`: frames, grasps,
    object facts); ``xml`` (the compiled MJCF); ``model`` / ``data`` (MuJoCo's, for reading —
    writing to them bypasses the checks of this API). The constructor ends with ``reset(cfg.seed)``.

    ``board`` (calibration only, :class:`~rtdom.hal.scene.BoardMount`): a ChArUco board in
    that arm's gripper and no grasps, the object left to fall (:mod:`rtdom.hal.scene`). Its
    texture goes through a temporary folder that is gone once the model is compiled.
    """

    def __init__(self, cfg: WorldConfig, board: BoardMount | None = None) -> None:
        self.cfg = cfg
        self.board = board
        self.layout: SceneLayout = scene_layout(cfg)
        if board is None:
            self.xml = build_scene_xml(cfg)
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        else:
            with tempfile.TemporaryDirectory(prefix="rtdom-board-") as texture_dir:
                self.xml = build_scene_xml(cfg, board, texture_dir)
                self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        obj = self.layout.object
        self._substeps = cfg.substeps
        # Per-arm addresses in ABB order.
        self._qadr: dict[str, np.ndarray] = {}
        self._vadr: dict[str, np.ndarray] = {}
        self._act: dict[str, np.ndarray] = {}
        self._lower: dict[str, np.ndarray] = {}
        self._upper: dict[str, np.ndarray] = {}
        self._tcp_site: dict[str, int] = {}
        for arm in ARMS:
            names = YUMI.arm(arm).joint_names()
            self._qadr[arm] = np.array([m.joint(n).qposadr[0] for n in names], dtype=np.intp)
            self._vadr[arm] = np.array([m.joint(n).dofadr[0] for n in names], dtype=np.intp)
            self._act[arm] = np.array([m.actuator(n).id for n in names], dtype=np.intp)
            self._lower[arm] = YUMI.arm(arm).lower_rad
            self._upper[arm] = YUMI.arm(arm).upper_rad
            self._tcp_site[arm] = m.site(f"{arm}/tcp").id
        # Object vertices, markers and grasps.
        self._vertex_body = np.array(
            [m.body(vertex_body_name(obj.name, i)).id for i in range(obj.n_vertices)],
            dtype=np.intp,
        )
        self._marker_body = np.array(
            [m.body(vertex_body_name(obj.name, mk.vertex)).id for mk in obj.markers],
            dtype=np.intp,
        )
        self._marker_names = tuple(mk.name for mk in obj.markers)
        self._marker_rgba = np.array([mk.rgba for mk in obj.markers], dtype=float)
        self._grasps: tuple[GraspPoint, ...] = self.layout.grasps
        self._grasp_holder_site = np.array(
            [m.site(g.holder_site).id for g in self._grasps], dtype=np.intp
        )
        self._grasp_vertex_site = np.array(
            [m.site(g.vertex_site).id for g in self._grasps], dtype=np.intp
        )
        # Scripted human (cloth only): mocap rows of hands v2, v3.
        self._human: ScriptedHuman | None = None
        self._mocap_rows = np.zeros(2, dtype=np.intp)
        if self.layout.has_human:
            rest_v2, rest_v3 = self.layout.human_rest_m()
            self._human = ScriptedHuman(
                cfg.human,
                rest_v2,
                rest_v3,
                cfg.seed,
                away_dir=self.layout.T_world_object[:3, 1],
            )
            for i, holder in enumerate(("human_v2", "human_v3")):
                body = m.body(HUMAN_MOCAP_BODIES[holder])
                self._mocap_rows[i] = m.body_mocapid[body.id]
        # Occluder (when configured): its mocap row; the path is drawn per seed in reset().
        self._occluder: OccluderPath | None = None
        self._occluder_row = -1
        if cfg.occluder.enabled:
            self._occluder_row = int(m.body_mocapid[m.body(OCCLUDER_BODY).id])
        # Camera.
        self._cam_id = m.camera(CAMERA_NAME).id
        self._width = cfg.camera.width_px
        self._height = cfg.camera.height_px
        fy = 0.5 * self._height / math.tan(math.radians(float(m.cam_fovy[self._cam_id])) / 2.0)
        # MuJoCo renders square pixels (horizontal FOV follows the aspect ratio); principal
        # point at the image centre, in OpenCV's integer-pixel-centre convention.
        self._intrinsics = (fy, fy, (self._width - 1) / 2.0, (self._height - 1) / 2.0)
        self._renderer: RgbdRenderer | None = None
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0  # no sites in the camera image (TCP, anchors)
        self._T_world_camera = np.eye(4)
        self._time0_s = 0.0
        self.reset(cfg.seed)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: arms at home (targets = home), object at rest, human at rest.

        ``seed`` (default ``cfg.seed``) seeds the scripted human and the occluder's path. The
        object then settles for ``cfg.settle_s`` simulated seconds with the human idle, and
        :attr:`time_s` restarts at 0 (the occluder's clock).
        """
        if seed is None:
            seed = self.cfg.seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: must be a non-negative integer (got {seed!r})")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for arm in ARMS:
            home = np.asarray(home_q_rad(self.cfg)[arm])
            d.qpos[self._qadr[arm]] = home
            d.ctrl[self._act[arm]] = home
        if self._human is not None:
            self._human.reset(int(seed))
            d.mocap_pos[self._mocap_rows] = self._human.rest
        mujoco.mj_forward(m, d)
        n_settle = round(self.cfg.settle_s / self.cfg.physics_dt_s)
        if n_settle > 0:
            mujoco.mj_step(m, d, nstep=n_settle)
            self._sync_positions()
        self._time0_s = float(d.time)
        if self.cfg.occluder.enabled:
            self._occluder = OccluderPath(self.cfg.occluder, int(seed))
            d.mocap_pos[self._occluder_row] = self._occluder.position_m(0.0)
            self._sync_positions()
        # The camera is fixed in the world; record its pose once per reset.
        R_mj = d.cam_xmat[self._cam_id].reshape(3, 3)
        self._T_world_camera[:3, :3] = R_mj @ np.diag([1.0, -1.0, -1.0])
        self._T_world_camera[:3, 3] = d.cam_xpos[self._cam_id]

    def close(self) -> None:
        """Free the renderer (GL context). The world stays usable for physics."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> World:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance one control period: ``cfg.substeps`` physics steps, the human every step."""
        self.step_physics(self._substeps)

    def step_physics(self, n_steps: int) -> None:
        """Advance ``n_steps`` physics steps of ``cfg.physics_dt_s`` [s], the human every step.

        For callers on their own schedule (the real-time world process, the EGM emulator's
        plant), whose period is not one control period. ``step()`` is ``step_physics(substeps)``.
        Raises ValueError for a count that is not a non-negative integer; 0 does nothing.
        """
        if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 0:
            raise ValueError(f"n_steps: must be a non-negative integer (got {n_steps!r})")
        if n_steps == 0:
            return
        m, d = self.model, self.data
        if self._human is None or not self.cfg.human.enabled:
            mujoco.mj_step(m, d, nstep=int(n_steps))
        else:
            dt = self.cfg.physics_dt_s
            rows = self._mocap_rows
            human = self._human
            for _ in range(n_steps):
                d.mocap_pos[rows] = human.step(dt)
                mujoco.mj_step(m, d)
        if self._occluder is not None:
            # Visual only: placing it once per call (not per physics step) changes no physics.
            d.mocap_pos[self._occluder_row] = self._occluder.position_m(self.time_s)
        self._sync_positions()

    def _sync_positions(self) -> None:
        """Recompute body, site and flex-vertex positions from the current qpos (≈ 25 us).

        mj_step computes positions before it integrates, so after it they lag qpos by one
        physics step (0.2 mm for a moving cloth vertex); the readers and the camera would
        otherwise disagree with :meth:`joint_state`. mj_step recomputes them anyway, so this
        does not change the trajectory.
        """
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_flex(self.model, self.data)

    @property
    def time_s(self) -> float:
        """Simulated time since the end of the last reset's settling [s]."""
        return float(self.data.time) - self._time0_s

    # ------------------------------------------------------------------ robot
    def _check_arm(self, arm: str) -> None:
        if arm not in self._qadr:
            raise ValueError(f"arm: unknown arm {arm!r}; valid arms: {', '.join(ARMS)}")

    def set_joint_targets(self, arm: str, q_rad: np.ndarray | tuple[float, ...]) -> None:
        """Set the position targets of ``arm``'s joints, ABB order [rad], clipped to the limits.

        Raises ValueError (naming the argument) for an unknown arm, a wrong length or a
        non-finite value; the targets hold until changed.
        """
        self._check_arm(arm)
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (N_ARM_JOINTS,):
            raise ValueError(f"q_rad: expected {N_ARM_JOINTS} joint angles, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"q_rad: must be finite (got {q.tolist()})")
        self.data.ctrl[self._act[arm]] = np.clip(q, self._lower[arm], self._upper[arm])

    def joint_targets(self, arm: str) -> np.ndarray:
        """The current position targets of ``arm``, ABB order [rad] (a copy)."""
        self._check_arm(arm)
        return self.data.ctrl[self._act[arm]].copy()

    def joint_state(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q [rad], qd [rad/s]) of ``arm``, ABB order (copies)."""
        self._check_arm(arm)
        return self.data.qpos[self._qadr[arm]].copy(), self.data.qvel[self._vadr[arm]].copy()

    def joint_state_into(self, arm: str, q_out: np.ndarray, qd_out: np.ndarray) -> None:
        """Measured q [rad] and qd [rad/s] of ``arm``, ABB order, into ``q_out`` / ``qd_out``.

        The allocation-free form of :meth:`joint_state` for loops (float64 arrays of shape (7,),
        e.g. rows of a preallocated buffer); numpy raises if the shapes are wrong.
        """
        self._check_arm(arm)
        np.take(self.data.qpos, self._qadr[arm], out=q_out)
        np.take(self.data.qvel, self._vadr[arm], out=qd_out)

    def tcp_pose(self, arm: str) -> np.ndarray:
        """T_world_tcp of ``arm`` (4×4, world frame [m])."""
        self._check_arm(arm)
        sid = self._tcp_site[arm]
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[sid]
        return T

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` from the world frame into the robot base frame [m] (a new array)."""
        T = self.layout.T_world_base
        return (np.asarray(p_world, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]

    def tcp_positions_base(self) -> np.ndarray:
        """``r = [left TCP; right TCP]`` (6,), robot base frame [m]: the controllers' action
        space (a new array)."""
        return self.to_base(
            np.stack([self.data.site_xpos[self._tcp_site[a]] for a in ARMS])
        ).ravel()

    def home_q(self, arm: str) -> np.ndarray:
        """The home configuration of ``arm``, ABB order [rad]: TCPs on the object's grasp points
        (:func:`~rtdom.hal.scene.home_q_rad`: the table start has its own)."""
        self._check_arm(arm)
        return np.array(home_q_rad(self.cfg)[arm])

    @property
    def T_world_base(self) -> np.ndarray:
        """Pose of the robot base ``yumi_base_link`` in the world frame (4×4, a copy)."""
        return self.layout.T_world_base.copy()

    @property
    def T_world_object(self) -> np.ndarray:
        """Rest pose of the object frame (world.objects) in the world frame (4×4, a copy)."""
        return self.layout.T_world_object.copy()

    # ------------------------------------------------------------------ object
    @property
    def object_name(self) -> str:
        return self.layout.object.name

    @property
    def marker_names(self) -> tuple[str, ...]:
        """Names of the marked feedback points, in the row order of :meth:`marker_positions`."""
        return self._marker_names

    @property
    def marker_rgba(self) -> np.ndarray:
        """Marker colours (N, 4) in [0, 1], rows as :attr:`marker_names` (a copy)."""
        return self._marker_rgba.copy()

    def marker_positions(self, out: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth positions (N, 3) of the marked feedback points, world frame [m].

        Writes into ``out`` (shape (N, 3), float64) when given, else returns a new array.
        """
        if out is None:
            return self.data.xpos[self._marker_body].copy()
        np.take(self.data.xpos, self._marker_body, axis=0, out=out)
        return out

    def vertex_positions(self) -> np.ndarray:
        """Positions (n_vertices, 3) of all object vertices, world frame [m] (a copy)."""
        return self.data.xpos[self._vertex_body].copy()

    @property
    def grasp_names(self) -> tuple[str, ...]:
        """Grasp point names (v0, v1, … and clamp points such as ``v0_clamp``)."""
        return tuple(g.name for g in self._grasps)

    def grasp_positions(self) -> dict[str, np.ndarray]:
        """Grasped vertices and their holders, world frame [m], each a (3,) array.

        Keys: each grasp name (``v0`` … ``v3``, ``v0_clamp`` …) → the vertex's position, and
        ``<name>_holder`` → the point holding it (the TCP, a clamp point beside it, or the
        human's hand).
        """
        d = self.data
        out: dict[str, np.ndarray] = {}
        for g, hs, vs in zip(
            self._grasps, self._grasp_holder_site, self._grasp_vertex_site, strict=True
        ):
            out[g.name] = d.site_xpos[vs].copy()
            out[f"{g.name}_holder"] = d.site_xpos[hs].copy()
        return out

    def grasp_errors_m(self) -> np.ndarray:
        """Distance [m] between each grasped vertex and its holder, rows as :attr:`grasp_names`."""
        d = self.data
        diff = d.site_xpos[self._grasp_vertex_site] - d.site_xpos[self._grasp_holder_site]
        return np.asarray(np.linalg.norm(diff, axis=1))

    def max_grasp_error_m(self) -> float:
        """Largest distance between a grasped vertex and its holder [m]."""
        return float(self.grasp_errors_m().max())

    @property
    def human(self) -> ScriptedHuman | None:
        """The scripted human (cloth only; None for the other objects)."""
        return self._human

    def human_positions(self) -> np.ndarray | None:
        """The human's hands (rows v2, v3) in the world frame [m], or None without a human."""
        if self._human is None:
            return None
        return self.data.mocap_pos[self._mocap_rows].copy()

    @property
    def occluder(self) -> OccluderPath | None:
        """The occluder's path of this episode (None without an occluder)."""
        return self._occluder

    def occluder_position(self) -> np.ndarray | None:
        """The occluder's centre in the world frame [m] (a copy), or None without one."""
        if self._occluder is None:
            return None
        return self.data.mocap_pos[self._occluder_row].copy()

    def is_finite(self) -> bool:
        """True if the physics state (qpos, qvel, qacc) has no NaN or infinity."""
        d = self.data
        return bool(
            np.all(np.isfinite(d.qpos))
            and np.all(np.isfinite(d.qvel))
            and np.all(np.isfinite(d.qacc))
        )

    # ------------------------------------------------------------------ camera
    @property
    def camera_intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) [px] of the ``width_px`` × ``height_px`` image (OpenCV convention)."""
        return self._intrinsics

    @property
    def camera_resolution(self) -> tuple[int, int]:
        """(width_px, height_px) of the rendered images."""
        return self._width, self._height

    @property
    def T_world_camera(self) -> np.ndarray:
        """Camera pose in the world frame, OpenCV axes (x right, y down, z forward) (a copy)."""
        return self._T_world_camera.copy()

    def render_rgbd(
        self, rgb_out: np.ndarray | None = None, depth_out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render the camera: (rgb uint8 (H, W, 3), depth float32 (H, W) [m]).

        Depth is the distance along the optical axis (camera-frame Z); pixels beyond
        ``cfg.camera.depth_max_m`` (or showing nothing) are 0 (invalid). Row 0 is the top of
        the image. Writes into ``rgb_out`` / ``depth_out`` when given (C-contiguous, right
        shape and dtype), else returns new arrays. The GL context is created on the first call
        and reused; :meth:`close` frees it.
        """
        if self._renderer is None:
            self._renderer = self.new_camera_renderer()
        rgb, depth = self._renderer.render(self.data, rgb_out, depth_out)
        self.clip_depth(depth)
        return rgb, depth

    # ------------------------------------------------------------------ camera on another thread
    def new_snapshot_data(self) -> mujoco.MjData:
        """A new ``MjData`` of this world's model, for :meth:`snapshot_into` (allocate once)."""
        return mujoco.MjData(self.model)

    def snapshot_into(self, data: mujoco.MjData) -> None:
        """Copy the whole physics state into ``data`` (from :meth:`new_snapshot_data`).

        ``mujoco.mj_copyData``: state, controls and every derived quantity (body, geom, site
        and flex-vertex poses, contacts), so a render of ``data`` is exactly what
        :meth:`render_rgbd` would show now. About 13 us for the 13×15 cloth (3 us for the
        towel). World thread; another thread may read ``data`` once this returns, while the
        world keeps stepping its own ``data``.
        """
        mujoco.mj_copyData(data, self.model, self.data)

    def new_camera_renderer(self) -> RgbdRenderer:
        """A new renderer of the world's camera (resolution, scene options as :meth:`render_rgbd`).

        For a thread other than the world's: create it, render with it and close it on that
        one thread (the GL context is current only where it is used). Its ``render(data, …)``
        takes a snapshot from :meth:`snapshot_into`; apply :meth:`clip_depth` to its depth for
        :meth:`render_rgbd`'s result. Creating it makes the GL context (the first failure
        point of a missing GL backend). The world does not own it: the caller closes it.
        """
        return RgbdRenderer(self.model, self._width, self._height, self._cam_id, self._scene_option)

    def clip_depth(self, depth_m: np.ndarray, invalid_out: np.ndarray | None = None) -> None:
        """Zero the pixels of ``depth_m`` [m] beyond ``cfg.camera.depth_max_m`` or NaN, in place.

        The same invalid-pixel rule as :meth:`render_rgbd`. ``invalid_out`` (bool, the shape
        of ``depth_m``) is a scratch buffer, so a render loop allocates nothing; with it every
        step is a numpy ufunc, which releases the GIL on large arrays. Any thread (touches only
        its arguments).
        """
        if invalid_out is None:
            depth_m[~(depth_m <= self.cfg.camera.depth_max_m)] = 0.0
            return
        np.less_equal(depth_m, self.cfg.camera.depth_max_m, out=invalid_out)
        np.logical_not(invalid_out, out=invalid_out)
        np.copyto(depth_m, 0.0, where=invalid_out)


class RgbdRenderer:
    """Offscreen colour + depth of one fixed camera from a single draw.

    :class:`mujoco.Renderer` draws the scene twice for RGB and depth (its depth pass switches
    to segmentation colours); here one ``mjr_render`` fills both buffers and one
    ``mjr_readPixels`` reads them, which saves about a third of the frame time at 640×480 on
    software GL (``rtdom.benchmarks.sim`` measures both). The depth conversion is
    ``mujoco.Renderer``'s: reversed-Z buffer → metric distance along the optical axis [m].
    Not thread-safe; one GL context per instance, freed by :meth:`close`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width_px: int,
        height_px: int,
        camera_id: int,
        scene_option: mujoco.MjvOption,
    ) -> None:
        if width_px > model.vis.global_.offwidth or height_px > model.vis.global_.offheight:
            raise ValueError(
                f"width_px, height_px: {width_px}x{height_px} exceeds the model's offscreen "
                f"buffer {model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self._model = model
        self._con: mujoco.MjrContext | None = None
        self._gl: mujoco.GLContext | None = None
        self._gl = mujoco.GLContext(width_px, height_px)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model=model, maxgeom=10000)
        self._option = scene_option
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._rect = mujoco.MjrRect(0, 0, width_px, height_px)
        self._rgb_raw = np.empty((height_px, width_px, 3), dtype=np.uint8)
        self._depth_raw = np.empty((height_px, width_px), dtype=np.float32)
        self._depth64 = np.empty((height_px, width_px), dtype=np.float64)
        extent = float(model.stat.extent)
        # float32 like glFrustum, then the reversed-Z form of the projection (as Renderer).
        znear = np.float32(model.vis.map.znear * extent)
        zfar = np.float32(model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)

    def render(
        self,
        data: mujoco.MjData,
        rgb_out: np.ndarray | None = None,
        depth_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 (H, W, 3), depth float32 (H, W) [m]) of the current state, top row first."""
        if self._gl is None or self._con is None:
            raise RuntimeError("render: the renderer is closed")
        h, w = self._depth_raw.shape
        rgb = rgb_out if rgb_out is not None else np.empty((h, w, 3), dtype=np.uint8)
        depth = depth_out if depth_out is not None else np.empty((h, w), dtype=np.float32)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb_out: expected uint8 {(h, w, 3)}, got {rgb.dtype} {rgb.shape}")
        if depth.shape != (h, w) or depth.dtype != np.float32:
            raise ValueError(
                f"depth_out: expected float32 {(h, w)}, got {depth.dtype} {depth.shape}"
            )
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self._model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self._scene,
        )
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb_raw, self._depth_raw, self._rect, self._con)
        # GL's rows start at the bottom of the image.
        np.copyto(rgb, self._rgb_raw[::-1])
        np.add(self._depth_raw, self._c, out=self._depth64)
        np.divide(self._d, self._depth64, out=self._depth64)
        np.copyto(depth, self._depth64[::-1], casting="same_kind")
        return rgb, depth

    def __del__(self) -> None:
        # Free the MjrContext under its own GL context before the context itself goes.
        self.close()

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        if self._con is not None and self._gl is not None:
            with self._gl.as_current():
                self._con.free()
        self._con = None
        if self._gl is not None:
            self._gl.free()
        self._gl = None
