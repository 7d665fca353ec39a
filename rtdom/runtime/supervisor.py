"""Start, watch and stop the real process deployment: sim world, servo, perception, daemon.

``rtdom demo`` and ``tools/bench_loop.py`` use :class:`Deployment`, which runs the same four
commands a robot PC runs (``rtdom sim`` standing in for the robot and camera), each in its
own process with its log in ``<out>/logs/``, all from one effective config written to
``<out>/config.toml``. The supervisor itself is a Zenoh client of the daemon (the
deployment's ``client`` user): it watches the 30 Hz state messages and sends goals like
``rtdom goal`` does.

One deployment per robot name and hub port (:mod:`rtdom.runtime.identity`): before it
writes anything or starts a child, :class:`Deployment` takes the robot's supervisor lock
and refuses (:class:`~rtdom.runtime.identity.DeploymentConflict`, one line) when a
deployment of the same robot name or the same hub port runs on this host, or another
program listens on the hub port. Its children take their own locks as they start. With
``[zenoh].credentials_dir`` empty it makes the robot's users file if there is none, so the
children find it.

Stopping order: daemon first (SIGTERM: it brakes the arms through the servo and exits 0),
then perception, servo and sim; anything still running after its grace period is killed
and reported.

``stats=True`` (benchmarks): the servo and the world process record statistics windows —
:meth:`Deployment.mark` sends both SIGUSR1, each takes a snapshot of its counters on its own
loop thread, and at exit they write ``<out>/servo_stats.npz`` and ``<out>/sim_stats.json``
(:func:`rtdom.runtime.servo_stats.read_servo_stats`; the sim's file is JSON).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtdom.config import Config
from rtdom.runtime.identity import (
    DeploymentConflict,
    ProcessRole,
    claim,
    open_role_session,
    running,
)
from rtdom.schema import to_dict
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import RequestTimeout, TransportError
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    Command,
    GoalReply,
    GoalRequest,
    RgbdFrameMsg,
    StateMsg,
)
from rtdom.transport.session import LatestValue, request
from rtdom.vocabulary import GoalMode

#: Start order; stop order is daemon first, then the reverse of the rest.
PROCESSES = ("daemon", "sim", "servo", "perception")
GRACE_S = 3.0


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    exit_code: int | None = None
    stop_s: float = field(default=float("nan"))


class Deployment:
    """The four rtdom processes on one host, supervised (see the module docstring).

    Raises :class:`~rtdom.runtime.identity.DeploymentConflict` (one line) when a deployment
    of ``cfg.robot`` or of its hub port runs here, ``IdentityError`` / ``TransportError``
    when the runtime folder, the users file or the session cannot be had; nothing is
    started or written then.
    """

    def __init__(
        self,
        cfg: Config,
        out_dir: Path,
        *,
        processes: tuple[str, ...] = PROCESSES,
        stats: bool = False,
        sim_args: tuple[str, ...] = (),
    ) -> None:
        import tomli_w

        why = running(cfg)
        if why is not None:
            raise DeploymentConflict(why)
        # Two supervisors that both passed the look: only one gets the lock.
        self.claim = claim(cfg, ProcessRole.SUPERVISOR)
        try:
            self.session = open_role_session(cfg, Role.CLIENT)  # makes the users file
        except BaseException:
            self.claim.release()
            raise
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.logs = self.out_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.config_path = self.out_dir / "config.toml"
        self.config_path.write_text(tomli_w.dumps(to_dict(cfg)), encoding="utf-8")
        self.run_dir = self.out_dir / "daemon"
        self.processes = processes
        self.stats = stats
        self.sim_args = tuple(sim_args)  # extra `rtdom sim` flags (e.g. --board left)
        self.servo_stats_path = self.out_dir / "servo_stats.npz"
        self.sim_stats_path = self.out_dir / "sim_stats.json"
        self.children: dict[str, Child] = {}
        self.state: LatestValue[StateMsg] = LatestValue(
            self.session, keys.state(cfg.robot), StateMsg
        )
        self.frames: LatestValue[RgbdFrameMsg] = LatestValue(
            self.session, keys.camera_rgbd(cfg.robot), RgbdFrameMsg
        )
        self.last_state: StateMsg | None = None

    # -- processes -------------------------------------------------------------------------

    def _argv(self, name: str) -> list[str]:
        base = [sys.executable, "-m", "rtdom.cli"]
        cfg = ["--config", str(self.config_path)]
        if name == "daemon":
            return [*base, "run", *cfg, "--run-dir", str(self.run_dir)]
        extra: list[str] = []
        if self.stats and name == "servo":
            extra = ["--stats", str(self.servo_stats_path)]
        elif self.stats and name == "sim":
            extra = ["--stats", str(self.sim_stats_path)]
        if name == "sim":
            extra = [*extra, *self.sim_args]
        if name == "sim" and self.cfg.servo.backend == "egm":
            # The world behind the EGM emulator (hardware-in-the-loop).
            return [*base, "sim", "--egm", *cfg, *extra]
        return [*base, name, *cfg, *extra]

    def start(self) -> None:
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        for name in self.processes:
            log_path = self.logs / f"{name}.log"
            log = open(log_path, "wb")  # noqa: SIM115 - closed when the child is reaped
            proc = subprocess.Popen(self._argv(name), stdout=log, stderr=subprocess.STDOUT, env=env)
            log.close()
            self.children[name] = Child(name, proc, log_path)
            if name == "daemon":
                time.sleep(0.3)  # the hub listens before the others connect (they retry anyway)

    def dead(self) -> list[str]:
        """Names of children that exited (with their codes recorded)."""
        out = []
        for c in self.children.values():
            code = c.proc.poll()
            if code is not None:
                c.exit_code = code
                out.append(c.name)
        return out

    def pid(self, name: str) -> int:
        """Process id of child ``name`` (KeyError if it was not started)."""
        return self.children[name].proc.pid

    def mark(self) -> None:
        """Ask the servo and the world process for a statistics mark (``stats=True``)."""
        if not self.stats:
            raise RuntimeError("mark: the deployment was started without stats=True")
        for name in ("servo", "sim"):
            c = self.children.get(name)
            if c is not None and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGUSR1)

    def stop(self) -> dict[str, int | None]:
        """SIGTERM in order (daemon first), kill after the grace period; exit codes."""
        order = ["daemon"] + [n for n in reversed(self.processes) if n != "daemon"]
        for name in order:
            c = self.children.get(name)
            if c is None:
                continue
            t0 = time.monotonic()
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
                try:
                    c.proc.wait(timeout=GRACE_S)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait(timeout=GRACE_S)
            c.stop_s = time.monotonic() - t0
            c.exit_code = c.proc.returncode
        return {n: c.exit_code for n, c in self.children.items()}

    def close(self) -> None:
        if any(c.proc.poll() is None for c in self.children.values()):
            self.stop()
        self.state.close()
        self.frames.close()
        self.session.close()
        self.claim.release()

    def __enter__(self) -> Deployment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- watching and commanding -----------------------------------------------------------

    def poll_state(self) -> StateMsg | None:
        rec = self.state.take()
        if rec is not None:
            self.last_state = rec.msg
        return self.last_state

    def status(self, timeout_s: float = 2.0) -> dict[str, object]:
        """The daemon's status map (``rtdom cmd status``)."""
        return dict(self.command(Command.STATUS, timeout_s).status)

    def wait_ready(self, timeout_s: float = 60.0) -> str | None:
        """Wait until the daemon runs with servo state and fresh features; None or why not."""
        deadline = time.monotonic() + timeout_s
        why = "no state from the daemon"
        while time.monotonic() < deadline:
            dead = self.dead()
            if dead:
                return f"process {dead[0]} exited with code {self.children[dead[0]].exit_code} (see {self.children[dead[0]].log_path})"
            try:
                reply = self.command(Command.STATUS, timeout_s=1.0)
            except (RequestTimeout, TransportError) as exc:
                why = str(exc)
                time.sleep(0.2)
                continue
            if not reply.ok:  # answered, but refused (busy, shutting down, internal fault)
                why = f"daemon refused the status request: {reply.reason}"
                time.sleep(0.2)
                continue
            st = reply.status
            if st.get("mode") == "fault":
                # Latched: it needs `rtdom cmd reset`, so waiting longer cannot help.
                return f"the daemon is in fault: {st.get('fault') or 'no reason given'}"
            hold = str(st.get("hold"))
            # Ready: waiting for a goal, or (goal-free policy) for `start`, or already running.
            if hold in ("no_goal", "not_started", "none"):
                return None
            why = f"daemon holds: {hold.replace('_', ' ')}"
            time.sleep(0.2)
        return f"not ready after {timeout_s:g} s: {why}"

    def command(self, command: Command, timeout_s: float = 3.0) -> CmdReply:
        """Send a daemon command (``rtdom cmd``); the reply carries the status map."""
        return request(
            self.session, keys.cmd(self.cfg.robot), CmdRequest(command=command), timeout_s
        )

    def goal_free(self) -> bool:
        """Whether the daemon runs a goal-free policy (the forest): it starts on
        :meth:`command` ``START`` and refuses goals."""
        return bool(self.status().get("goal_free", False))

    def send_goal(self, target: np.ndarray, tolerance: float, timeout_s: float) -> GoalReply:
        msg = GoalRequest(
            mode=GoalMode.SINGLE,
            targets=np.atleast_2d(target).astype(np.float64),
            tolerance=tolerance,
            timeout_s=timeout_s,
            feature=self.cfg.perception.name,
        )
        return request(self.session, keys.goal(self.cfg.robot), msg, timeout_s=3.0)

    def latest_frame(self) -> RgbdFrameMsg | None:
        rec = self.frames.peek()
        return None if rec is None else rec.msg
