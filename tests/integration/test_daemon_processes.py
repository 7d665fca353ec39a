"""The daemon with real processes: sim world, servo, perception, daemon, and Zenoh clients.

Each deployment uses its own robot name (so its shared-memory channels are its own) and a
free hub port, so the tests can run beside anything else on the machine.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rtdom.config import Config
from rtdom.runtime.identity import open_role_session
from rtdom.runtime.modes import HoldReason
from rtdom.runtime.recording import read_run
from rtdom.runtime.supervisor import Child, Deployment
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets
from rtdom.transport import channels, keys
from rtdom.transport.auth import Role
from rtdom.transport.base import RequestTimeout, TransportError
from rtdom.transport.messages import (
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
)
from rtdom.transport.session import free_tcp_port
from rtdom.transport.testing import wait_until
from rtdom.vocabulary import DaemonMode, EventKind, GoalMode

pytestmark = pytest.mark.slow

GOAL_TOL = 0.003
#: Generous waits for conditions (a loaded 2-core machine; a restarted world builds its
#: MuJoCo model and renders its first frame with software GL) [s].
FAULT_WITHIN_S = 30.0
RESTART_WITHIN_S = 120.0
MOVE_WITHIN_S = 60.0
#: How long the latch is watched after the servo and world are back [s]. Not a speed
#: assumption: a latch that let go by itself would show within a tick or two.
WATCH_LATCH_S = 3.0
#: Joint motion that counts as "servoing" [rad].
MOVED_RAD = 1e-3


def make_cfg(tag: str, rt_priority: int = 0) -> Config:
    cfg = Config()
    loop = cfg.loop
    if rt_priority:
        rt = dataclasses.replace(loop.realtime, sched_fifo_priority=rt_priority)
        loop = dataclasses.replace(loop, realtime=rt)
    return dataclasses.replace(
        cfg,
        robot=f"{tag}{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
        loop=loop,
    )


@pytest.fixture(scope="module")
def goal() -> np.ndarray:
    return goal_from_offsets(Config(), DEFAULT_OFFSETS_M, tracked=True)


@pytest.fixture()
def deployment(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Deployment]:
    rt = 40 if "flood" in request.node.name else 0  # the timing comparison runs real-time
    dep = Deployment(make_cfg("t", rt), tmp_path)
    try:
        dep.start()
        why = dep.wait_ready(timeout_s=90.0)
        assert why is None, why
        yield dep
    finally:
        dep.close()


def cli(dep: Deployment, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rtdom.cli", *args, "--config", str(dep.config_path)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_goal_reached_malformed_goal_rejected_sigterm_exits_0(
    deployment: Deployment, goal: np.ndarray
) -> None:
    dep = deployment
    bad = cli(dep, "goal", "--target", "0.1,0.2,0.3", "--tolerance", "0.01")
    assert bad.returncode == 1
    assert "rejected" in bad.stdout and "dimension 3" in bad.stdout

    target = ",".join(f"{v:.6f}" for v in goal)
    ok = cli(
        dep, "goal", "--target", target, "--tolerance", str(GOAL_TOL), "--timeout", "40", "--wait"
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "accepted: goal" in ok.stdout and "reached: goal" in ok.stdout

    status = cli(dep, "status")
    assert status.returncode == 0
    assert re.search(r"^goal_status\s+reached$", status.stdout, re.MULTILINE), status.stdout

    # SIGTERM: the daemon commands the servo's Ruckig stop, then exits 0. (How long it takes
    # to exit is the machine's business; the stop is bounded by daemon.stop_timeout_s.)
    daemon = dep.children["daemon"].proc
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait(timeout=30.0) == 0
    assert wait_until(
        lambda: (
            "stopped by the daemon's STOP command" in dep.children["servo"].log_path.read_text()
        ),
        10.0,
    ), "the servo was not told to stop"


def test_killing_perception_makes_the_daemon_hold_and_publish_an_event(
    deployment: Deployment, goal: np.ndarray
) -> None:
    """After perception dies the daemon never moves on a frame older than its staleness
    limit, holds for stale features and says so in an event.

    Checked from the daemon's own telemetry, not from wall-clock waits: every tick after the
    kill that commanded motion read a frame younger than ``loop.feature_max_age_s`` (a loaded
    machine may delay the hold's tick, never let it act on an old frame), and the ticks held
    for stale features did read frames past the limit. How fast the hold comes after the
    last frame is a property of the machine's load, not of the watchdog, and is not asserted.
    """
    dep = deployment
    events: list[tuple[int, EventMsg]] = []
    lock = threading.Lock()

    def on_event(sample: zenoh.Sample) -> None:
        with lock:
            events.append((time.monotonic_ns(), EventMsg.decode(sample.payload.to_bytes())))

    def stale_after(t_ns: int) -> list[EventMsg]:
        with lock:
            return [
                e for _, e in events if e.kind is EventKind.STALE_FEATURES and e.stamp_ns > t_ns
            ]

    sub = dep.session.declare_subscriber(keys.events(dep.cfg.robot), on_event)
    try:
        reply = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0)  # keep servoing
        assert reply.accepted
        time.sleep(1.5)
        perception = dep.children["perception"].proc
        t_kill = time.monotonic_ns()
        perception.send_signal(signal.SIGKILL)
        perception.wait(timeout=10.0)

        def holding_stale() -> bool:
            st = dep.status()
            return st["mode"] == "holding" and str(st["hold"]).startswith("stale")

        assert wait_until(holding_stale, 10.0), dep.status()
        t_seen = time.monotonic_ns()
        # Events are rate-limited (one per kind per second, the newest coalesced): let the
        # last one out before the subscriber goes.
        time.sleep(1.5)
    finally:
        sub.undeclare()
    dep.stop()
    _, rows = read_run(dep.run_dir)
    # The event that says so: the one sent when the current hold began. On a loaded
    # machine that can be before the kill (frames already over the limit, the hold
    # continuing through it), so it is found from the telemetry, not from the kill's time.
    upto = rows[rows["start_ns"] <= t_seen]
    not_stale = np.flatnonzero(upto["hold_reason"] != int(HoldReason.STALE_FEATURES))
    first = not_stale[-1] + 1 if not_stale.size else 0  # first tick of the current hold
    hold_start = int(upto["start_ns"][first]) if first < upto.size else t_seen
    assert stale_after(hold_start - 1), (
        f"no stale_features event when the hold began; events: {[e.kind for _, e in events]}"
    )
    after = rows[rows["start_ns"] > t_kill]
    max_age_ns = round(dep.cfg.loop.feature_max_age_s * 1e9)
    moved = after[after["held"] == 0]
    assert np.all(moved["feature_age_ns"] <= max_age_ns), "acted on a stale frame"
    held = after[after["hold_reason"] == int(HoldReason.STALE_FEATURES)]
    assert held.size > 0 and np.all(held["feature_age_ns"] > max_age_ns)


def test_goal_flood_and_malformed_features_leave_the_loop_running(
    deployment: Deployment, goal: np.ndarray
) -> None:
    """A flood of goal queries (good and malformed) and malformed feature messages: every
    query is answered (accepted, rejected with the reason, or "busy"), the loop keeps
    ticking and servoing, and no malformed feature is ever taken.

    What the flood does to the tick's timing is measured by ``tools/bench_loop.py --flood``
    (a benchmark: the figures depend on the machine); here only the behaviour is checked.
    """
    dep = deployment
    reply = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0)
    assert reply.accepted
    time.sleep(1.0)
    flood_from = time.monotonic_ns()
    good = GoalRequest(
        mode=GoalMode.SINGLE,
        targets=np.atleast_2d(goal),
        tolerance=1e-9,
        timeout_s=0.0,
        feature=dep.cfg.perception.name,
    ).encode()
    garbage = [b"", b"\xc1\xff\x00", os.urandom(64)]
    bad_feature = FeatureMsg(
        name="shape", values=np.zeros(3), valid=True, reason="", seq=1, stamp_ns=1
    ).encode()
    # Malformed features as the deployment's perception user sends them: any other user's
    # features never reach the daemon (tests/integration/test_deployment_identity.py).
    injector = open_role_session(dep.cfg, Role.PERCEPTION, create=False)
    pub = injector.declare_publisher(keys.features(dep.cfg.perception.name, dep.cfg.robot))
    assert wait_until(lambda: pub.matching_status.matching, 10.0)  # type: ignore[attr-defined]
    goal_key = keys.goal(dep.cfg.robot)
    replies: list[bytes] = []
    lock = threading.Lock()

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            with lock:
                replies.append(reply.ok.payload.to_bytes())

    sent = 0
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:  # as fast as this process can, malformed features 1 in 10
        dep.session.get(goal_key, on_reply, payload=good if sent % 4 else garbage[sent % 3])
        if sent % 10 == 0:
            pub.put(bad_feature if sent % 20 == 0 else garbage[(sent // 10) % 3])
        sent += 1
        time.sleep(0.0005)
    flood_to = time.monotonic_ns()
    pub.undeclare()
    injector.close()
    assert wait_until(lambda: len(replies) >= sent, 30.0), f"{len(replies)} of {sent} answered"
    decoded = [GoalReply.decode(r) for r in replies]
    accepted = [r for r in decoded if r.accepted]
    rejected = [r.reason for r in decoded if not r.accepted]
    assert accepted and rejected
    assert all(("malformed" in why) or ("busy" in why) for why in rejected), set(rejected)
    st = dep.status()  # still answering, still servoing the (last accepted) goal
    assert st["goal_status"] == "active" and st["mode"] in ("running", "holding"), st
    dep.stop()
    _, rows = read_run(dep.run_dir)
    flood = rows[(rows["start_ns"] >= flood_from) & (rows["start_ns"] < flood_to)]
    assert flood.size > 0 and np.count_nonzero(flood["held"] == 0) > 0  # ticked and moved
    # The 3-D feature and the garbage never became the daemon's features: no tick in the
    # flood held for a dimension or decoding reason that reached the controller.
    assert not np.any(flood["hold_reason"] == int(HoldReason.ACT_ERROR))


# ---------------------------------------------------------------------------- restarts


def wait_status(
    dep: Deployment, what: str, condition: Callable[[dict[str, object]], bool], timeout_s: float
) -> dict[str, object]:
    """Poll the daemon's status until ``condition`` holds; the last status on a timeout."""
    deadline = time.monotonic() + timeout_s
    st: dict[str, object] = {}
    while time.monotonic() < deadline:
        try:
            st = dep.status(timeout_s=2.0)
        except (RequestTimeout, TransportError):
            time.sleep(0.2)
            continue
        if condition(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}; status {st}")


def kill_9(dep: Deployment, name: str) -> None:
    proc = dep.children[name].proc
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10.0)


def restart(dep: Deployment, name: str) -> None:
    """Start ``rtdom <name>`` again with the deployment's config (as systemd would)."""
    log_path = dep.logs / f"{name}-restarted.log"
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    argv = [sys.executable, "-m", "rtdom.cli", name, "--config", str(dep.config_path)]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
    dep.children[name] = Child(name, proc, log_path)  # dep.close() stops it


def start_goal(dep: Deployment, goal: np.ndarray) -> int:
    reply = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0)  # keep servoing
    assert reply.accepted, reply.reason
    wait_status(dep, "running", lambda st: st["mode"] == "running", MOVE_WITHIN_S)
    return reply.goal_id


def assert_latched(dep: Deployment, goal_id: int) -> None:
    """Still FAULT with the servo back, for WATCH_LATCH_S of status and state messages."""
    end = time.monotonic() + WATCH_LATCH_S
    seen_state = False
    while time.monotonic() < end:
        st = dep.status()
        # (hold "servo_down" may flicker in: a loaded machine starves the servo at times)
        assert st["mode"] == "fault" and st["hold"] in ("fault", "servo_down"), st
        assert st["goal_status"] == "cancelled" and st["drive"] == "none", st
        assert st["goal_id"] == goal_id  # no new goal, the old one not resumed
        msg = dep.poll_state()
        if msg is not None and msg.stamp_ns > 0:
            assert msg.mode is DaemonMode.FAULT and msg.fault == st["fault"], msg
            seen_state = True
        time.sleep(0.1)
    assert seen_state, "no state message while latched"


def test_restarted_servo_is_reattached_and_fault_needs_reset(
    deployment: Deployment, goal: np.ndarray
) -> None:
    dep = deployment
    targets = f"/dev/shm/{channels.joint_targets(dep.cfg.robot)}"
    targets_inode = os.stat(targets).st_ino
    goal_id = start_goal(dep, goal)

    kill_9(dep, "servo")
    st = wait_status(
        dep, "fault after the servo's kill", lambda s: s["mode"] == "fault", FAULT_WITHIN_S
    )
    assert "servo" in str(st["fault"]), st
    assert st["goal_status"] == "cancelled", st

    restart(dep, "servo")
    # The link re-attached: the daemon reads valid servo state again (hold "fault", not
    # "servo_down"), and still is in FAULT.
    wait_status(
        dep,
        "valid servo state from the new servo",
        lambda s: s["hold"] == "fault",
        RESTART_WITHIN_S,
    )
    assert_latched(dep, goal_id)
    # The daemon's targets channel is still the daemon's (the new servo attached to it).
    assert os.stat(targets).st_ino == targets_inode
    refused = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0)
    assert not refused.accepted and "reset" in refused.reason, refused.reason

    out = cli(dep, "cmd", "reset")
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.search(r"^mode\s+idle$", out.stdout, re.MULTILINE), out.stdout
    st = wait_status(dep, "idle with servo state", lambda s: s["hold"] == "no_goal", MOVE_WITHIN_S)
    assert st["mode"] == "idle" and st["fault"] == "", st

    # A new goal is accepted and servoed: the joints the new servo reports move.
    msg = dep.poll_state()
    assert msg is not None
    q0 = np.concatenate([msg.left_q_rad, msg.right_q_rad])
    new_id = start_goal(dep, goal)
    assert new_id > goal_id
    deadline = time.monotonic() + MOVE_WITHIN_S
    moved = 0.0
    while moved < MOVED_RAD:
        assert time.monotonic() < deadline, f"joints moved only {moved:.2e} rad"
        time.sleep(0.1)
        msg = dep.poll_state()
        assert msg is not None
        moved = float(np.abs(np.concatenate([msg.left_q_rad, msg.right_q_rad]) - q0).max())
    assert dep.status()["mode"] in ("running", "holding")


def test_restarted_sim_leaves_the_daemon_in_fault_until_reset(
    deployment: Deployment, goal: np.ndarray
) -> None:
    dep = deployment
    goal_id = start_goal(dep, goal)

    kill_9(dep, "sim")
    st = wait_status(
        dep, "fault after the world's kill", lambda s: s["mode"] == "fault", FAULT_WITHIN_S
    )
    assert "servo" in str(st["fault"]), st

    restart(dep, "sim")
    # The servo re-attached to the new world's feedback (the daemon sees valid state again)
    # and the daemon stays in FAULT: the old goal does not resume.
    wait_status(
        dep,
        "valid servo state from the new world",
        lambda s: s["hold"] == "fault",
        RESTART_WITHIN_S,
    )
    assert_latched(dep, goal_id)

    out = cli(dep, "cmd", "reset")
    assert out.returncode == 0, out.stdout + out.stderr
    st = wait_status(dep, "idle after reset", lambda s: s["hold"] == "no_goal", MOVE_WITHIN_S)
    assert st["mode"] == "idle" and st["fault"] == "" and st["goal_status"] == "cancelled", st
