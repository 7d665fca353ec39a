"""The controller contract: validation that names the argument and leaves state untouched."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from rtdom.control.base import Action, ActionSource, Controller, ControllerInputError, saturate
from rtdom.control.config import ControllerConfig
from rtdom.control.registry import make_controller

D, P = 4, 3
BAD: dict[str, Any] = {
    "nan": np.array([0.0, np.nan, 0.0, 0.0]),
    "inf": np.array([0.0, 0.0, np.inf, 0.0]),
    "-inf": np.array([-np.inf, 0.0, 0.0, 0.0]),
    "short": np.zeros(D - 1),
    "matrix": np.zeros((D, 1)),
    "text": "abcd",
}


def controllers() -> list[Controller]:
    out = []
    for name in ("fogpr", "jacobian", "linear"):
        c = make_controller(ControllerConfig(name=name), D, P)
        rng = np.random.default_rng(0)
        for _ in range(20):
            c.learn(rng.normal(size=D), 1e-3 * rng.normal(size=P))
        c.reset(np.ones(D))
        out.append(c)
    return out


def snapshot(c: Controller) -> dict[str, object]:
    """Everything a controller holds, deep-copied (arrays compared by value)."""
    state = copy.deepcopy({k: v for k, v in vars(c).items() if k != "_rng"})
    if "_rng" in vars(c):
        state["_rng"] = c._rng.bit_generator.state  # type: ignore[attr-defined]
    return state


def same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dict__") and not isinstance(a, type):
        return same(vars(a), vars(b))
    return a == b


@pytest.mark.parametrize("ctrl", controllers(), ids=lambda c: c.name)
@pytest.mark.parametrize("bad", list(BAD), ids=str)
def test_bad_inputs_name_the_argument_and_change_nothing(ctrl: Controller, bad: str) -> None:
    x = BAD[bad]
    good_s, good_dr = np.zeros(D), np.zeros(P)
    calls = {
        "s": lambda: ctrl.act(x),
        "s_goal": lambda: ctrl.act(good_s, x),
        "ds": lambda: ctrl.learn(x, good_dr),
        "goal": lambda: ctrl.reset(x),
    }
    for arg, call in calls.items():
        before = snapshot(ctrl)
        with pytest.raises(ControllerInputError, match=f"^{arg}:"):
            call()
        assert same(before, snapshot(ctrl)), f"{arg}: state changed by a rejected call"
    before = snapshot(ctrl)
    with pytest.raises(ControllerInputError, match="^dr:"):
        ctrl.learn(good_s, np.array([np.nan, 0.0, 0.0]))
    assert same(before, snapshot(ctrl))
    with pytest.raises(ControllerInputError, match="^ds: magnitude above"):
        ctrl.learn(np.full(D, 1e200), good_dr)
    assert same(before, snapshot(ctrl))
    # the comparison is not vacuous: an accepted call of a learning controller changes state
    ctrl.learn(np.full(D, 0.5), np.full(P, 1e-3))
    assert same(before, snapshot(ctrl)) == (ctrl.name == "linear")


@pytest.mark.parametrize("ctrl", controllers(), ids=lambda c: c.name)
def test_act_shapes_goal_handling_and_saturation(ctrl: Controller) -> None:
    a = ctrl.act(np.zeros(D))  # goal from reset
    assert isinstance(a, Action)
    assert a.dr.shape == (P,) and np.all(np.isfinite(a.dr))
    assert np.linalg.norm(a.dr) <= ctrl.max_step_m * (1 + 1e-12)
    assert a.source in {ActionSource.MEAN, ActionSource.SAMPLE, ActionSource.SATURATED}
    assert 0.0 <= a.variance <= 1.0
    far = ctrl.act(np.zeros(D), 1e3 * np.ones(D))
    if ctrl.name != "fogpr":  # the GP's mean decays far from its data; the others scale up
        assert far.source is ActionSource.SATURATED
        assert np.linalg.norm(far.dr) == pytest.approx(ctrl.max_step_m)
    ctrl.reset(None)
    hold = ctrl.act(np.zeros(D))
    assert hold.source is ActionSource.HOLD and not hold.dr.any()
    assert ctrl.goal is None


def test_reset_keeps_learned_model_and_clear_discards_it() -> None:
    c = make_controller(ControllerConfig(name="jacobian"), 2, 2)
    J0 = c.jacobian.copy()  # type: ignore[attr-defined]
    c.learn(np.array([0.0, 1.0]), np.array([1e-2, 0.0]))
    learned = c.jacobian.copy()  # type: ignore[attr-defined]
    assert not np.array_equal(learned, J0)
    c.reset(np.ones(2))
    np.testing.assert_array_equal(c.jacobian, learned)  # type: ignore[attr-defined]
    c.clear()
    np.testing.assert_array_equal(c.jacobian, J0)  # type: ignore[attr-defined]


def test_goal_is_copied() -> None:
    c = make_controller(ControllerConfig(name="linear"), 2, 2)
    g = np.array([1.0, 2.0])
    c.reset(g)
    g[:] = 0.0
    np.testing.assert_array_equal(c.goal, [1.0, 2.0])


def test_saturate_scales_along_direction() -> None:
    v = np.array([3.0, 4.0])
    assert saturate(v, 1.0)
    np.testing.assert_allclose(v, [0.6, 0.8])
    assert not saturate(v, 2.0)
    np.testing.assert_allclose(v, [0.6, 0.8])
