"""The YuMi controller over Robot Web Services: read its state, start and stop the EGM routine.

A thin layer on ``abb_robot_client.rws.RWS`` (the HTTP client; it owns the endpoints and the
digest authentication) that turns the controller's state into what an operator needs: what
it is doing, and what stops ``rtdom robot start`` (manual mode, motors that will not come on,
an emergency or guard stop, a missing task). It runs on the command line, never in the loop.

Every failure is a :class:`RobotRefused` whose message is one line naming the cause; an
unreachable controller is one of them. The client sets no HTTP timeout of its own, so this
module mounts an adapter with ``RwsConfig.timeout_s`` on the client's session: a controller
that is off the network fails in seconds instead of hanging on the TCP connect.

Starting follows what RWS allows: RAPID starts only in AUTO; the motors may be switched on by
RWS in AUTO only; the program pointer is reset to ``main`` so the routine starts a fresh EGM
session; then the arms' motion tasks are started (the client activates exactly those tasks).
This is the sequence abb-motion-program-exec uses with the same client (``resetpp`` then
``start(cycle="once", tasks=...)``), without a mastership request.

Errors: the client exposes the event log, not which errors are still active, so ``status()``
shows the newest error entries of the main log, and a start that does not leave RAPID running
names the newest one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import requests
from abb_robot_client.rws import RWS, ABBException
from requests.adapters import HTTPAdapter

from rtdom.hal.rws_config import RwsConfig

__all__ = ["RobotController", "RobotRefused", "RobotStatus"]

#: Controller states that RWS cannot clear, and what the operator does about each.
_HARD_STOPS: dict[str, str] = {
    "emergencystop": "emergency stop: release the stop button and reset it on the controller",
    "emergencystopreset": "emergency stop released but not reset: press the motors-on button",
    "guardstop": "guard stop: a safety input is open (check the safety circuit)",
    "sysfail": "system failure: restart the controller (see its event log)",
    "init": "the controller is still starting",
}
#: Event-log message type of an error (1 info, 2 warning, 3 error; abb_robot_client).
_ELOG_ERROR = 3
#: Errors shown by status(), newest first.
_ERRORS_SHOWN = 3
#: RAPID cycle for the start: main() loops over EGM sessions itself.
_CYCLE = "once"

T = TypeVar("T")


class RobotRefused(Exception):
    """The controller cannot do what was asked; the message is one line saying why."""


class _TimeoutAdapter(HTTPAdapter):
    """Applies a default timeout to every request (abb_robot_client passes none)."""

    def __init__(self, timeout_s: float) -> None:
        super().__init__()
        self._timeout_s = timeout_s

    def send(self, request: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        if kwargs.get("timeout") is None:
            kwargs["timeout"] = self._timeout_s
        return super().send(request, **kwargs)


@dataclass(frozen=True)
class RobotStatus:
    """One reading of the controller (strings as RWS gives them)."""

    controller_state: str  # motoron, motoroff, guardstop, emergencystop, ...
    operation_mode: str  # AUTO, MANR, MANF, ...
    execution_state: str  # running, stopped
    tasks: dict[str, str]  # each arm's task → its execution state; "missing" if absent
    errors: tuple[str, ...]  # newest event-log errors, one line each

    @property
    def running(self) -> bool:
        return self.execution_state == "running"

    def blockers(self) -> list[str]:
        """What stops ``start()`` now, one line each (empty: it can start)."""
        out: list[str] = []
        if self.operation_mode != "AUTO":
            out.append(_manual(self.operation_mode))
        if self.controller_state in _HARD_STOPS:
            out.append(_HARD_STOPS[self.controller_state])
        elif self.controller_state != "motoron" and self.operation_mode == "AUTO":
            out.append(f"motors off ({self.controller_state}): rtdom robot start switches them on")
        elif self.controller_state != "motoron":
            out.append(f"motors off ({self.controller_state})")
        out.extend(_missing(task) for task, state in self.tasks.items() if state == "missing")
        return out

    def lines(self) -> list[str]:
        """The status as the command line prints it."""
        out = [
            f"controller: {self.controller_state}",
            f"mode: {self.operation_mode}",
            f"rapid: {self.execution_state}",
        ]
        out += [f"task {task}: {state}" for task, state in self.tasks.items()]
        out += [f"error: {e}" for e in self.errors]
        blockers = self.blockers()
        out += [f"blocks start: {b}" for b in blockers] or ["ready to start"]
        return out


def _manual(mode: str) -> str:
    return (
        f"manual mode ({mode}): RWS starts RAPID only in AUTO; turn the controller's mode "
        "switch to auto"
    )


def _missing(task: str) -> str:
    return f"no RAPID task {task} on the controller: load robot/rapid/ (see its README)"


class RobotController:
    """The controller's state and the EGM routine's start and stop, for the arms given.

    ``client`` is for tests that bring their own :class:`RWS`; by default one is made from
    ``cfg`` (its session gets the timeout adapter).
    """

    def __init__(self, cfg: RwsConfig, arms: Sequence[str], client: RWS | None = None) -> None:
        self.cfg = cfg
        self.task_names = [cfg.task(arm) for arm in arms]
        if client is None:
            client = RWS(cfg.base_url, cfg.username, cfg.password)
            # The client's private session is the only place a timeout can go (see module doc).
            adapter = _TimeoutAdapter(cfg.timeout_s)
            client._session.mount("http://", adapter)
            client._session.mount("https://", adapter)
        self._rws = client

    def _call(self, what: str, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except (requests.ConnectionError, requests.Timeout) as exc:
            reason = "no answer" if isinstance(exc, requests.Timeout) else "connection failed"
            raise RobotRefused(
                f"controller unreachable at {self.cfg.base_url} ({reason} while {what}): "
                "check [rws] host and the cable"
            ) from None
        except ABBException as exc:
            raise RobotRefused(f"the controller refused {what}: {exc} (code {exc.code})") from None
        except Exception as exc:  # the client raises bare Exception for HTTP errors (401, 500)
            if str(exc).endswith("HTTP error 401"):
                raise RobotRefused(
                    f"RWS refused the login of {self.cfg.username!r} (HTTP 401) while {what}: "
                    "check [rws] username and password"
                ) from None
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise RobotRefused(f"RWS failed while {what}: {first}") from None

    def _task_states(self) -> dict[str, str]:
        tasks = self._call("reading the tasks", self._rws.get_tasks)
        return {
            name: tasks[name].excstate if name in tasks else "missing" for name in self.task_names
        }

    def _errors(self) -> tuple[str, ...]:
        entries = self._call("reading the event log", lambda: self._rws.read_event_log(0))
        errors = sorted(
            (e for e in entries if e.msgtype == _ELOG_ERROR), key=lambda e: e.seqnum, reverse=True
        )
        return tuple(
            f"{e.code} {e.title} ({e.tstamp:%Y-%m-%d %H:%M:%S})" for e in errors[:_ERRORS_SHOWN]
        )

    def status(self) -> RobotStatus:
        """Read the controller state, mode, RAPID execution, the arms' tasks and recent errors."""
        return RobotStatus(
            controller_state=self._call(
                "reading the controller state", self._rws.get_controller_state
            ),
            operation_mode=self._call("reading the operation mode", self._rws.get_operation_mode),
            execution_state=self._call(
                "reading the RAPID execution state", self._rws.get_execution_state
            ).ctrlexecstate,
            tasks=self._task_states(),
            errors=self._errors(),
        )

    def start(self) -> str:
        """Motors on, program pointer to main, start the arms' tasks. Returns what it did.

        Refuses (RobotRefused) in manual mode, under an emergency or guard stop, with a task
        missing, with RAPID already running, and when the motors or RAPID do not come on.
        """
        mode = self._call("reading the operation mode", self._rws.get_operation_mode)
        if mode != "AUTO":
            raise RobotRefused(_manual(mode))
        state = self._call("reading the controller state", self._rws.get_controller_state)
        if state in _HARD_STOPS:
            raise RobotRefused(_HARD_STOPS[state])
        execution = self._call("reading the RAPID execution state", self._rws.get_execution_state)
        if execution.ctrlexecstate == "running":
            raise RobotRefused("RAPID is running already: rtdom robot stop first, then start")
        missing = [t for t, s in self._task_states().items() if s == "missing"]
        if missing:
            raise RobotRefused(_missing(missing[0]))
        did = []
        if state != "motoron":
            self._call("switching the motors on", lambda: self._rws.set_controller_state("motoron"))
            state = self._call("reading the controller state", self._rws.get_controller_state)
            if state != "motoron":
                raise RobotRefused(
                    f"motors off: the controller stayed in {state} after motors on was asked"
                )
            did.append("motors on")
        self._call("resetting the program pointer", self._rws.resetpp)
        self._call(
            "starting RAPID", lambda: self._rws.start(cycle=_CYCLE, tasks=list(self.task_names))
        )
        execution = self._call("reading the RAPID execution state", self._rws.get_execution_state)
        if execution.ctrlexecstate != "running":
            errors = self._errors()
            why = f"; last error: {errors[0]}" if errors else ""
            raise RobotRefused(f"RAPID did not start ({execution.ctrlexecstate}){why}")
        did += ["program pointer to main", f"started {', '.join(self.task_names)}"]
        return "; ".join(did)

    def stop(self) -> str:
        """Stop RAPID execution (EGM stops with it; the motors stay on). Returns what it did."""
        execution = self._call("reading the RAPID execution state", self._rws.get_execution_state)
        if execution.ctrlexecstate != "running":
            return f"RAPID was not running ({execution.ctrlexecstate})"
        self._call("stopping RAPID", self._rws.stop)
        execution = self._call("reading the RAPID execution state", self._rws.get_execution_state)
        if execution.ctrlexecstate == "running":
            raise RobotRefused("RAPID still running after stop was asked")
        return "stopped RAPID"
