"""``rtdom run``: the controller daemon (the process a robot PC runs under systemd).

Start-up allocates everything (Zenoh session, subscribers, queryables, the shared-memory
channels to the servo, the controller, IK, the run's recording) and then runs the 30 Hz
:class:`~rtdom.runtime.loop.ControllerLoop` on the wall-periodic :class:`LoopClock`. After each
tick, in the slack, it answers queued goal and command queries, publishes events, pets the
systemd watchdog and lets the garbage collector run if there is time (the collector is
frozen and disabled otherwise).

Zenoh topology: the daemon is the hub. It listens on ``tcp/127.0.0.1:{zenoh.hub_port}``
(loopback, multicast scouting off) and every other rtdom process connects there; extra
endpoints in ``[zenoh]`` (TLS for another host) are added on top. The session is the
deployment's ``daemon`` Zenoh user (:mod:`rtdom.transport.auth`): only sessions of the
deployment's users get a link, only its ``client`` user's goal and command queries and only
its ``perception`` user's features (``rtdom/{robot}/features/{perception.name}``) reach the
daemon; the daemon never opens a link itself, so it knows the user of every link.

One daemon per robot and per hub port (:mod:`rtdom.runtime.identity`): before it opens the
session or its shared-memory channel to the servo, the daemon takes the robot's daemon lock
and the hub port's lock. A second ``rtdom run`` for the same robot or hub port, or one whose
hub port another program listens on, logs one line naming what runs there and exits 2,
leaving the running deployment and its segments alone.

Stopping: SIGTERM or SIGINT cancels the goal and commands the servo's Ruckig stop (velocity
interface, zero target); the daemon keeps ticking until the servo reports rest or
``daemon.stop_timeout_s`` passes (within 1 s), sends ``STOPPING`` to systemd and exits 0.

Refusing to start (exit 2, one line, nothing left open): the controller is built before
anything is opened; a controller that cannot be built (an offline model file that is
missing or unreadable, or whose dimensions differ from the configured features, e.g. a
forest not trained on the 768-D HOW feature) is logged as one line naming the file and the
config field, and ``rtdom run`` exits 2 without opening Zenoh or the servo channels. A
relative ``model_path`` is resolved against the daemon's working directory (systemd:
``WorkingDirectory``).

Goal-free controllers (the forest policy, see :mod:`rtdom.runtime.loop`): ``rtdom cmd
start`` starts the policy, goals are refused with the reason, and the status says
``drive = policy``.

Inputs: goals and commands arrive decoded and bounded (:mod:`rtdom.transport.messages`);
:meth:`Daemon.handle_goal` checks only what depends on this daemon (the feature name, a
goal-free controller, an internal fault) and the goal manager what depends on it (the
dimension, the capacity); nothing checks the goal's numbers again. Feature messages, goals and commands, and the joints the
servo link returns cannot raise out of the loop (:mod:`rtdom.runtime.loop`, "Inputs"), and
:meth:`Daemon._publish` never raises: a value a message would refuse is left out (a feature
error beyond the bound is published as none, texts are cut to the cap) and a message that
still fails is counted (``publish_errors``), not sent.

Last-resort guard: anything else that raises in a tick, in a goal or command handler or in
the slack work is a bug, and a robot controller must not die of it holding the hub port and
leaving the servo on its last targets. The daemon logs it once with the traceback, cancels
the goal, commands the servo's Ruckig STOP, publishes a ``fault`` event and latches an
*internal fault*: each tick then only reads the servo, commands STOP and publishes the
state (mode ``fault``); goal and command queries are still answered (goals are refused,
``start`` too, with the reason) until ``rtdom cmd reset`` clears the latch and resets the
controller. Further errors while latched are counted (``internal_errors``), not logged again.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rtdom.config import Config
from rtdom.control.base import Controller
from rtdom.control.registry import make_controller
from rtdom.perception.spec import build_feature_set
from rtdom.runtime.clock import LoopClock, TickInfo
from rtdom.runtime.daemon_messages import (
    ZenohFeatures,
    event_message,
    goal_reply,
    run_command,
    state_message,
)
from rtdom.runtime.identity import IdentityError, ProcessRole, claim, open_role_session
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.phase import ArrivalPhaseLock
from rtdom.runtime.recording import RunRecorder
from rtdom.runtime.rt import apply_realtime, collect_in_slack, restore_gc
from rtdom.runtime.sdnotify import SdNotify
from rtdom.runtime.servo_link import ShmServoLink
from rtdom.runtime.signals import stop_signals
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import MessageError, TransportError
from rtdom.transport.channels import ServoCommand
from rtdom.transport.messages import (
    MAX_TEXT_LEN,
    CmdReply,
    CmdRequest,
    Command,
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
)
from rtdom.transport.put_worker import PutWorker
from rtdom.transport.session import LatestValue, MsgPublisher, RequestServer
from rtdom.vocabulary import DaemonMode, EventKind

log = logging.getLogger("rtdom.daemon")

#: Exit status of ``rtdom run`` when the config cannot be run (as for a bad config file).
EXIT_CANNOT_START = 2


class DaemonStartError(RuntimeError):
    """The daemon cannot start with this config; the message is for the operator."""


def build_controller(cfg: Config, feature_dim: int) -> Controller:
    """The configured controller for ``feature_dim`` features and 6 outputs (start-up only).

    Raises :class:`DaemonStartError` with one readable line when the registry refuses
    (unknown name, model file missing or unusable, model dimensions that differ from the
    daemon's features); the line names the controller, the file and the config field.
    """
    c = cfg.controller
    try:
        return make_controller(c, feature_dim, 6)
    except ValueError as exc:  # ModelFileError is a ValueError
        sub = getattr(c, c.name, None)
        path = getattr(sub, "model_path", "") if sub is not None else ""
        where = ""
        if path:
            where = f" (controller.{c.name}.model_path = {path!r}"
            if not os.path.isabs(path):
                where += f", resolved against the working directory {os.getcwd()}"
            where += f"; perception.features = {list(cfg.perception.features)} gives {feature_dim} values)"
        raise DaemonStartError(f"cannot build the {c.name!r} controller: {exc}{where}") from None


class Daemon:
    """The daemon's state and its per-tick slack work (see the module docstring)."""

    def __init__(self, cfg: Config, run_dir: Path | None) -> None:
        self.cfg = cfg
        self.stop_requested = threading.Event()
        if cfg.perception.points.cloud != "markers":
            # The perception process finds markers in the frame; the object's vertices are
            # the simulated world's ground truth, which only lockstep has.
            raise ValueError(
                f"perception.points.cloud: {cfg.perception.points.cloud!r} is lockstep only; "
                "the daemon's perception reads the markers (cloud = 'markers')"
            )
        n_markers = len(cfg.perception.markers.colours_rgb)
        self.feature_dim = build_feature_set(cfg.perception, n_points=n_markers).dim
        # First, before any session or channel exists: a controller that cannot be built
        # (a missing model file) must stop the start-up with nothing to clean up.
        controller = build_controller(cfg, self.feature_dim)
        # Then this robot's and this hub port's place, before the session and the servo
        # channel exist: a second daemon must leave the running one's segments alone.
        try:
            self.claim = claim(cfg, ProcessRole.DAEMON)
        except IdentityError as exc:
            raise DaemonStartError(str(exc)) from None
        try:
            self.session = open_role_session(cfg, Role.DAEMON)
        except TransportError as exc:
            self.claim.release()
            raise DaemonStartError(_session_error(cfg, exc)) from None
        robot = cfg.robot
        self.feature_sub: LatestValue[FeatureMsg] = LatestValue(
            self.session, keys.features(cfg.perception.name, robot), FeatureMsg
        )
        self.features = ZenohFeatures(self.feature_sub, self.feature_dim)
        self.goal_server: RequestServer[GoalRequest, GoalReply] = RequestServer(
            self.session, keys.goal(robot), GoalRequest, GoalReply
        )
        self.cmd_server: RequestServer[CmdRequest, CmdReply] = RequestServer(
            self.session, keys.cmd(robot), CmdRequest, CmdReply
        )
        #: The state and events are put from this thread, not the loop's (put_worker's
        #: docstring: a put to another process is network I/O and a GIL handover; fewer
        #: publish-stage misses without real-time priority, no change with it).
        self.put_worker = PutWorker("rtdom-daemon-put")
        self.state_pub = MsgPublisher(self.session, keys.state(robot), worker=self.put_worker)
        self.events_pub = MsgPublisher(self.session, keys.events(robot), worker=self.put_worker)
        self.link = ShmServoLink(robot)
        #: The run's MCAP recording (:mod:`rtdom.runtime.recording`); None without a run folder.
        self.recorder = (
            RunRecorder(
                run_dir,
                {
                    "rate_hz": cfg.loop.rate_hz,
                    "controller": cfg.controller.name,
                    "robot": robot,
                    "feature": cfg.perception.name,
                },
                queue_len=cfg.daemon.record_queue_len,
                chunk_kb=cfg.daemon.record_chunk_kb,
            )
            if run_dir is not None
            else None
        )
        #: Where messages are recorded: the recorder, or None (``daemon.record_messages``
        #: off: the tick rows only).
        self.messages_rec = self.recorder if cfg.daemon.record_messages else None
        self._recorded_feature: FeatureMsg | None = None
        self.loop = ControllerLoop(
            cfg,
            controller,
            self.features,
            self.link,
            publish=self._publish,
            telemetry=self.recorder,
            wait_for_features=True,
        )
        self.clock = LoopClock.from_config(cfg.loop)
        self._state_seq = 0
        self._phase_seq = -1
        self.phase = ArrivalPhaseLock(
            self.clock.period_ns,
            quantile=cfg.loop.phase_quantile,
            margin_ns=round(cfg.loop.phase_lead_ms * 1e6),
        )
        #: Why the last-resort guard latched (None: not latched); see the module docstring.
        self.internal_fault: str | None = None
        #: Exceptions the guard caught (all of them, logged or not).
        self.internal_errors = 0
        #: State or event messages that could not be built or sent.
        self.publish_errors = 0
        self._fault_q = np.zeros((2, 7))  # joints read while latched (keeps at_rest current)

    def lock_phase(self) -> None:
        """Phase-lock the schedule to feature arrivals (slack work, once per tick).

        Each new feature's receive time goes into the :class:`ArrivalPhaseLock`, which moves
        the schedule (at most 0.5 ms per tick, so ticks never bunch) until ticks start
        ``loop.phase_lead_ms`` after the ``loop.phase_quantile`` of the recent arrival phases
        (:mod:`rtdom.runtime.phase`): the loop settles within a few seconds and follows a
        camera whose clock drifts.
        """
        s = self.features.sample
        if not self.cfg.loop.phase_lock or s.seq == self._phase_seq or s.recv_ns == 0:
            return
        self._phase_seq = s.seq
        self.phase.observe(s.recv_ns)
        self.clock.shift_phase(self.phase.correction_ns(self.clock.next_slot_ns()))
        # Periodic: most arrivals within the frame wait of each other (a steady camera; a
        # stream slower than the loop or irregular spreads over the period).
        self.loop.frames_periodic = self.phase.spread_ns < self.loop.feature_wait_ns

    # -- slack work ------------------------------------------------------------------------

    def _publish(self, loop: ControllerLoop) -> None:
        """Publish stage: the state message, then pending events. Never raises (loop thread):
        values the messages would refuse are left out, and a message that still cannot be
        built is counted in ``publish_errors`` and logged (the first, then every 1000th)."""
        self._state_seq += 1
        try:
            msg = state_message(loop, self._state_seq, self.clock.overruns)
        except MessageError as exc:
            self._publish_failed(f"state message: {exc}")
        else:
            self.state_pub.put(msg)
            if self.messages_rec is not None:
                self.messages_rec.put("state", msg)
        while loop.events:
            ev = loop.events.popleft()
            try:
                event = event_message(ev)
            except MessageError as exc:
                self._publish_failed(f"event {ev.kind.value}: {exc}")
                continue
            self.events_pub.put(event)
            if self.messages_rec is not None:
                self.messages_rec.put("events", event)
            log.info("event %s: %s", ev.kind.value, ev.text)

    def _publish_failed(self, what: str) -> None:
        self.publish_errors += 1
        if self.publish_errors == 1 or self.publish_errors % 1000 == 0:
            log.error("could not publish (%d so far): %s", self.publish_errors, what)

    def handle_goal(self, req: GoalRequest) -> GoalReply:
        """Accept or refuse a decoded goal (slack work, loop thread).

        The decoder checked the goal; this checks only what depends on the daemon: no
        latched internal fault, then :func:`~rtdom.runtime.daemon_messages.goal_reply`.
        """
        if self.internal_fault is not None:
            return GoalReply.rejected(self._fault_refusal())
        return goal_reply(self.loop, self.cfg.perception.name, req)

    def status_map(self) -> Mapping[str, str | int | float | bool]:
        loop = self.loop
        err = loop.out.feature_error
        step = loop.out.action_m
        return {
            "mode": loop.out.mode.value,
            # Why the mode is fault ("" if it is not); only `rtdom cmd reset` clears it.
            "fault": loop.fault,
            "drive": loop.drive,
            "hold": loop.out.hold.name.lower(),
            "goal_id": loop.goal_id,
            "goal_status": loop.goals.status.value,
            "feature_error": float(err) if math.isfinite(err) else -1.0,
            "action_m": float(step) if math.isfinite(step) else -1.0,
            "ticks": loop.ticks,
            "overruns": self.clock.overruns,
            "deadline_misses": int(loop.monitor.ticks_with_miss),
            "learned": loop.learned,
            "controller": loop.controller.name,
            "goal_free": loop.goal_free,
            "feature": self.cfg.perception.name,
            "feature_dim": self.feature_dim,
        }

    def handle_cmd(self, req: CmdRequest) -> CmdReply:
        """Run a decoded command (slack work, loop thread). With a latched internal fault,
        ``reset`` clears it, ``start`` is refused and the others run as usual."""
        loop = self.loop
        if self.internal_fault is not None:
            if req.command is Command.START:
                return CmdReply(ok=False, reason=self._fault_refusal(), status=self.status_map())
            if req.command is Command.RESET:
                log.info("reset: clearing the internal fault (%s)", self.internal_fault)
                self.internal_fault = None
            elif req.command is Command.STATUS:
                return CmdReply(ok=True, reason=self._fault_refusal(), status=self.status_map())
        run_command(loop, req.command)
        return CmdReply(ok=True, reason="", status=self.status_map())

    def slack_work(self) -> None:
        self.goal_server.poll(self._recorded_goal, max_requests=4)
        self.cmd_server.poll(self._recorded_cmd, max_requests=4)
        self._record_feature()

    # -- the recording (module docstring of rtdom.runtime.recording) -------------------------

    def _record_feature(self) -> None:
        """Hand the feature message this tick took to the recorder (once per message)."""
        msg = self.features.last_msg
        rec = self.messages_rec
        if rec is not None and msg is not None and msg is not self._recorded_feature:
            self._recorded_feature = msg
            rec.put("features", msg, self.features.sample.recv_ns or None)

    def _recorded_goal(self, req: GoalRequest) -> GoalReply:
        reply = self._guarded_goal(req)
        if self.messages_rec is not None:
            self.messages_rec.put("goal", req)
            self.messages_rec.put("goal_reply", reply)
        return reply

    def _recorded_cmd(self, req: CmdRequest) -> CmdReply:
        reply = self._guarded_cmd(req)
        if self.messages_rec is not None:
            self.messages_rec.put("cmd", req)
            self.messages_rec.put("cmd_reply", reply)
        return reply

    # -- the last-resort guard (module docstring) --------------------------------------------

    def _guarded_goal(self, req: GoalRequest) -> GoalReply:
        try:
            return self.handle_goal(req)
        except Exception as exc:  # a handler bug: latch the fault, still answer the client
            self._internal_error(exc, "goal handler")
            return GoalReply.rejected(self._fault_refusal())

    def _guarded_cmd(self, req: CmdRequest) -> CmdReply:
        try:
            return self.handle_cmd(req)
        except Exception as exc:
            self._internal_error(exc, f"{req.command.value} command")
            return CmdReply.rejected(self._fault_refusal())

    def _fault_refusal(self) -> str:
        return (
            f"daemon in fault after an internal error ({self.internal_fault}); the arms were "
            "stopped: send `rtdom cmd reset`"
        )[:MAX_TEXT_LEN]

    def tick_guarded(self, info: TickInfo) -> None:
        """One tick: the loop's, or while the internal fault is latched, only STOP and the
        state. An exception latches the fault (loop thread)."""
        try:
            if self.internal_fault is None:
                self.loop.tick(info)
            else:
                self._fault_tick(info)
        except Exception as exc:
            self._internal_error(exc, "tick")

    def _fault_tick(self, info: TickInfo) -> None:
        """A tick with the internal fault latched: command STOP, publish the state as mode
        ``fault``, read the servo (so shutdown sees it come to rest). STOP first: whatever
        fails after it, the servo has been told to brake this tick."""
        loop = self.loop
        loop.last_tick = info
        loop.out.mode = DaemonMode.FAULT
        loop.link.write(loop.q_target, ServoCommand.STOP)
        self._publish(loop)
        loop.link.read(self._fault_q)

    def _internal_error(self, exc: Exception, where: str) -> None:
        """Latch the internal fault for ``exc`` (raised in ``where``): log it once with the
        traceback, cancel the goal, command STOP, publish a fault event. Never raises."""
        self.internal_errors += 1
        if self.internal_fault is not None:
            return  # latched already: counted, not logged again
        self.internal_fault = f"{where}: {type(exc).__name__}: {exc}"[:300]
        log.error(
            "internal error in the %s: stopping the arms, fault until `rtdom cmd reset`",
            where,
            exc_info=exc,
        )
        loop = self.loop
        loop.out.mode = DaemonMode.FAULT
        for action in (
            loop.stop,  # cancels the goal; the loop's own command becomes STOP too
            lambda: loop.link.write(loop.q_target, ServoCommand.STOP),
            lambda: self.events_pub.put(
                EventMsg(
                    kind=EventKind.FAULT,
                    text=f"internal error, arms stopped: {self.internal_fault}"[:MAX_TEXT_LEN],
                    stamp_ns=time.monotonic_ns(),
                    data={"internal_errors": self.internal_errors},
                )
            ),
        ):
            try:
                action()
            except Exception as nested:  # keep going: the STOP matters more than the event
                self.internal_errors += 1
                log.error("while stopping after the internal error: %r", nested)

    # -- lifecycle -------------------------------------------------------------------------

    def run(self, seconds: float | None, notify: SdNotify) -> int:
        for line in apply_realtime(self.cfg.loop.realtime, logger=log):
            log.info("%s", line)
        end_ns = None if seconds is None else time.monotonic_ns() + round(seconds * 1e9)
        scale = self.cfg.servo.smoother.speed_scale
        if scale < 1.0:
            log.warning(
                "bring-up speed scale %g: steps of at most %.2f mm per tick (servo: joint "
                "limits x%g); set [servo.smoother] speed_scale = 1 when the cell is proven",
                scale,
                self.cfg.envelope.max_step_m * scale * 1e3,
                scale,
            )
        notify.ready(status=f"rtdom daemon: {self.cfg.robot}, {self.cfg.controller.name}")
        log.info(
            "daemon running: robot %s, controller %s, feature %s (%d-D), %g Hz",
            self.cfg.robot,
            self.cfg.controller.name,
            self.cfg.perception.name,
            self.feature_dim,
            self.cfg.loop.rate_hz,
        )
        self.clock.start()
        mon = self.loop.monitor
        rec = self.recorder
        while not self.stop_requested.is_set():
            info = self.clock.tick()
            if rec is not None:
                rec.busy()  # the recorder's writer waits for the slack (recording docstring)
            self.tick_guarded(info)
            try:
                self.slack_work()
                self.lock_phase()
            except Exception as exc:  # the last-resort guard (module docstring)
                self._internal_error(exc, "slack work")
            notify.watchdog_if_due(time.monotonic_ns())
            collect_in_slack(mon.slack_ns())
            if rec is not None:
                rec.idle()
            if end_ns is not None and time.monotonic_ns() >= end_ns:
                break
        return self._shutdown(notify)

    def _shutdown(self, notify: SdNotify) -> int:
        notify.stopping()
        log.info("stopping: bringing the arms to rest")
        self.loop.stop()
        deadline = time.monotonic_ns() + round(self.cfg.daemon.stop_timeout_s * 1e9)
        while time.monotonic_ns() < deadline:
            info = self.clock.tick()
            self.tick_guarded(info)
            if not self.link.attached or (self.link.stopping and self.link.at_rest()):
                break
        self.close()
        log.info("stopped after %d ticks (%d overruns)", self.loop.ticks, self.clock.overruns)
        return 0

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
            if self.recorder.dropped:
                log.warning("recording: %d records dropped (queue full)", self.recorder.dropped)
        self.put_worker.close()  # the last state and events out before the keys go
        for closer in (
            self.feature_sub,
            self.goal_server,
            self.cmd_server,
            self.state_pub,
            self.events_pub,
        ):
            closer.close()
        self.link.close()
        self.session.close()
        self.claim.release()
        restore_gc()


def _session_error(cfg: Config, exc: TransportError) -> str:
    """One line for a hub session that Zenoh refused (the port taken by another program)."""
    port = cfg.zenoh.hub_port
    if port and "Address already in use" in str(exc):
        return (
            f"hub port {port} (tcp/127.0.0.1:{port}) is in use by another program; stop "
            "it, or set [zenoh].hub_port to a free port"
        )
    return " ".join(str(exc).split())


def run_daemon(cfg: Config, *, seconds: float | None = None, run_dir: Path | None = None) -> int:
    """Run the daemon until SIGTERM/SIGINT (or ``seconds``); returns the exit status.

    0 after a stop; :data:`EXIT_CANNOT_START` (logged, one line) when the controller cannot
    be built from the config (see :func:`build_controller`), when this robot or hub port
    already has a daemon, when the hub port is taken by another program, or when the
    deployment's users file is unusable (module docstring).
    """
    notify = SdNotify()
    try:
        daemon = Daemon(cfg, run_dir)
    except DaemonStartError as exc:
        log.error("rtdom run: %s", exc)
        return EXIT_CANNOT_START

    try:
        with stop_signals(daemon.stop_requested, "daemon"):
            return daemon.run(seconds, notify)
    finally:
        gc.enable()
