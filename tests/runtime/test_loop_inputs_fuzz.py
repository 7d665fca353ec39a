"""Hypothesis drives every input path of the controller loop with generated values.

Per example, a short script of steps over one loop (a real controller from the registry, the
package's shipped doubles for perception and the servo, fake time, telemetry on):

- feature samples: any values (NaN, inf, huge, wrong length or shape), validity, seq and
  stamps (past, future, +1 h, beyond int64);
- goal requests: any numbers on the wire, through the daemon's own path
  (``GoalRequest.decode`` then :func:`rtdom.runtime.daemon_messages.goal_reply`);
- commands: any string on the wire (``CmdRequest.decode`` then ``run_command``);
- joint vectors from the servo link: NaN, inf, huge, beyond the limits, or a plausible pose;
  a link that is down; servo stamps off the clock.

After every tick: the tick returned (it never raises), the tick count advanced, every joint
target ever written is finite and within the joint limits, the measured joints the loop kept
are finite, and the daemon's publish path builds the state and event messages (it never
raises either). Example counts are small and derandomized: the file runs in seconds.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rtdom.config import Config
from rtdom.control.registry import make_controller
from rtdom.motion.kinematics import YumiKinematics
from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.daemon_messages import event_message, goal_reply, run_command, state_message
from rtdom.runtime.doubles import ScriptedFeatures, ScriptedServoLink, home_q_rad
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_inputs import MEASURED_LIMIT_MARGIN_RAD
from rtdom.runtime.recording import RunRecorder
from rtdom.transport.base import MessageError
from rtdom.transport.messages import CmdRequest, GoalReply, GoalRequest

DIM = 4
FEATURE = "shape"
TICK_NS = 33_333_333
HOUR_NS = 3600 * 10**9
_KIN = YumiKinematics(Config().ik)  # pinocchio models, built once for every example

_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
_EXTREMES = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e308, 1e9, 1e8, 0.0])
_WILD = st.one_of(_ANY_FLOAT, _EXTREMES)
_NEAR = st.floats(-1.0, 1.0)
_BIG_INT = st.integers(-(2**70), 2**70)


def _vector(n: int, elements: st.SearchStrategy[float]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (n,), elements=elements)


_feature_values = st.one_of(
    _vector(DIM, _NEAR),  # a plausible feature, so the loop also moves
    _vector(DIM, _NEAR),
    _vector(DIM, _WILD),
    hnp.arrays(np.float64, st.sampled_from([(0,), (DIM + 1,), (1,), (2, DIM)]), elements=_NEAR),
)
_stamp = st.one_of(
    st.tuples(st.just("rel"), st.integers(-(10**9), 10**7)),  # past, or within the skew
    st.tuples(st.just("rel"), st.sampled_from([HOUR_NS, 10**8, -(10**13)])),  # future, old
    st.tuples(st.just("abs"), _BIG_INT),
)
_feature_step = st.tuples(
    st.just("feature"), _feature_values, st.booleans(), st.one_of(st.none(), _BIG_INT), _stamp
)
_plausible_goal = st.tuples(
    st.just("goal"),
    st.sampled_from(["single", "set", "sequence"]),
    # Targets away from every plausible feature ([-1, 1]): the loop moves toward them.
    st.lists(st.lists(st.floats(1.5, 3.0), min_size=DIM, max_size=DIM), min_size=1, max_size=3),
    st.floats(0.001, 0.5),
    st.sampled_from([0.0, 5.0, 30.0]),
    st.just(FEATURE),
)
_goal_step = st.one_of(
    _plausible_goal,
    st.tuples(
        st.just("goal"),
        st.sampled_from(["single", "set", "sequence", "bogus"]),
        st.lists(
            st.lists(st.one_of(_NEAR, _WILD), min_size=DIM, max_size=DIM), min_size=1, max_size=3
        ),
        st.one_of(st.floats(0.001, 0.5), _WILD),
        st.one_of(st.sampled_from([0.0, 5.0]), _WILD),
        st.sampled_from([FEATURE, FEATURE, "other"]),
    ),
)
#: The camera live again: a new frame each tick, stamped now, with these values.
_live_step = st.tuples(st.just("live"), _vector(DIM, _NEAR))
_cmd_step = st.tuples(
    st.just("cmd"),
    st.one_of(st.sampled_from(["start", "stop", "hold", "reset", "status"]), st.text(max_size=8)),
)
_joints = st.one_of(
    hnp.arrays(np.float64, (2, 7), elements=st.floats(-0.02, 0.02)).map(lambda d: home_q_rad() + d),
    hnp.arrays(np.float64, (2, 7), elements=_WILD),
    st.tuples(st.integers(0, 1), st.integers(0, 6), _WILD),  # one bad joint in a plausible pose
)
_joint_step = st.tuples(st.just("joints"), _joints, st.booleans())
_servo_stamp_step = st.tuples(st.just("servo_stamp"), st.one_of(st.none(), _BIG_INT))
_tick_step = st.tuples(st.just("tick"), st.integers(1, 4))
_steps = st.lists(
    st.one_of(
        _tick_step,
        _tick_step,
        _live_step,
        _feature_step,
        _goal_step,
        _cmd_step,
        _joint_step,
        _servo_stamp_step,
    ),
    min_size=1,
    max_size=20,
)


def _fake_start_ns() -> int:
    """Where each example's fake clock starts: a minute in this host's past.

    The publish path builds the daemon's messages, which refuse a stamp more than the skew
    ahead of the host's ``time.monotonic_ns()``; an example's few dozen ticks run its fake
    clock a few seconds ahead of the real one, so it starts behind it. A fixed start (it was
    1000 s) was in the future on a host up for less than that, and the test failed there.
    """
    return max(time.monotonic_ns() - 60 * 10**9, 10**9)


class _Rig:
    def __init__(self, controller_name: str, run_dir: Path) -> None:
        cfg = Config()
        cfg = dataclasses.replace(
            cfg, controller=dataclasses.replace(cfg.controller, name=controller_name)
        )
        self.now = FakeTime(start_ns=_fake_start_ns())
        self.features = ScriptedFeatures(DIM, self.now.now_ns)
        self.link = ScriptedServoLink(self.now.now_ns)
        self.telemetry = RunRecorder(run_dir / controller_name, {"rate_hz": 30.0})
        self.published = 0
        self.loop = ControllerLoop(
            cfg,
            make_controller(cfg.controller, DIM, 6),
            self.features,
            self.link,
            publish=self._publish,
            telemetry=self.telemetry,
            kinematics=_KIN,
            now_ns=self.now.now_ns,
            perf_ns=FakeTime().now_ns,
        )
        self.clock = LoopClock(
            ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: self.now.advance(TICK_NS)
        )

    def _publish(self, loop: ControllerLoop) -> None:
        """The daemon's publish path without Zenoh: both messages must always build."""
        self.published += 1
        state_message(loop, self.published, 0)
        while loop.events:
            event_message(loop.events.popleft())

    def apply(self, step: tuple[Any, ...]) -> None:
        kind = step[0]
        if kind == "tick":
            for _ in range(step[1]):
                self.tick()
        elif kind == "feature":
            _, values, valid, seq, (how, t) = step
            stamp = self.now.now_ns() + t if how == "rel" else t
            self.features.push(
                values, valid=valid, reason="" if valid else "occluded", seq=seq, stamp_ns=stamp
            )
        elif kind == "live":
            f = self.features
            f.auto = True
            f.sample.values, f.sample.valid, f.sample.reason = step[1], True, ""
        elif kind == "goal":
            _, mode, rows, tolerance, timeout_s, feature = step
            wire = {
                "v": 1,
                "type": "goal_request",
                "mode": mode,
                "targets": {
                    "dtype": "float64",
                    "shape": [len(rows), DIM],
                    "bytes": np.array(rows, "<f8").tobytes(),
                },
                "tolerance": tolerance,
                "timeout_s": timeout_s,
                "feature": feature,
            }
            try:
                req = GoalRequest.decode(msgpack.packb(wire, use_bin_type=True))
            except MessageError:
                return  # the RequestServer answers "malformed request: …"
            assert isinstance(goal_reply(self.loop, FEATURE, req), GoalReply)
        elif kind == "cmd":
            wire = {"v": 1, "type": "cmd_request", "command": step[1]}
            try:
                req_cmd = CmdRequest.decode(msgpack.packb(wire, use_bin_type=True))
            except MessageError:
                return
            run_command(self.loop, req_cmd.command)
        elif kind == "joints":
            _, q, up = step
            if isinstance(q, tuple):  # one bad joint in a plausible pose
                arm, j, v = q
                q = home_q_rad()
                q[arm, j] = v
            self.link.q_rad[:] = q
            self.link.up = up
        elif kind == "servo_stamp":
            self.link.fixed_stamp_ns = step[1]

    def tick(self) -> None:
        loop = self.loop
        before = loop.ticks
        loop.tick(self.clock.tick())  # must not raise, whatever the inputs were
        assert loop.ticks == before + 1
        lo, hi = loop.q_lower_rad, loop.q_upper_rad
        for q, _ in self.link.writes:
            assert np.all(np.isfinite(q)), q
            assert np.all(q >= lo) and np.all(q <= hi), q
        self.link.writes.clear()
        assert np.all(np.isfinite(loop.q_meas))
        assert np.all(
            np.abs(loop.q_meas) <= np.maximum(np.abs(lo), np.abs(hi)) + MEASURED_LIMIT_MARGIN_RAD
        )
        assert np.all(np.isfinite(loop.r_cmd))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Telemetry of every example (module-scoped: hypothesis reuses it across examples)."""
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("controller_name", ["linear", "jacobian", "fogpr"])
@settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(first_goal=_plausible_goal, steps=_steps)
def test_the_loop_survives_any_input_and_never_writes_an_unsafe_target(
    run_dir: Path, controller_name: str, first_goal: tuple[Any, ...], steps: list[tuple[Any, ...]]
) -> None:
    rig = _Rig(controller_name, run_dir)
    try:
        rig.tick()  # started at the home pose, live features
        rig.apply(first_goal)  # usually accepted: the loop moves before the script begins
        for step in steps:
            rig.apply(step)
        rig.tick()
    finally:
        rig.telemetry.close()
