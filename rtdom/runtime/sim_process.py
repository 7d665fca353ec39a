"""The simulated-world process (``rtdom sim``): the MuJoCo YuMi and cloth in real time.

Two ways to drive the world:

- **shared memory** (default, the servo's ``mujoco`` backend): the physics advances in real
  time on an absolute monotonic schedule, in chunks of ``[sim].chunk_steps`` physics steps.
  Before each chunk the newest servo reference (``sim_reference``) goes to the arms' position
  actuators (none yet: the arms hold the home pose); after it the measured joints and the sim
  time go to ``sim_feedback``. When a chunk is late (a camera render, a busy CPU) the next
  chunks catch up; when the physics falls behind by more than ``max_lag_s`` the backlog is
  dropped (no catch-up burst) and a throttled warning says so.
- **EGM** (``egm=True``, hardware-in-the-loop, the servo's ``egm`` backend): the
  :class:`~rtdom.hal.egm_emulator.EgmEmulator` plays the YuMi controller over UDP and drives
  the world through :class:`~rtdom.hal.mujoco_plant.MuJoCoPlant`, 4 ms per EGM cycle; the
  emulator's absolute schedule sets the pace.

Both publish over Zenoh at ``camera_rate_hz`` of simulated time: RGB-D frames
(:class:`~rtdom.transport.messages.RgbdFrameMsg` on ``rtdom/{robot}/camera/rgbd``, camera pose
in the world frame) and the ground-truth marker positions in the **robot base frame**
(:class:`~rtdom.transport.messages.FeatureMsg` ``gt_markers``: N markers → 3N values [m],
rows in the world's marker order), both stamped with the ``time.monotonic_ns()`` of the
physics state they show. MuJoCo's GL context and MjData stay on the one thread that runs
:func:`run_sim` (rendering happens between physics chunks, or inside the plant's advance).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from rtdom.hal.egm_config import EgmEmulatorConfig
from rtdom.hal.egm_emulator import EgmEmulator
from rtdom.hal.mujoco_plant import MuJoCoPlant
from rtdom.hal.sim_backend import ChannelFollower
from rtdom.hal.world import World
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.runtime.proc_config import SimConfig
from rtdom.runtime.servo import EXIT_FAILURE, EXIT_OK, StopFlag, install_stop_signals
from rtdom.transport import keys
from rtdom.transport.base import ChannelError, TransportError
from rtdom.transport.channels import (
    SIM_FEEDBACK_LEN,
    SIM_FEEDBACK_TIME,
    SIM_REFERENCE_LEN,
    sim_feedback,
    sim_reference,
)
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import FramePublisher, MsgPublisher, open_session
from rtdom.transport.shm_channel import ShmChannelWriter

if TYPE_CHECKING:
    import zenoh

    from rtdom.config import Config

__all__ = ["GT_MARKERS_FEATURE", "SimOutputs", "run_sim", "run_sim_process", "sim_config_of"]

log = logging.getLogger("rtdom.sim")

#: Feature name of the ground-truth marker positions (base frame, 3N values [m]).
GT_MARKERS_FEATURE = "gt_markers"
#: EGM mode: emulator run slices between stop checks, in EGM cycles (25 × 4 ms = 0.1 s).
_EGM_SLICE_CYCLES = 25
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


class SimOutputs:
    """Camera frames and ground-truth markers of ``world`` over Zenoh, on simulated time.

    :meth:`maybe_publish` (the physics thread, after each chunk of physics) renders and
    publishes when the world's time reached the next frame time (frame k at k /
    ``camera_rate_hz`` [s] of sim time; frames that a jump in sim time skipped are not made up).
    Render buffers and the marker buffers are preallocated. Publication failures are counted
    (``frame_errors``, ``gt_errors``) and the first of each kind is logged; nothing raises.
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
        width, height = world.camera_resolution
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
        self.frame_errors = 0
        self.gt_errors = 0
        self.render_ns_max = 0

    @property
    def enabled(self) -> bool:
        return self._frames is not None or self._gt is not None

    def warm_up(self) -> None:
        """Create the GL context on this thread now (the first render), so a missing GL
        backend fails at start with a clear error instead of at the first frame."""
        if self._frames is not None:
            self.world.render_rgbd(self._rgb, self._depth)

    def maybe_publish(self) -> None:
        """Render and publish if a frame is due at the world's current sim time."""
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
            self.world.render_rgbd(self._rgb, self._depth)
            self.render_ns_max = max(self.render_ns_max, time.monotonic_ns() - stamp)
            frame = RgbdFrameMsg(
                seq=seq,
                stamp_ns=stamp,
                rgb=self._rgb,
                depth_m=self._depth,
                intrinsics=self._intrinsics,
                T_world_camera=self._T_world_camera,
            )
            if self._frames.put(frame):
                self.frames += 1
            else:
                self.frame_errors += 1
                if self.frame_errors == 1:
                    log.warning("sim: frame not published: %s", self._frames.last_error)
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

    def close(self) -> None:
        for pub in (self._frames, self._gt):
            if pub is not None:
                pub.close()
        self._frames = None
        self._gt = None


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
) -> int:
    """Run the world process until SIGTERM/SIGINT, ``stop_event``, or ``seconds`` [s] of wall time.

    ``egm``: drive the world through the EGM emulator (robot side) instead of the shared-memory
    channels; ``sensor_host`` / ``left_port`` / ``right_port`` override
    ``cfg.egm_emulator``'s address of the sensor (the servo). ``sim_cfg`` defaults to
    ``cfg.sim`` or :class:`SimConfig`'s defaults. The Zenoh session (``cfg.zenoh``) opens only
    when frames or ground truth are published.

    Returns 0 after a requested stop (or the end of ``seconds``), 1 when something needed
    could not start (GL context, Zenoh session, the channels, the emulator's sockets); the
    reason is logged. Everything MuJoCo runs on the calling thread. Raises ValueError for bad
    arguments (before anything starts).
    """
    sim_cfg = sim_config_of(cfg, sim_cfg)
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"seconds: must be a finite number > 0 (got {seconds!r})")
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
    stop: StopFlag = stop_event if stop_event is not None else threading.Event()
    with install_stop_signals(stop, "sim"):
        return _run(cfg, sim_cfg, emu_cfg if egm else None, stop, seconds)


def _run(
    cfg: Config,
    sim_cfg: SimConfig,
    emu_cfg: EgmEmulatorConfig | None,
    stop: StopFlag,
    seconds: float | None,
) -> int:
    world = World(cfg.world)
    session: zenoh.Session | None = None
    outputs: SimOutputs | None = None
    try:
        if sim_cfg.publish_frames or sim_cfg.publish_ground_truth:
            try:
                session = open_session(cfg.zenoh.as_client())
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
            f"; publishing at {sim_cfg.camera_rate_hz:g} Hz" if outputs.enabled else "",
        )
        if emu_cfg is not None:
            return _run_egm(world, outputs, emu_cfg, sim_cfg, stop, seconds)
        return _run_shm(world, outputs, cfg.robot, sim_cfg, stop, seconds)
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
    try:
        _shm_loop(world, outputs, feedback_writer, reference, sim_cfg, stop, seconds)
    finally:
        reference.close()
        feedback_writer.close()
    return EXIT_OK


def _shm_loop(
    world: World,
    outputs: SimOutputs,
    feedback_writer: ShmChannelWriter,
    reference: ChannelFollower,
    sim_cfg: SimConfig,
    stop: StopFlag,
    seconds: float | None,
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
        "sim: stopped after %.2f s wall, %.2f s sim (%d frames, %d backlog drops, "
        "%d chunks with a servo reference, slowest render %.1f ms)",
        wall_s,
        world.time_s,
        outputs.frames,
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
) -> int:
    """EGM mode: the emulator's loop runs on this thread in slices, checking ``stop`` between."""
    plant = MuJoCoPlant(world, after_advance=outputs.maybe_publish, arms=emu_cfg.arms)
    emulator = EgmEmulator(emu_cfg, plant)
    try:
        emulator.open()
    except OSError as exc:
        log.error("sim: the EGM emulator cannot open its sockets: %s", exc)
        return EXIT_FAILURE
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
    wall_s = (time.monotonic_ns() - start_ns) * 1e-9
    stats = {arm: emulator.stats(arm) for arm in emu_cfg.arms}
    log.info(
        "sim: EGM stopped after %.2f s wall, %.2f s sim, %d cycles (%d skipped), %d frames; %s",
        wall_s,
        world.time_s,
        emulator.cycles,
        emulator.overruns,
        outputs.frames,
        ", ".join(
            f"{arm}: {st.state.value} ({st.stop_reason.value}), {st.references} references"
            for arm, st in stats.items()
        ),
    )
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
        )
    )
