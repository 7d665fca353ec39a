"""``rtdom robot status|start|stop`` against a local stand-in for the controller's RWS.

The stand-in (:mod:`rws_standin`) answers the endpoints abb_robot_client calls, with digest
authentication, and records every authenticated request; each test asserts the exact
requests (method, path with query, form body) and what the operator is told.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from rws_standin import Controller, RwsStandIn, elog_entry

from rtdom.cli import main
from rtdom.hal.rws import RobotController, RobotRefused
from rtdom.hal.rws_config import RwsConfig
from rtdom.schema import ConfigError, build

ARMS = ("left", "right")

GET_CTRLSTATE = ("GET", "/rw/panel/ctrlstate?json=1", {})
GET_OPMODE = ("GET", "/rw/panel/opmode?json=1", {})
GET_EXECUTION = ("GET", "/rw/rapid/execution?json=1", {})
GET_TASKS = ("GET", "/rw/rapid/tasks?json=1", {})
GET_ELOG = ("GET", "/rw/elog/0/?lang=en&json=1", {})
POST_MOTORS_ON = (
    "POST",
    "/rw/panel/ctrlstate?action=setctrlstate&json=1",
    {"ctrl-state": "motoron"},
)
POST_RESETPP = ("POST", "/rw/rapid/execution?action=resetpp&json=1", {})
POST_START = (
    "POST",
    "/rw/rapid/execution?action=start&json=1",
    {
        "regain": "continue",
        "execmode": "continue",
        "cycle": "once",
        "condition": "none",
        "stopatbp": "disabled",
        "alltaskbytsp": "true",
    },
)
POST_STOP = ("POST", "/rw/rapid/execution?action=stop&json=1", {"stopmode": "stop"})


def _robot(standin: RwsStandIn, arms: tuple[str, ...] = ARMS) -> RobotController:
    return RobotController(RwsConfig(port=standin.port, timeout_s=2.0), arms)


def _config_file(tmp_path: Path, port: int) -> str:
    path = tmp_path / "robot.toml"
    path.write_text(f"[rws]\nport = {port}\ntimeout_s = 2.0\n", encoding="utf-8")
    return str(path)


def test_status_reads_state_mode_execution_tasks_and_errors() -> None:
    state = Controller(
        ctrlstate="motoron",
        elog=[
            elog_entry(40, 3, 50056, "Joint collision"),
            elog_entry(41, 1, 10011, "Motors ON state"),
            elog_entry(42, 3, 41617, "Too intense frequency of Write Instructions"),
        ],
    )
    with RwsStandIn(state) as standin:
        status = _robot(standin).status()
    assert state.requests == [GET_CTRLSTATE, GET_OPMODE, GET_EXECUTION, GET_TASKS, GET_ELOG]
    assert state.challenges == 1  # one digest challenge, then every request authenticated
    assert status.controller_state == "motoron" and status.operation_mode == "AUTO"
    assert status.tasks == {"T_ROB_L": "ready", "T_ROB_R": "ready"}
    # Errors only (not the info entry), newest first.
    assert [e.split(" ", 1)[0] for e in status.errors] == ["41617", "50056"]
    assert status.blockers() == []
    assert status.lines()[-1] == "ready to start"


def test_status_names_manual_mode_motors_off_and_a_missing_task() -> None:
    state = Controller(opmode="MANR", ctrlstate="motoroff", tasks=("T_ROB_L",))
    with RwsStandIn(state) as standin:
        blockers = _robot(standin).status().blockers()
    assert len(blockers) == 3
    assert blockers[0].startswith("manual mode (MANR)")
    assert blockers[1] == "motors off (motoroff)"
    assert blockers[2].startswith("no RAPID task T_ROB_R")


def test_start_switches_motors_on_resets_the_pointer_and_starts_the_arm_tasks() -> None:
    state = Controller(ctrlstate="motoroff")
    with RwsStandIn(state) as standin:
        said = _robot(standin).start()
    assert state.requests == [
        GET_OPMODE,
        GET_CTRLSTATE,
        GET_EXECUTION,
        GET_TASKS,
        POST_MOTORS_ON,
        GET_CTRLSTATE,
        POST_RESETPP,
        GET_TASKS,  # abb_robot_client's start() reads the tasks to activate the right ones
        POST_START,
        GET_EXECUTION,
    ]
    assert state.ctrlstate == "motoron" and state.execstate == "running"
    assert said == "motors on; program pointer to main; started T_ROB_L, T_ROB_R"


def test_start_of_one_arm_deactivates_the_other_task() -> None:
    state = Controller(ctrlstate="motoron")
    with RwsStandIn(state) as standin:
        said = _robot(standin, ("left",)).start()
    assert state.requests[-4:] == [
        GET_TASKS,
        ("POST", "/rw/rapid/tasks/T_ROB_R?action=deactivate&json=1", {}),
        POST_START,
        GET_EXECUTION,
    ]
    assert POST_MOTORS_ON not in state.requests  # the motors were on already
    assert said == "program pointer to main; started T_ROB_L"


def test_start_refuses_in_manual_mode_before_any_action() -> None:
    state = Controller(opmode="MANR")
    with RwsStandIn(state) as standin, pytest.raises(RobotRefused, match=r"^manual mode \(MANR\)"):
        _robot(standin).start()
    assert state.requests == [GET_OPMODE]


def test_start_refuses_when_the_motors_do_not_come_on() -> None:
    state = Controller(ctrlstate="motoroff", motors_refuse=True)
    with RwsStandIn(state) as standin, pytest.raises(RobotRefused) as refused:
        _robot(standin).start()
    assert str(refused.value) == (
        "motors off: the controller stayed in motoroff after motors on was asked"
    )
    assert state.requests[-2:] == [POST_MOTORS_ON, GET_CTRLSTATE]
    assert POST_START not in state.requests and POST_RESETPP not in state.requests


def test_start_refuses_under_an_emergency_stop_and_while_running() -> None:
    state = Controller(ctrlstate="emergencystop")
    with RwsStandIn(state) as standin, pytest.raises(RobotRefused, match="^emergency stop:"):
        _robot(standin).start()
    assert state.requests == [GET_OPMODE, GET_CTRLSTATE]
    state = Controller(ctrlstate="motoron", execstate="running")
    with RwsStandIn(state) as standin, pytest.raises(RobotRefused, match="running already"):
        _robot(standin).start()
    assert state.requests == [GET_OPMODE, GET_CTRLSTATE, GET_EXECUTION]


def test_stop_stops_rapid_and_is_a_no_op_when_stopped() -> None:
    state = Controller(ctrlstate="motoron", execstate="running")
    with RwsStandIn(state) as standin:
        robot = _robot(standin)
        assert robot.stop() == "stopped RAPID"
        assert state.requests == [GET_EXECUTION, POST_STOP, GET_EXECUTION]
        assert robot.stop() == "RAPID was not running (stopped)"
    assert state.requests[3:] == [GET_EXECUTION]
    assert state.ctrlstate == "motoron"  # stop leaves the motors on


def test_wrong_password_is_one_line() -> None:
    state = Controller(password="changed")
    with RwsStandIn(state) as standin, pytest.raises(RobotRefused) as refused:
        _robot(standin).status()
    assert str(refused.value) == (
        "RWS refused the login of 'Default User' (HTTP 401) while reading the controller "
        "state: check [rws] username and password"
    )
    assert state.requests == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_controller_is_one_line() -> None:
    port = _free_port()  # nothing listens there: the connection is refused at once
    with pytest.raises(RobotRefused) as refused:
        RobotController(RwsConfig(port=port, timeout_s=1.0), ARMS).status()
    assert str(refused.value) == (
        f"controller unreachable at http://127.0.0.1:{port} (connection failed while reading "
        "the controller state): check [rws] host and the cable"
    )


def test_a_controller_that_never_answers_times_out() -> None:
    # The client sets no timeout; the adapter rtdom mounts must end the wait after timeout_s.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(1)  # the kernel accepts the connection; nobody ever replies
        port = silent.getsockname()[1]
        robot = RobotController(RwsConfig(port=port, timeout_s=0.3), ARMS)
        with pytest.raises(RobotRefused, match=r"\(no answer while reading the controller state\)"):
            robot.status()


def test_cli_status_start_stop_exit_codes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = Controller(ctrlstate="motoroff")
    with RwsStandIn(state) as standin:
        config = _config_file(tmp_path, standin.port)
        assert main(["robot", "status", "--config", config]) == 0
        out = capsys.readouterr().out
        assert "controller: motoroff" in out and "blocks start: motors off" in out
        assert main(["robot", "start", "--config", config]) == 0
        assert capsys.readouterr().out.strip().endswith("started T_ROB_L, T_ROB_R")
        assert main(["robot", "stop", "--config", config]) == 0
        assert capsys.readouterr().out.strip() == "stopped RAPID"
        state.opmode = "MANR"
        assert main(["robot", "start", "--config", config]) == 2
        err = capsys.readouterr().err
        assert err.startswith("rtdom robot start: manual mode (MANR)") and err.count("\n") == 1


def test_cli_unreachable_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _config_file(tmp_path, _free_port())
    assert main(["robot", "status", "--config", config]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rtdom robot status: controller unreachable") and err.count("\n") == 1


def test_rws_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="host"):
        build(RwsConfig, {"host": "robot.local"}, source="t.toml")
    with pytest.raises(ConfigError, match="right_task"):
        build(RwsConfig, {"right_task": "T_ROB_L"}, source="t.toml")
