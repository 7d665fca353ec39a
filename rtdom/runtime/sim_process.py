"""The simulated-world process (``rtdom sim``): the MuJoCo YuMi and cloth in real time.

Two ways to drive the world:

- **shared memory** (default, the servo's ``mujoco`` backend): the physics advances in real
  time on an absolute monotonic schedule, in chunks of ``[sim].chunk_steps`` physics steps.
  Before each chunk the newest servo reference (``sim_reference``) goes to the arms' position
  actuators (none yet: the arms hold the home pose); after it the measured joints and the sim
  time go to ``sim_feedback``. When a chunk is late (a busy CPU, a camera render without the
  render thread) the next chunks catch up; when the physics falls behind by more than
  ``max_lag_s`` the backlog is dropped (no catch-up burst) and a throttled warning says so.
- **EGM** (``egm=True``, hardware-in-the-loop, the servo's ``egm`` backend): the
  :class:`~rtdom.hal.egm_emulator.EgmEmulator` plays the YuMi controller over UDP and drives
  the world through :class:`~rtdom.hal.mujoco_plant.MuJoCoPlant`, 4 ms per EGM cycle; the
  emulator's absolute schedule sets the pace.

Both publish over Zenoh at ``camera_rate_hz`` of simulated time: RGB-D frames
(:class:`~rtdom.transport.messages.RgbdFrameMsg` on ``rtdom/{robot}/camera/rgbd``, camera pose
in the world frame) and the ground-truth marker positions in the **robot base frame**
(:class:`~rtdom.transport.messages.FeatureMsg` ``gt_markers``: N markers → 3N values [m],
rows in the world's marker order), both stamped with the ``time.monotonic_ns()`` of the
physics state they show.

Threads: the physics (the shared-memory loop, or the emulator's loop and its plant) runs on
the thread that calls :func:`run_sim`. With ``[sim].render_thread`` (default) the camera
renders on one worker thread of its own: when a frame is due the physics thread copies the
physics state into a second ``MjData`` (``mj_copyData``, ≈ 13 us for the cloth) and hands it
over; the worker, which owns its own GL context, renders that snapshot (≈ 4 ms, with the GIL
released inside MuJoCo's render and read-back calls), so the physics keeps its schedule. A
frame due while the worker still renders the previous one is dropped and counted
(``frames_dropped``); nothing queues and the physics never waits. Ground truth is published
from the physics thread (cheap). With ``render_thread = false`` the camera renders on the
physics thread between chunks, or inside the plant's advance, as before (≈ 4 ms of delay per
frame: in EGM mode about 30 robot messages a second go out late).

One world per robot on a host (:mod:`rtdom.runtime.identity`): the process takes the robot's
sim lock before it opens its Zenoh session (the deployment's ``sim`` user, which perception
accepts camera frames from) or creates ``sim_feedback``. A second ``rtdom sim`` for a robot
that has one logs one line naming the running one and exits 2, leaving its segments alone.

Statistics windows (``stats_path``, ``rtdom sim --stats FILE``): each SIGUSR1 asks for a mark
(a snapshot of the counters on the loop thread); at exit the marks and a final block go to
the file as JSON (see :class:`SimStats`).

Length: over 500 lines: one process with two modes (shared memory, EGM) that share the
render worker, the outputs and the stats marks; each part is a class or function of its own
below.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from rtdom.hal.egm_config import EgmEmulatorConfig
from rtdom.hal.egm_emulator import EgmEmulator, EmulatorArmStats
from rtdom.hal.mujoco_plant import MuJoCoPlant
from rtdom.hal.scene import BoardMount
from rtdom.hal.world import RgbdRenderer, World
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.runtime.identity import (
    EXIT_CONFLICT,
    IdentityError,
    ProcessRole,
    claim,
    open_role_session,
)
from rtdom.runtime.marks import Marks, mark_signal, write_atomic
from rtdom.runtime.proc_config import SimConfig
from rtdom.runtime.servo import EXIT_FAILURE, EXIT_OK
from rtdom.runtime.signals import StopFlag, stop_signals
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import ChannelError, TransportError
from rtdom.transport.channels import (
    SIM_FEEDBACK_LEN,
    SIM_FEEDBACK_TIME,
    SIM_REFERENCE_LEN,
    sim_feedback,
    sim_reference,
)
from rtdom.transport.follower import ChannelFollower
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import FramePublisher, MsgPublisher
from rtdom.transport.shm_channel import ShmChannelWriter

if TYPE_CHECKING:
    import zenoh

    from rtdom.config import Config

__all__ = [
    "GT_MARKERS_FEATURE",
    "SimOutputs",
    "SimStats",
    "run_sim",
    "run_sim_process",
    "sim_config_of",
]

log = logging.getLogger("rtdom.sim")

#: Feature name of the ground-truth marker positions (base frame, 3N values [m]).
GT_MARKERS_FEATURE = keys.GROUND_TRUTH_FEATURE
#: EGM mode: emulator run slices between stop checks (and stats marks), in EGM cycles
#: (25 × 4 ms = 0.1 s).
_EGM_SLICE_CYCLES = 25
#: The render thread's first render (GL context, shader compilation) must end within this [s]
#: (generous: a loaded 2-core machine with software GL).
_RENDER_START_TIMEOUT_S = 30.0
#: At shutdown, wait this long for the render thread to finish its frame and exit [s].
_RENDER_JOIN_TIMEOUT_S = 5.0
#: Longest single sleep of the shared-memory loop [s], so a stop request is seen quickly.
_MAX_SLEEP_S = 0.05
#: A servo reference older than this [s] is not applied: it is left over from a servo that is
#: gone (or from before this world started), and the arms keep the targets they have.
_REFERENCE_MAX_AGE_S = 1.0


def sim_config_of(cfg: Config, sim_cfg: SimConfig | None = None) -> SimConfig:
    """``sim_cfg`` if given, else ``cfg.sim`` (once the top-level Config has it), else defaults."""
    chosen = sim_cfg if sim_cfg is not None else getattr(cfg, "sim", None)
    if chosen is None:
        chosen = SimConfig()
    if not isinstance(chosen, SimConfig):
        raise TypeError(f"sim_cfg: must be a SimConfig (got {type(chosen).__name__})")
    return chosen


class _Throttle:
    """At most one log line per interval, counting what it held back (loop thread)."""

    def __init__(self, interval_s: float) -> None:
        self._interval_ns = round(interval_s * 1e9)
        self._last_ns: int | None = None
        self.suppressed = 0

    def ready(self, now_ns: int) -> bool:
        if self._last_ns is not None and now_ns - self._last_ns < self._interval_ns:
            self.suppressed += 1
            return False
        self._last_ns = now_ns
        return True


class _RenderWorker:
    """The render thread of :class:`SimOutputs` (``[sim].render_thread``).

    One snapshot slot, handed over between two threads:

    - the physics thread calls :meth:`submit` when a frame is due: if the worker is idle it
      copies the world's state into the slot (:meth:`World.snapshot_into`) and wakes the
      worker, else it returns False at once (the caller counts a dropped frame);
    - the worker renders the slot with its own :class:`~rtdom.hal.world.RgbdRenderer` (GL
      context created, used and freed on this thread only), marks the slot free again, clips
      the depth and hands the frame to ``publish`` (on the worker thread).

    The slot is written only while the worker is idle and read only while it is busy, so
    the two threads never touch it at the same time; the ``threading.Event`` hand-over
    orders the accesses. Render buffers are preallocated. A render that raises (a GL failure
    mid-run) goes to ``on_error`` and the worker keeps serving.
    """

    def __init__(
        self,
        world: World,
        publish: Callable[[int, int, np.ndarray, np.ndarray], None],
        on_error: Callable[[BaseException], None],
    ) -> None:
        self._world = world
        self._publish = publish
        self._on_error = on_error
        self._snapshot = world.new_snapshot_data()
        width, height = world.camera_resolution
        self._rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self._depth = np.zeros((height, width), dtype=np.float32)
        self._invalid = np.zeros((height, width), dtype=bool)
        self._seq = 0
        self._stamp_ns = 0
        self._idle = threading.Event()  # set: the slot is free for the physics thread
        self._go = threading.Event()  # set: a snapshot (or the close request) is waiting
        self._ready = threading.Event()  # set once the first render ended (or failed)
        self._closing = False
        self._start_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        #: ``threading.get_ident()`` of the render thread once started (tests, diagnostics).
        self.ident: int | None = None
        #: Snapshots rendered (the warm-up render not counted); slowest render [ns].
        self.renders = 0
        self.render_ns_max = 0

    def start(self, timeout_s: float) -> None:
        """Start the thread and wait for its first render (the GL context), caller's thread.

        Re-raises the worker's exception if the renderer could not be made or the first render
        failed (the same error an on-thread first render gives), RuntimeError if it took
        longer than ``timeout_s`` [s].
        """
        if self._thread is not None:
            return
        self._world.snapshot_into(self._snapshot)  # the warm-up render draws the real scene
        thread = threading.Thread(target=self._run, name="sim-render", daemon=True)
        self._thread = thread
        thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"the render thread made no first frame within {timeout_s:g} s")
        if self._start_error is not None:
            thread.join(_RENDER_JOIN_TIMEOUT_S)
            self._thread = None
            raise self._start_error

    def submit(self, seq: int, stamp_ns: int) -> bool:
        """Physics thread, when a frame is due: snapshot the world for the worker if it is
        idle (True), else do nothing (False: the previous frame still renders). Never waits."""
        if not self._idle.is_set():
            return False
        self._idle.clear()
        self._world.snapshot_into(self._snapshot)
        self._seq = seq
        self._stamp_ns = stamp_ns
        self._go.set()
        return True

    def close(self, timeout_s: float = _RENDER_JOIN_TIMEOUT_S) -> bool:
        """Let the frame in flight finish, stop the thread (which frees its GL context) and
        join it within ``timeout_s`` [s]. False (logged) if the thread is still alive then.
        Idempotent; caller's thread."""
        thread = self._thread
        if thread is None:
            return True
        self._closing = True
        self._go.set()
        thread.join(timeout_s)
        self._thread = None
        if thread.is_alive():
            log.error("sim: the render thread did not stop within %g s", timeout_s)
            return False
        return True

    def _run(self) -> None:
        """The render thread: make the renderer, warm up, then serve snapshots until closed."""
        self.ident = threading.get_ident()
        renderer: RgbdRenderer | None = None
        try:
            try:
                renderer = self._world.new_camera_renderer()
                renderer.render(self._snapshot, self._rgb, self._depth)
                self._idle.set()
            except Exception as exc:  # GL backends raise several types (mujoco.FatalError …)
                self._start_error = exc
                return
            finally:
                self._ready.set()
            self._serve(renderer)
        except BaseException:
            log.exception("sim: the render thread failed; no more camera frames")
            raise
        finally:
            self._idle.clear()  # a dead worker takes no snapshot: later frames count as dropped
            if renderer is not None:
                renderer.close()  # on this thread, where its GL context is current

    def _serve(self, renderer: RgbdRenderer) -> None:
        world = self._world
        while True:
            self._go.wait()
            self._go.clear()
            if self._idle.is_set():  # woken with no snapshot waiting: the close request
                if self._closing:
                    return
                continue
            # A snapshot is waiting (submit cleared idle); it is rendered and published even
            # when the close request came right after it, so the final counters add up.
            seq, stamp_ns = self._seq, self._stamp_ns
            t0 = time.monotonic_ns()
            error: BaseException | None = None
            try:
                renderer.render(self._snapshot, self._rgb, self._depth)
            except Exception as exc:  # a GL failure mid-run: report it, keep serving
                error = exc
            # The snapshot is rendered: the physics thread may write the next one while this
            # frame is clipped and published (the next render starts after, on this thread).
            self._idle.set()
            if error is not None:
                self._on_error(error)
            else:
                self.renders += 1
                self.render_ns_max = max(self.render_ns_max, time.monotonic_ns() - t0)
                world.clip_depth(self._depth, self._invalid)
                self._publish(seq, stamp_ns, self._rgb, self._depth)
            # Closing, and no snapshot came in while this frame was published (its go would
            # have merged with the close request's): done.
            if self._closing and self._idle.is_set():
                return


class SimOutputs:
    """Camera frames and ground-truth markers of ``world`` over Zenoh, on simulated time.

    :meth:`maybe_publish` (the physics thread, after each chunk of physics) publishes when the
    world's time reached the next frame time (frame k at k / ``camera_rate_hz`` [s] of sim
    time; frames that a jump in sim time skipped are not made up). The frame and the ground
    truth of one slot share its sequence number and its stamp (the ``time.monotonic_ns()``
    of the physics state). With ``sim_cfg.render_thread`` the frame renders on the render
    thread from a snapshot (see the module docstring; :meth:`warm_up` starts it), else on
    the physics thread inside :meth:`maybe_publish`.

    Counters (ints; read them from any thread): ``frames`` published, ``frames_dropped``
    (due while the render thread was busy; physics thread), ``frame_errors`` (render or
    publication failures; the thread that publishes frames), ``gt_errors``. The first error
    of each kind is logged; nothing raises. Buffers are preallocated.
    """

    def __init__(
        self, world: World, session: zenoh.Session | None, robot: str, sim_cfg: SimConfig
    ) -> None:
        self.world = world
        self.period_s = 1.0 / sim_cfg.camera_rate_hz
        self._next_s = 0.0
        self.seq = 0
        self._frames: FramePublisher | None = None
        self._gt: MsgPublisher | None = None
        if session is not None and sim_cfg.publish_frames:
            self._frames = FramePublisher(session, keys.camera_rgbd(robot))
        if session is not None and sim_cfg.publish_ground_truth:
            self._gt = MsgPublisher(session, keys.features(GT_MARKERS_FEATURE, robot))
        self._worker: _RenderWorker | None = None
        if self._frames is not None and sim_cfg.render_thread:
            self._worker = _RenderWorker(world, self._publish_frame, self._render_failed)
        width, height = world.camera_resolution
        if self._worker is None:
            self._rgb = np.zeros((height, width, 3), dtype=np.uint8)
            self._depth = np.zeros((height, width), dtype=np.float32)
        self._intrinsics = world.camera_intrinsics
        self._T_world_camera = world.T_world_camera
        n = len(world.marker_names)
        self._p_world = np.zeros((n, 3))
        self._p_base = np.zeros((n, 3))
        T = world.T_world_base
        self._R_world_base = T[:3, :3].copy()
        self._t_world_base = T[:3, 3].copy()
        self.frames = 0
        self.frames_dropped = 0
        self.frame_errors = 0
        self.gt_errors = 0
        self._render_ns_max = 0

    @property
    def enabled(self) -> bool:
        return self._frames is not None or self._gt is not None

    @property
    def render_thread(self) -> bool:
        """Whether frames render on the render thread (frames on and ``render_thread``)."""
        return self._worker is not None

    @property
    def render_thread_ident(self) -> int | None:
        """``threading.get_ident()`` of the render thread, None before :meth:`warm_up` or
        when frames render on the physics thread."""
        return None if self._worker is None else self._worker.ident

    @property
    def render_ns_max(self) -> int:
        """Slowest render so far [ns] (the render thread's, or the physics thread's)."""
        return self._worker.render_ns_max if self._worker is not None else self._render_ns_max

    def warm_up(self) -> None:
        """Create the GL context now (the first render), so a missing GL backend fails at
        start with a clear error instead of at the first frame. With the render thread, start
        it and wait for its first render (its exception is re-raised here; RuntimeError if it
        takes over 30 s); else render once on this thread."""
        if self._frames is None:
            return
        if self._worker is not None:
            self._worker.start(_RENDER_START_TIMEOUT_S)
        else:
            self.world.render_rgbd(self._rgb, self._depth)

    def maybe_publish(self) -> None:
        """Publish if a frame is due at the world's current sim time (physics thread)."""
        if not self.enabled:
            return
        t = self.world.time_s
        if t + 1e-9 < self._next_s:
            return
        self._next_s += self.period_s
        if self._next_s <= t:  # sim time jumped (a reset, a drop): next slot in the future
            self._next_s = (math.floor(t / self.period_s) + 1) * self.period_s
        stamp = time.monotonic_ns()
        seq = self.seq
        self.seq += 1
        if self._frames is not None:
            if self._worker is not None:
                if not self._worker.submit(seq, stamp):
                    self.frames_dropped += 1
            else:
                self.world.render_rgbd(self._rgb, self._depth)
                self._render_ns_max = max(self._render_ns_max, time.monotonic_ns() - stamp)
                self._publish_frame(seq, stamp, self._rgb, self._depth)
        if self._gt is not None:
            self.world.marker_positions(out=self._p_world)
            # p_base = R_world_base^T (p_world - t_world_base), row-wise.
            np.subtract(self._p_world, self._t_world_base, out=self._p_world)
            np.matmul(self._p_world, self._R_world_base, out=self._p_base)
            msg = FeatureMsg(GT_MARKERS_FEATURE, self._p_base.reshape(-1), True, "", seq, stamp)
            if not self._gt.put(msg):
                self.gt_errors += 1
                if self.gt_errors == 1:
                    log.warning("sim: ground truth not published: %s", self._gt.last_error)

    def _publish_frame(self, seq: int, stamp_ns: int, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Put one frame (the render thread, or the physics thread without it)."""
        pub = self._frames
        if pub is None:  # closed while a render thread that would not stop was still busy
            return
        frame = RgbdFrameMsg(
            seq=seq,
            stamp_ns=stamp_ns,
            rgb=rgb,
            depth_m=depth,
            intrinsics=self._intrinsics,
            T_world_camera=self._T_world_camera,
        )
        if pub.put(frame):
            self.frames += 1
        else:
            self.frame_errors += 1
            if self.frame_errors == 1:
                log.warning("sim: frame not published: %s", pub.last_error)

    def _render_failed(self, exc: BaseException) -> None:
        """A render on the render thread raised (render thread)."""
        self.frame_errors += 1
        if self.frame_errors == 1:
            log.warning("sim: frame not rendered: %s: %s", type(exc).__name__, exc)

    def finish(self) -> None:
        """Stop the render thread, after the frame in flight (idempotent; loop thread). The
        counters are final once this returns."""
        if self._worker is not None:
            self._worker.close()

    def close(self) -> None:
        """:meth:`finish`, then undeclare the publishers (idempotent)."""
        self.finish()
        for pub in (self._frames, self._gt):
            if pub is not None:
                pub.close()
        self._frames = None
        self._gt = None


class SimStats(Marks):
    """Statistics windows for benchmarks (``run_sim(stats_path=…)``, ``rtdom sim --stats``).

    The SIGUSR1 handler only counts a request (:class:`~rtdom.runtime.marks.Marks`). The
    loop thread calls :meth:`poll` between its chunks (shared memory: at most one 50 ms sleep
    late) or between the emulator's 0.1 s run slices (EGM: a mark is taken at the end of the
    current slice, up to 0.1 s after the signal; its ``t_ns`` is when it was taken, so the
    counters and the time of a mark agree). A mark is the ``take`` snapshot: ``t_ns``
    (``time.monotonic_ns()``), ``sim_time_s``, ``frames``, ``frames_dropped``,
    ``frame_errors``, and in EGM mode ``cycles``, ``overruns`` and ``emulator`` (per arm the
    emulator's :class:`~rtdom.hal.egm_emulator.EmulatorArmStats`: ints, and ``state`` /
    ``stop_reason`` as their string values). Nothing touches the file until :meth:`write`
    at exit: ``{"mode": "egm" | "shm", "marks": [...], "final": {...}}``, written to a
    temporary file beside it and renamed over it (atomic).
    """

    def __init__(self, path: Path, mode: Literal["egm", "shm"]) -> None:
        super().__init__()
        self.path = path
        self.mode = mode

    def write(self, final: dict[str, object]) -> bool:
        """Write the marks and ``final`` as JSON, atomically (exit). False (logged) on an
        OS error; the file is then left as it was."""
        doc = {"mode": self.mode, "marks": self.marks, "final": final}
        try:
            write_atomic(self.path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"))
        except OSError as exc:
            log.error("sim: cannot write the stats file %s: %s", self.path, exc)
            return False
        log.info("sim: wrote %d marks and the final counters to %s", len(self.marks), self.path)
        return True


def _counters(
    world: World, outputs: SimOutputs, emulator: EgmEmulator | None = None
) -> dict[str, object]:
    """The counters of one stats mark (see :class:`SimStats`); loop thread."""
    snap: dict[str, object] = {
        "t_ns": time.monotonic_ns(),
        "sim_time_s": world.time_s,
        "frames": outputs.frames,
        "frames_dropped": outputs.frames_dropped,
        "frame_errors": outputs.frame_errors,
    }
    if emulator is not None:
        snap["cycles"] = emulator.cycles
        snap["overruns"] = emulator.overruns
        snap["emulator"] = {arm: _arm_stats(emulator.stats(arm)) for arm in emulator.cfg.arms}
    return snap


def _arm_stats(stats: EmulatorArmStats) -> dict[str, object]:
    """An :class:`EmulatorArmStats` as JSON values (ints; enums by value)."""
    out: dict[str, object] = {}
    for field in dataclasses.fields(stats):
        value = getattr(stats, field.name)
        out[field.name] = value.value if isinstance(value, enum.Enum) else int(value)
    return out


def run_sim(
    cfg: Config,
    *,
    egm: bool = False,
    seconds: float | None = None,
    stop_event: StopFlag | None = None,
    sensor_host: str | None = None,
    left_port: int | None = None,
    right_port: int | None = None,
    sim_cfg: SimConfig | None = None,
    stats_path: str | Path | None = None,
    board_arm: str | None = None,
) -> int:
    """Run the world process until SIGTERM/SIGINT, ``stop_event``, or ``seconds`` [s] of wall time.

    ``egm``: drive the world through the EGM emulator (robot side) instead of the shared-memory
    channels; ``sensor_host`` / ``left_port`` / ``right_port`` override
    ``cfg.egm_emulator``'s address of the sensor (the servo). ``sim_cfg`` defaults to
    ``cfg.sim`` or :class:`SimConfig`'s defaults. The Zenoh session (``cfg.zenoh``) opens only
    when frames or ground truth are published. ``stats_path``: record statistics windows
    (:class:`SimStats`): while running, each SIGUSR1 takes a mark (handler installed only when
    called from the main thread); at exit the file gets the marks and the final counters.
    ``board_arm``: that arm's gripper holds the ``[calibration.board]`` ChArUco board (the
    scene of ``rtdom calibrate camera --live`` in simulation; the object then has no grasps).

    Returns 0 after a requested stop (or the end of ``seconds``), 1 when something needed
    could not start (GL context, Zenoh session, the channels, the emulator's sockets) or the
    stats file could not be written, 2 when the robot already has a world process on this
    host (nothing created); the reason is logged. The physics runs on the calling
    thread, the camera on a render thread of its own (``sim_cfg.render_thread``) or on the
    calling thread. Raises ValueError for bad arguments (before anything starts).
    """
    sim_cfg = sim_config_of(cfg, sim_cfg)
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"seconds: must be a finite number > 0 (got {seconds!r})")
    stats: SimStats | None = None
    if stats_path is not None:
        path = Path(stats_path)
        if path.is_dir() or not path.parent.is_dir():
            raise ValueError(
                f"stats_path: must name a file in an existing folder (got {str(stats_path)!r})"
            )
        stats = SimStats(path, "egm" if egm else "shm")
    emu_cfg = cfg.egm_emulator
    overrides: dict[str, object] = {}
    if sensor_host is not None:
        overrides["sensor_host"] = sensor_host
    for name, port in (("left_port", left_port), ("right_port", right_port)):
        if port is not None:
            if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
                raise ValueError(f"{name}: must be a UDP port in 1-65535 (got {port!r})")
            overrides[name] = port
    if overrides:
        emu_cfg = dataclasses.replace(emu_cfg, **overrides)  # type: ignore[arg-type]
        emu_cfg.validate()
    board = (
        None
        if board_arm is None
        else BoardMount(cfg.calibration.board, board_arm, cfg.calibration.hang_m)
    )
    stop: StopFlag = stop_event if stop_event is not None else threading.Event()
    try:
        place = claim(cfg, ProcessRole.SIM)  # before the session and any segment exist
    except IdentityError as exc:
        log.error("sim: %s", exc)
        return EXIT_CONFLICT
    with place, stop_signals(stop, "sim"), mark_signal(stats, log):
        return _run(cfg, sim_cfg, emu_cfg if egm else None, stop, seconds, stats, board)


def _run(
    cfg: Config,
    sim_cfg: SimConfig,
    emu_cfg: EgmEmulatorConfig | None,
    stop: StopFlag,
    seconds: float | None,
    stats: SimStats | None,
    board: BoardMount | None = None,
) -> int:
    world = World(cfg.world, board=board)
    if board is not None:
        log.info("sim: the %s gripper holds the calibration board", board.arm)
    session: zenoh.Session | None = None
    outputs: SimOutputs | None = None
    try:
        if sim_cfg.publish_frames or sim_cfg.publish_ground_truth:
            try:
                session = open_role_session(cfg, Role.SIM)
            except TransportError as exc:
                log.error("sim: %s", exc)
                return EXIT_FAILURE
        outputs = SimOutputs(world, session, cfg.robot, sim_cfg)
        try:
            outputs.warm_up()
        except Exception as exc:  # GL backends raise several types (mujoco.FatalError, OSError …)
            log.error(
                "sim: cannot render the camera (%s: %s); set MUJOCO_GL=egl (or osmesa) or "
                "turn [sim].publish_frames off",
                type(exc).__name__,
                exc,
            )
            return EXIT_FAILURE
        log.info(
            "sim: %s world ready for robot %r (physics %g Hz%s)%s",
            cfg.world.object,
            cfg.robot,
            cfg.world.physics_rate_hz,
            ", EGM emulator" if emu_cfg is not None else ", shared memory",
            (
                f"; publishing at {sim_cfg.camera_rate_hz:g} Hz"
                + (" (camera on its render thread)" if outputs.render_thread else "")
            )
            if outputs.enabled
            else "",
        )
        if emu_cfg is not None:
            return _run_egm(world, outputs, emu_cfg, sim_cfg, stop, seconds, stats)
        return _run_shm(world, outputs, cfg.robot, sim_cfg, stop, seconds, stats)
    finally:
        if outputs is not None:
            outputs.close()
        world.close()
        if session is not None:
            session.close()


def _run_shm(
    world: World,
    outputs: SimOutputs,
    robot: str,
    sim_cfg: SimConfig,
    stop: StopFlag,
    seconds: float | None,
    stats: SimStats | None,
) -> int:
    """The real-time loop of the shared-memory mode (see the module docstring)."""
    try:
        feedback_writer = ShmChannelWriter(sim_feedback(robot), SIM_FEEDBACK_LEN, replace=True)
    except (ChannelError, OSError) as exc:
        log.error("sim: cannot create the sim_feedback channel: %s", exc)
        return EXIT_FAILURE
    reference = ChannelFollower(
        sim_reference(robot), SIM_REFERENCE_LEN, stale_after_s=_REFERENCE_MAX_AGE_S
    )

    def take() -> dict[str, object]:
        return _counters(world, outputs)

    try:
        _shm_loop(world, outputs, feedback_writer, reference, sim_cfg, stop, seconds, stats, take)
    finally:
        reference.close()
        feedback_writer.close()
        outputs.finish()  # the frame in flight is counted in the final block
    if stats is not None and not stats.write(take()):
        return EXIT_FAILURE
    return EXIT_OK


def _shm_loop(
    world: World,
    outputs: SimOutputs,
    feedback_writer: ShmChannelWriter,
    reference: ChannelFollower,
    sim_cfg: SimConfig,
    stop: StopFlag,
    seconds: float | None,
    stats: SimStats | None,
    take: Callable[[], dict[str, object]],
) -> None:
    rate_hz = world.cfg.physics_rate_hz
    step_ns = 1e9 / rate_hz
    chunk = sim_cfg.chunk_steps
    max_lag_steps = max(chunk, math.ceil(sim_cfg.max_lag_s * rate_hz))
    pacing = sim_cfg.realtime_pacing
    throttle = _Throttle(sim_cfg.warn_interval_s)
    feedback = np.zeros(SIM_FEEDBACK_LEN)
    fb_q = feedback[: 2 * N_ARM_JOINTS].reshape(len(ARMS), N_ARM_JOINTS)
    fb_qd = feedback[2 * N_ARM_JOINTS : 4 * N_ARM_JOINTS].reshape(len(ARMS), N_ARM_JOINTS)
    ref_rows = reference.values.reshape(len(ARMS), N_ARM_JOINTS)
    max_ref_age_ns = round(_REFERENCE_MAX_AGE_S * 1e9)
    bad_references = 0
    references_applied = 0
    dropped_steps = 0
    behind_events = 0

    def write_feedback() -> None:
        for i, arm in enumerate(ARMS):
            world.joint_state_into(arm, fb_q[i], fb_qd[i])
        feedback[SIM_FEEDBACK_TIME] = world.time_s
        feedback_writer.write(feedback, time.monotonic_ns())

    write_feedback()  # the servo can seed at once, before the first chunk
    start_ns = time.monotonic_ns()
    t0_ns = start_ns
    end_ns = None if seconds is None else start_ns + round(seconds * 1e9)
    steps_done = 0
    while not stop.is_set():
        if stats is not None:
            stats.poll(take)
        now = time.monotonic_ns()
        if end_ns is not None and now >= end_ns:
            break
        if pacing:
            due = int((now - t0_ns) / step_ns) - steps_done
            if due < chunk:
                wake = t0_ns + math.ceil((steps_done + chunk) * step_ns)
                time.sleep(min((wake - now) * 1e-9, _MAX_SLEEP_S))
                continue
            lag = due - chunk
            if lag > max_lag_steps:
                # Behind by more than max_lag_s: drop the backlog rather than race through it.
                t0_ns += round(lag * step_ns)
                dropped_steps += lag
                behind_events += 1
                if throttle.ready(now):
                    log.warning(
                        "sim: physics fell behind real time by %.0f ms; dropped the backlog "
                        "(%d times, %.2f s of sim time dropped so far; %d warnings held back)",
                        lag * step_ns * 1e-6,
                        behind_events,
                        dropped_steps / rate_hz,
                        throttle.suppressed,
                    )
                    throttle.suppressed = 0
        reference.poll(now)
        if reference.has_value and reference.age_ns(now) < max_ref_age_ns:
            if np.isfinite(reference.values).all():
                for i, arm in enumerate(ARMS):
                    world.set_joint_targets(arm, ref_rows[i])
                references_applied += 1
            else:
                bad_references += 1
                if bad_references == 1:
                    log.warning("sim: ignoring a non-finite reference on %s", reference.name)
        world.step_physics(chunk)
        steps_done += chunk
        write_feedback()
        outputs.maybe_publish()
    wall_s = (time.monotonic_ns() - start_ns) * 1e-9
    log.info(
        "sim: stopped after %.2f s wall, %.2f s sim (%d frames, %d dropped, %d backlog "
        "drops, %d chunks with a servo reference, slowest render %.1f ms)",
        wall_s,
        world.time_s,
        outputs.frames,
        outputs.frames_dropped,
        behind_events,
        references_applied,
        outputs.render_ns_max * 1e-6,
    )


def _run_egm(
    world: World,
    outputs: SimOutputs,
    emu_cfg: EgmEmulatorConfig,
    sim_cfg: SimConfig,
    stop: StopFlag,
    seconds: float | None,
    stats: SimStats | None,
) -> int:
    """EGM mode: the emulator's loop runs on this thread in slices, checking ``stop`` (and
    taking the stats marks asked for) between."""
    plant = MuJoCoPlant(world, after_advance=outputs.maybe_publish, arms=emu_cfg.arms)
    emulator = EgmEmulator(emu_cfg, plant)
    try:
        emulator.open()
    except OSError as exc:
        log.error("sim: the EGM emulator cannot open its sockets: %s", exc)
        return EXIT_FAILURE

    def take() -> dict[str, object]:
        return _counters(world, outputs, emulator)

    throttle = _Throttle(sim_cfg.warn_interval_s)
    slice_s = _EGM_SLICE_CYCLES * emu_cfg.cycle_s
    start_ns = time.monotonic_ns()
    end_ns = None if seconds is None else start_ns + round(seconds * 1e9)
    log.info(
        "sim: EGM emulator sending to %s ports %d (left) / %d (right) every %g ms",
        emu_cfg.sensor_host,
        emu_cfg.left_port,
        emu_cfg.right_port,
        emu_cfg.cycle_s * 1e3,
    )
    try:
        first = True
        reported_overruns = 0
        while not stop.is_set():
            now = time.monotonic_ns()
            if end_ns is not None and now >= end_ns:
                break
            run_s = slice_s if end_ns is None else min(slice_s, (end_ns - now) * 1e-9)
            emulator.run_for(run_s, start_sessions=first)
            first = False
            if stats is not None:
                stats.poll(take)
            if emulator.overruns > reported_overruns and throttle.ready(time.monotonic_ns()):
                log.warning(
                    "sim: the EGM emulator skipped %d cycles so far (physics or rendering "
                    "slower than real time; %d warnings held back)",
                    emulator.overruns,
                    throttle.suppressed,
                )
                throttle.suppressed = 0
                reported_overruns = emulator.overruns
    finally:
        emulator.close()
        outputs.finish()  # the frame in flight is counted in the final block
    wall_s = (time.monotonic_ns() - start_ns) * 1e-9
    arm_stats = {arm: emulator.stats(arm) for arm in emu_cfg.arms}
    log.info(
        "sim: EGM stopped after %.2f s wall, %.2f s sim, %d cycles (%d skipped), %d frames "
        "(%d dropped); %s",
        wall_s,
        world.time_s,
        emulator.cycles,
        emulator.overruns,
        outputs.frames,
        outputs.frames_dropped,
        ", ".join(
            f"{arm}: {st.state.value} ({st.stop_reason.value}), {st.references} references"
            for arm, st in arm_stats.items()
        ),
    )
    if stats is not None and not stats.write(take()):
        return EXIT_FAILURE
    return EXIT_OK


def run_sim_process(
    cfg: Config,
    *,
    egm: bool = False,
    seconds: float | None = None,
    sensor_host: str | None = None,
    left_port: int | None = None,
    right_port: int | None = None,
    sim_cfg: SimConfig | None = None,
    stats_path: str | Path | None = None,
) -> None:
    """Process entry point (``multiprocessing`` target, the CLI): log to stderr at INFO unless
    logging is configured, run :func:`run_sim`, exit with its status."""
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
        )
    raise SystemExit(
        run_sim(
            cfg,
            egm=egm,
            seconds=seconds,
            sensor_host=sensor_host,
            left_port=left_port,
            right_port=right_port,
            sim_cfg=sim_cfg,
            stats_path=stats_path,
        )
    )
