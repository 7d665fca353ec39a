"""The random-forest policy in the controller loop: goal-free mode, commands, watchdogs,
lockstep HOW features, and the closed loop on the cloth with the scripted human."""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rtdom.config import Config, load
from rtdom.control.config import ControllerConfig, ForestConfig
from rtdom.control.forest import ForestController, ForestModel, train_forest
from rtdom.control.linear import LinearServoController
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.motion.description import ARMS
from rtdom.motion.kinematics import YumiKinematics
from rtdom.perception.pipeline import Frame, FramePipeline
from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.daemon import EXIT_CANNOT_START, DaemonStartError, build_controller, run_daemon
from rtdom.runtime.goals import Goal, GoalStatus
from rtdom.runtime.lockstep import make_lockstep
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.modes import HoldReason, goal_free_reason
from rtdom.runtime.perception_process import T_world_base_from_config
from rtdom.tasks.dagger import DaggerParams, default_config, run_dagger
from rtdom.tasks.tracking import track_expert
from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode, EventKind

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "forest_bent.toml"
D = 8  # synthetic feature dimension of the pure-loop tests
GAIN = 0.3
#: Offsets of the synthetic policy's targets from the home TCPs [m]: inside the envelope,
#: and each longer than one 5 mm step so the first ticks saturate.
OFFSETS_M = np.array([[0.02, 0.01, -0.015], [0.025, -0.01, 0.01]])
PERIOD_NS = 33_333_333


# --- shipped-fake style doubles for the pure-loop tests --------------------------------------


class Features:
    """A camera that produces a new sample of fixed values each tick (or freezes)."""

    def __init__(self, now: FakeTime, values: np.ndarray) -> None:
        self.now = now
        self.sample = FeatureSample(values=values.copy(), valid=True, reason="", seq=0)
        self.frozen = False

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        return self.latest()

    def latest(self) -> FeatureSample:
        if not self.frozen:
            self.sample.seq += 1
            self.sample.stamp_ns = self.sample.recv_ns = self.now.now_ns()
        return self.sample


class LaggingServo:
    """A servo whose measured joints are the targets written ``lag`` ticks ago (home first),
    so the measured TCPs trail the commanded ones as a real arm does through Ruckig; a
    ``STOP`` brakes the arm where it is, short of the last target."""

    def __init__(self, now: FakeTime, lag: int) -> None:
        self.now = now
        home = np.stack([HOME_Q_RAD["left"], HOME_Q_RAD["right"]])
        self.pipe: collections.deque[np.ndarray] = collections.deque(
            [home.copy() for _ in range(lag + 1)], maxlen=lag + 1
        )
        self.writes: list[tuple[np.ndarray, ServoCommand]] = []
        self.stamp_ns = 0

    def read(self, q_out: np.ndarray) -> bool:
        q_out[:] = self.pipe[0]
        self.stamp_ns = self.now.now_ns()
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        self.writes.append((q_target.copy(), command))
        self.pipe.append(self.pipe[0].copy() if command is ServoCommand.STOP else q_target.copy())
        if command is ServoCommand.STOP:
            for q in self.pipe:
                q[:] = self.pipe[0]
        return True


class SpyForest(ForestController):
    """The real forest controller, recording every state the loop gives it."""

    def __init__(self, model: ForestModel) -> None:
        super().__init__(model, max_step_m=0.005, gain=GAIN)
        self.states: list[np.ndarray] = []

    def set_state(self, r: np.ndarray | None) -> None:
        assert r is not None
        self.states.append(np.array(r, copy=True))
        super().set_state(r)


def home_tcps() -> np.ndarray:
    kin = YumiKinematics(Config().ik)
    return np.stack([kin.fk(a, np.array(HOME_Q_RAD[a]))[:3, 3] for a in ARMS])


@pytest.fixture(scope="module")
def synthetic_forest() -> tuple[ForestModel, np.ndarray, np.ndarray]:
    """A forest on synthetic features: three clusters, each with its own absolute target.

    Returns (model, s0, π(s0)) with s0 a feature vector of the first cluster.
    """
    rng = np.random.default_rng(7)
    centres = rng.normal(size=(3, D)) * 3.0
    home = home_tcps().reshape(-1)
    targets = np.stack([home + k * OFFSETS_M.reshape(-1) for k in (1.0, -0.5, 0.5)])
    labels = rng.integers(0, 3, 300)
    X = centres[labels] + 0.1 * rng.normal(size=(300, D))
    model = train_forest(X, targets[labels], target="absolute")
    s0 = centres[0].copy()
    return model, s0, model.predict(s0).copy()


def build(
    model: ForestModel, s0: np.ndarray, lag: int = 0
) -> tuple[ControllerLoop, LoopClock, Features, LaggingServo, SpyForest]:
    now, perf = FakeTime(), FakeTime()
    features, link = Features(now, s0), LaggingServo(now, lag)
    ctrl = SpyForest(model)
    loop = ControllerLoop(Config(), ctrl, features, link, now_ns=now.now_ns, perf_ns=perf.now_ns)
    clock = LoopClock(ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: now.advance(PERIOD_NS))
    return loop, clock, features, link, ctrl


# --- (a) the loop with a goal-free controller ------------------------------------------------


def test_forest_is_goal_free_and_the_linear_servo_is_not(synthetic_forest) -> None:
    model = synthetic_forest[0]
    assert ForestController(model, max_step_m=0.005).goal_free
    assert not LinearServoController(D, 6, eta=0.1, max_step_m=0.005, gain=-1.0).goal_free


def test_nothing_moves_before_start_then_the_command_settles_on_the_policy(
    synthetic_forest,
) -> None:
    model, s0, r_star = synthetic_forest
    loop, clock, _, link, ctrl = build(model, s0)
    for _ in range(5):
        out = loop.tick(clock.tick())
        assert out.hold is HoldReason.NOT_STARTED and out.mode is DaemonMode.IDLE
    assert loop.drive == "none"
    assert all(np.array_equal(q, link.writes[0][0]) for q, _ in link.writes)
    assert ctrl.states == []  # not acting: no state handed over

    loop.start_command()
    errors = []
    for _ in range(40):
        out = loop.tick(clock.tick())
        assert out.hold is HoldReason.NONE and out.mode is DaemonMode.RUNNING
        assert math.isnan(out.feature_error)  # no feature-space goal
        assert out.action_m <= 0.005 + 1e-12
        errors.append(loop.r_cmd.reshape(-1) - r_star)
    assert loop.drive == "policy"
    assert any(
        "running (policy 'forest')" in e.text
        for e in loop.events
        if e.kind is EventKind.MODE_CHANGE
    )
    # Saturated steps first, then the first-order filter r_cmd ← r_cmd + g (r* − r_cmd):
    # each tick's error is (1 − g) times the last one, exactly (IK reaches every target).
    assert np.linalg.norm(errors[0]) > 0.02
    for e0, e1 in zip(errors[-10:-1], errors[-9:], strict=True):
        np.testing.assert_allclose(e1, (1.0 - GAIN) * e0, atol=1e-9)
    assert np.linalg.norm(errors[-1]) < 1e-5
    assert link.writes[-1][1] is ServoCommand.TRACK


def test_set_state_gets_the_commanded_not_the_measured_tcps(synthetic_forest) -> None:
    model, s0, _ = synthetic_forest
    loop, clock, _, _, ctrl = build(model, s0, lag=3)
    loop.tick(clock.tick())
    loop.start_command()
    loop.tick(clock.tick())  # re-anchors and takes the first step
    gaps = []
    for _ in range(15):
        r_before = loop.r_cmd.reshape(-1).copy()
        n = len(ctrl.states)
        loop.tick(clock.tick())
        assert len(ctrl.states) == n + 1  # once per tick, before act
        np.testing.assert_array_equal(ctrl.states[-1], r_before)
        r_meas = np.concatenate([loop.kin.fk(a, loop.q_meas[i])[:3, 3] for i, a in enumerate(ARMS)])
        gaps.append(float(np.linalg.norm(r_before - r_meas)))
    assert max(gaps) > 0.005  # the measured TCPs lag: the two really differ


def test_stale_features_hold_the_policy_and_it_resumes(synthetic_forest) -> None:
    model, s0, _ = synthetic_forest
    loop, clock, features, link, ctrl = build(model, s0)
    loop.tick(clock.tick())
    loop.start_command()
    for _ in range(3):
        loop.tick(clock.tick())
    features.frozen = True
    holds = [loop.tick(clock.tick()).hold for _ in range(6)]
    assert holds[-1] is HoldReason.STALE_FEATURES and loop.out.mode is DaemonMode.HOLDING
    n_states, q_held = len(ctrl.states), link.writes[-1][0].copy()
    for _ in range(3):
        loop.tick(clock.tick())
        assert np.array_equal(link.writes[-1][0], q_held)
    assert len(ctrl.states) == n_states  # the controller did not act on stale input
    assert any(e.kind is EventKind.STALE_FEATURES for e in loop.events)
    features.frozen = False
    assert loop.tick(clock.tick()).hold is HoldReason.NONE
    assert not np.array_equal(link.writes[-1][0], q_held)


def test_a_goal_is_refused_with_the_reason(synthetic_forest) -> None:
    model, s0, _ = synthetic_forest
    loop, clock, _, _, _ = build(model, s0)
    loop.tick(clock.tick())
    reason = loop.set_goal(Goal.single(np.zeros(D), 0.01))
    assert reason == "controller 'forest' is goal-free: send `rtdom cmd start`"
    assert reason == goal_free_reason("forest")
    assert loop.goal_id == 0 and loop.goals.status is GoalStatus.NONE
    assert loop.tick(clock.tick()).hold is HoldReason.NOT_STARTED  # a goal did not start it
    loop.start_command()
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.zeros(D), 0.01)) == reason
    assert loop.tick(clock.tick()).mode is DaemonMode.RUNNING  # the policy keeps running


def test_hold_stop_start_and_reset_commands(synthetic_forest) -> None:
    model, s0, _ = synthetic_forest
    loop, clock, _, link, _ = build(model, s0, lag=3)
    loop.tick(clock.tick())
    loop.start_command()
    for _ in range(3):
        loop.tick(clock.tick())
    loop.hold()
    q_held = link.writes[-1][0].copy()
    out = loop.tick(clock.tick())
    assert out.hold is HoldReason.COMMANDED and out.mode is DaemonMode.HOLDING
    assert np.array_equal(link.writes[-1][0], q_held)
    loop.start_command()  # lifts the hold
    assert loop.tick(clock.tick()).mode is DaemonMode.RUNNING

    loop.stop()
    out = loop.tick(clock.tick())
    assert out.mode is DaemonMode.IDLE and out.hold is HoldReason.NOT_STARTED
    assert link.writes[-1][1] is ServoCommand.STOP and loop.drive == "none"
    for _ in range(4):  # the lagging arm comes to rest short of the last command
        loop.tick(clock.tick())
    loop.start_command()
    loop.tick(clock.tick())
    # Re-anchored at the measured pose before its first step: one step from it at most.
    r_meas = np.stack([loop.kin.fk(a, loop.q_meas[i])[:3, 3] for i, a in enumerate(ARMS)])
    assert np.all(np.linalg.norm(loop.r_cmd - r_meas, axis=1) <= 0.005 + 1e-9)
    assert link.writes[-1][1] is ServoCommand.TRACK and loop.out.mode is DaemonMode.RUNNING

    loop.reset_model()
    out = loop.tick(clock.tick())
    assert out.hold is HoldReason.NOT_STARTED and out.mode is DaemonMode.IDLE


def test_start_does_not_start_a_goal_driven_controller() -> None:
    now, perf = FakeTime(), FakeTime()
    features, link = Features(now, np.zeros(D)), LaggingServo(now, 0)
    ctrl = LinearServoController(D, 6, eta=0.1, max_step_m=0.005, gain=-1.0)
    loop = ControllerLoop(Config(), ctrl, features, link, now_ns=now.now_ns, perf_ns=perf.now_ns)
    clock = LoopClock(ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: now.advance(PERIOD_NS))
    loop.tick(clock.tick())
    loop.start_command()
    out = loop.tick(clock.tick())
    assert out.hold is HoldReason.NO_GOAL and out.mode is DaemonMode.IDLE and loop.drive == "none"
    assert loop.set_goal(Goal.single(np.full(D, 0.01), 1e-4)) is None
    out = loop.tick(clock.tick())
    assert out.mode is DaemonMode.RUNNING and loop.drive == "goal"
    assert math.isfinite(out.feature_error) and out.feature_error > 0.0


# --- the daemon's start-up checks ------------------------------------------------------------


def forest_config(model_path: str) -> Config:
    cfg = load(CONFIG)
    forest = dataclasses.replace(cfg.controller.forest, model_path=model_path)
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, forest=forest))


def test_daemon_refuses_a_missing_model_file(caplog: pytest.LogCaptureFixture) -> None:
    cfg = forest_config("no/such/model.rtdom")
    with pytest.raises(DaemonStartError) as info:
        build_controller(cfg, 768)
    text = str(info.value)
    assert "no/such/model.rtdom: no such file" in text
    assert "controller.forest.model_path" in text and "working directory" in text
    with caplog.at_level(logging.ERROR, logger="rtdom.daemon"):
        assert run_daemon(cfg, seconds=0.1) == EXIT_CANNOT_START
    assert "no such file" in caplog.text


def test_daemon_refuses_a_model_of_another_feature_dimension(
    tmp_path: Path, synthetic_forest, caplog: pytest.LogCaptureFixture
) -> None:
    path = synthetic_forest[0].save(tmp_path / "small.rtdom")
    cfg = forest_config(str(path))
    with caplog.at_level(logging.ERROR, logger="rtdom.daemon"):
        assert run_daemon(cfg, seconds=0.1) == EXIT_CANNOT_START
    assert f"takes {D} features, the daemon provides 768" in caplog.text
    assert "perception.features = ['how']" in caplog.text


def test_shipped_config_is_the_dagger_world_with_how_features() -> None:
    cfg = load(CONFIG)
    assert cfg.world == default_config().world  # the world the forest was trained in
    assert cfg.perception.features == ("how",)
    assert cfg.controller == ControllerConfig(
        name="forest",
        forest=ForestConfig(model_path="models/bent.rtdom", task="bent", gain=GAIN),
    )
    # The bent pose at the human's rest pose (x = 0.575 m) lies inside the envelope.
    assert cfg.envelope.left_box_max_m[0] >= 0.575 and cfg.envelope.right_box_max_m[0] >= 0.575


# --- (b) lockstep on the cloth with HOW features and the scripted human ----------------------

#: World seed of the closed-loop runs (the human's trajectory); DAgger's episode seeds are
#: drawn from a SeedSequence and do not include it.
RUN_SEED = 12345
RUN_TICKS = 300  # 10 s at 30 Hz: the human visits several targets


@pytest.fixture(scope="module")
def bent_config(tmp_path_factory: pytest.TempPathFactory) -> Config:
    """The shipped config with a small forest trained by DAgger (1 iteration, 100 samples:
    about 10 s) at the daemon's 640x480, i.e. on the 768-D HOW feature."""
    cfg = load(CONFIG)
    params = DaggerParams(iterations=1, samples=100, episode_samples=20)
    res = run_dagger(cfg, "bent", params, progress=None)
    path = res.model.save(tmp_path_factory.mktemp("forest") / "bent.rtdom")
    return forest_config(str(path))


def test_lockstep_how_features_are_the_perception_process_features(bent_config) -> None:
    cfg = bent_config
    with make_lockstep(cfg, seed=RUN_SEED) as run:
        assert isinstance(run.loop.controller, ForestController)  # built from the file
        for _ in range(3):
            run.step()
        sample = run.features.latest()
        assert sample.valid and sample.values.shape == (768,)
        rgb, depth = run.world.render_rgbd()  # the same world state, rendered again
        pipeline = FramePipeline(cfg.perception, T_world_base_from_config(cfg))
        frame = Frame(rgb, depth, run.world.camera_intrinsics, run.world.T_world_camera, 0, 0)
        result = pipeline.process(frame)
        assert result.valid and result.values is not None
        np.testing.assert_array_equal(sample.values, result.values)


def test_forest_keeps_the_cloth_bent_while_the_human_moves(bent_config: Config) -> None:
    """The closed loop: the forest, fed HOW features of the rendered frame, keeps the TCPs
    near the expert's bent configuration while the human moves; holding still does not."""
    held = track_expert(bent_config, "bent", RUN_TICKS, RUN_SEED, start=False)
    driven = track_expert(bent_config, "bent", RUN_TICKS, RUN_SEED, start=True)
    # Same seed: the same human motion, and the human really moved the target.
    np.testing.assert_array_equal(driven.r_star_m, held.r_star_m)
    assert np.ptp(driven.r_star_m, axis=0).max() > 0.05
    assert held.unheld_ticks == 0 and driven.unheld_ticks == RUN_TICKS
    assert driven.act_errors == 0 and driven.ik_failures == 0
    h, d = held.errors_m, driven.errors_m
    print(
        f"\nmean ‖r_TCP − r*‖ over {RUN_TICKS} ticks: holding still {1e3 * h.mean():.1f} mm, "
        f"forest {1e3 * d.mean():.1f} mm (last 200 ticks: {1e3 * h[100:].mean():.1f} / "
        f"{1e3 * d[100:].mean():.1f} mm)"
    )
    assert d.mean() < 0.5 * h.mean()
    assert d[100:].mean() < 0.5 * h[100:].mean()  # after the first transit too


def test_forest_tracking_tool_reports_the_policy_against_holding(
    bent_config: Config, tmp_path: Path, load_tool: Callable[[str], ModuleType]
) -> None:
    tool = load_tool("forest_tracking")
    out = tmp_path / "tracking.json"
    model = bent_config.controller.forest.model_path
    argv = [model, "--ticks", "30", "--transit", "5", "--expert", "--json", str(out)]
    assert tool.main(argv) == 0
    m = json.loads(out.read_text())["metrics"]
    # The expert itself as the policy (the loop's own yardstick) moves toward r* where
    # holding still does not (30 ticks are still the transit: both policies step at the limit).
    expert = m["expert_mean_error_after_transit"]["value"]
    assert expert < m["hold_mean_error_after_transit"]["value"] - 30.0
    assert m["forest_unheld_ticks"]["value"] == 30 and m["forest_ik_failures"]["value"] == 0
    for who in ("forest", "hold", "expert"):
        assert m[f"{who}_mean_error"]["unit"] == "mm"
        assert 0.0 < m[f"{who}_mean_error_after_transit"]["value"] < 500.0
        # Bent's r* is inside the envelope: the reachable reading is the plain one.
        for fig in ("mean_error", "mean_error_after_transit", "p95_error_after_transit"):
            assert m[f"reachable_{who}_{fig}"]["value"] == pytest.approx(m[f"{who}_{fig}"]["value"])
    assert m["unreachable_mean_error_after_transit"]["value"] == 0.0


def test_expert_policy_is_the_forest_law_on_the_hands_r_star() -> None:
    """``δr = gain·(r*(hands) − r)`` with the hands read from the world at the tick; it holds
    with no world, no human or no state. The world here is a stand-in for the MuJoCo world's
    two calls (the tool test above runs it in the real loop)."""
    from rtdom.control.base import ActionSource
    from rtdom.tasks.cloth_tasks import expert_action
    from rtdom.tasks.tracking import ExpertPolicy

    hands = np.array([[0.45, 0.12, 0.30], [0.45, -0.12, 0.30]])

    class _World:  # the two World calls ExpertPolicy makes
        def __init__(self, hp: np.ndarray | None) -> None:
            self.hp = hp

        def human_positions(self) -> np.ndarray | None:
            return self.hp

        def to_base(self, p: np.ndarray) -> np.ndarray:
            return p - [0.0, 0.0, 0.1]

    pol = ExpertPolicy("bent", 4, max_step_m=1.0, gain=0.3)
    r = np.array([0.40, 0.10, 0.20, 0.40, -0.10, 0.20])
    assert pol.act(np.zeros(4)).source is ActionSource.HOLD  # no world yet
    pol.world = _World(hands)
    assert pol.act(np.zeros(4)).source is ActionSource.HOLD  # no state yet
    pol.set_state(r)
    base = hands - [0.0, 0.0, 0.1]
    want = 0.3 * (expert_action("bent", base[0], base[1]) - r)
    np.testing.assert_allclose(pol.act(np.zeros(4)).dr, want)
    pol.world = _World(None)  # the human gone
    assert pol.act(np.zeros(4)).source is ActionSource.HOLD


def test_policy_demo_starts_the_forest_in_the_real_deployment(
    bent_config: Config, tmp_path: Path
) -> None:
    """``rtdom demo`` with a goal-free controller: the four real processes, ``start`` instead
    of a goal, the daemon running the policy (it commands motion, never faults), every process
    exiting 0. Holds from deadline misses are allowed: how many there are depends on the
    machine (a 3x slower one missed 48 in 4 s), not on the feature under test. So is the age
    of the HOW features: on a machine 5x slower than the development one (render 20 ms, HOW
    25 ms) every frame arrived over the 0.1 s staleness limit and the daemon held all 4 s, so
    this test allows features up to 2 s old (the staleness hold has its own tests)."""
    from rtdom.tasks.demo import run_closed_loop_demo
    from rtdom.transport.session import free_tcp_port

    cfg = dataclasses.replace(
        bent_config,
        zenoh=bent_config.zenoh.replace(hub_port=free_tcp_port()),
        loop=dataclasses.replace(bent_config.loop, feature_max_age_s=2.0),
        robot="fdemo",
    )
    assert run_closed_loop_demo(cfg, seconds=4.0, out_dir=tmp_path) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["controller"] == "forest"
    assert "running" in summary["modes_seen"]
    assert "fault" not in summary["modes_seen"]
    assert summary["max_step_mm"] > 0.0  # the policy commanded motion
    assert all(code == 0 for code in summary["exit_codes"].values())
