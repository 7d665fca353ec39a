"""LoopConfig / EnvelopeConfig through rtdom.schema.build: defaults, nesting, invariants."""

from __future__ import annotations

import typing

import pytest

from rtdom.motion.config import EnvelopeConfig
from rtdom.runtime.clock import ClockMode
from rtdom.runtime.config import (
    BudgetsConfig,
    ClockModeName,
    LoopConfig,
    RealtimeConfig,
)
from rtdom.schema import ConfigError, build, describe

#: 0.1 ms for every stage: fits a 250 Hz period.
TINY_BUDGETS = {
    f"{s}_ms": 0.1 for s in ("read", "act", "envelope", "ik", "write", "publish", "learn")
}


def test_defaults() -> None:
    cfg = build(LoopConfig, {})
    assert cfg == LoopConfig()
    assert cfg.rate_hz == 30.0 and cfg.mode == "wall_periodic"
    assert cfg.budgets.act_ms == 5.0
    assert cfg.feature_max_age_s == 0.1
    assert cfg.realtime == RealtimeConfig(sched_fifo_priority=0, cpu_affinity=(), mlock=False)
    assert cfg.period_ns == 33_333_333


def test_build_nested_tables() -> None:
    cfg = build(
        LoopConfig,
        {
            "rate_hz": 20,
            "mode": "sim_stepped",
            "budgets": {"act_ms": 10.0, "ik_ms": 8},
            "realtime": {"sched_fifo_priority": 80, "cpu_affinity": [1], "mlock": True},
        },
        source="daemon.toml",
        prefix="loop",
    )
    assert cfg.rate_hz == 20.0 and ClockMode(cfg.mode) is ClockMode.SIM_STEPPED
    assert cfg.budgets.act_ms == 10.0 and cfg.budgets.ik_ms == 8.0
    assert cfg.realtime.cpu_affinity == (1,) and cfg.realtime.mlock


def test_every_mode_name_is_a_clock_mode() -> None:
    assert {ClockMode(m) for m in typing.get_args(ClockModeName)} == set(ClockMode)


@pytest.mark.parametrize(
    ("data", "field", "text"),
    [
        ({"rate_hz": 100.0}, "loop.budgets", "sum to 26 ms, which must be < the period (10.000 ms"),
        ({"mode": "fast"}, "loop.mode", "must be one of"),
        ({"budgets": {"act_ms": 0}}, "loop.budgets.act_ms", "must be > 0"),
        ({"budgets": {"plan_ms": 1}}, "loop.budgets.plan_ms", "unknown key"),
        ({"realtime": {"sched_fifo_priority": 100}}, "loop.realtime.sched_fifo_priority", "<= 99"),
        ({"realtime": {"cpu_affinity": [0, 0]}}, "loop.realtime.cpu_affinity", "twice"),
        ({"realtime": {"cpu_affinity": [-1]}}, "loop.realtime.cpu_affinity[0]", ">= 0"),
        ({"feature_max_age_s": 0.01}, "loop.feature_max_age_s", "shorter than one tick"),
        (
            {"phase_lead_ms": -7.0},  # the 7 ms wait would end before the quantile's frames
            "loop.phase_lead_ms",
            "starts ticks so early that the 7 ms feature wait ends",
        ),
        (
            {"rate_hz": 250.0, "spin_us": 5000.0, "budgets": TINY_BUDGETS},
            "loop.spin_us",
            "must be < the period (4.000 ms)",
        ),
    ],
)
def test_invalid_loop_configs_name_the_field(
    data: dict[str, object], field: str, text: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        build(LoopConfig, data, source="daemon.toml", prefix="loop")
    assert exc.value.field == field
    assert text in exc.value.message
    assert str(exc.value).startswith("daemon.toml: ")


def test_budget_total() -> None:
    assert BudgetsConfig().total_ms() == pytest.approx(26.0)


def test_envelope_config_build_and_invariants() -> None:
    cfg = build(EnvelopeConfig, {"max_step_m": 0.01, "left_box_min_m": [0.2, 0.0, 0.05]})
    assert cfg.max_step_m == 0.01 and cfg.left_box_min_m == (0.2, 0.0, 0.05)
    with pytest.raises(ConfigError, match="right_box_max_m: z upper bound"):
        build(EnvelopeConfig, {"right_box_max_m": [0.65, 0.05, 0.0]})
    with pytest.raises(ConfigError, match="min_separation_m"):
        build(EnvelopeConfig, {"min_separation_m": 0.4})
    with pytest.raises(ConfigError, match="must have 3 elements"):
        build(EnvelopeConfig, {"left_box_min_m": [0.2, 0.0]})


def test_every_field_is_documented() -> None:
    for cls in (LoopConfig, EnvelopeConfig):
        for name, _tp, _default, doc in describe(cls):
            assert doc, name
