"""GoalManager: validation reasons, single / set / sequence selection, timeout, cancel."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from rtdom.runtime.goals import Goal, GoalManager, GoalStatus, validate
from rtdom.transport import messages
from rtdom.transport.base import MessageError
from rtdom.transport.messages import MAX_GOAL_TIMEOUT_S
from rtdom.vocabulary import GoalMode

S = 1_000_000_000  # ns per s
D = 3


def goal(mode: GoalMode, targets: object, tol: float = 0.1, **kw: object) -> Goal:
    return Goal(mode, np.array(targets, dtype=float), tol, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("make", "error"),
    [
        (
            lambda: goal(GoalMode.SET, [[0.0, math.nan, 0.0], [1, 1, 1]]),
            r"Goal.targets: must be finite \(nan at flat index 1\)",
        ),
        (
            lambda: goal(GoalMode.SET, [[0.0, 0, 0], [1, math.inf, 1]]),
            r"Goal.targets: must be finite \(inf at flat index 4\)",
        ),
        (
            lambda: Goal(GoalMode.SET, np.zeros((0, D)), 0.1),
            r"Goal.targets: needs 1-256 targets \(got 0\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], tol=0.0),
            r"Goal.tolerance: must be > 0.0 \(got 0.0\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], tol=math.nan),
            r"Goal.tolerance: must be finite \(got nan\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0], [1, 1, 1]]),
            r"Goal.targets: mode 'single' takes exactly one target \(got 2\)",
        ),
        (
            lambda: Goal(GoalMode.SINGLE, np.zeros(D), 0.1),
            r"Goal.targets: must have shape N×N \(got \(3,\)\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], timeout_s=0.0),
            r"Goal.timeout_s: must be > 0 \(inf for none\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], timeout_s=-1.0),
            r"Goal.timeout_s: must be >= 0.0 \(got -1.0\)",
        ),
        (
            lambda: goal(GoalMode.SET, [[0.0, 0, 0]], costs=np.zeros(1)),
            r"Goal.costs: costs are only meaningful for a sequence goal",
        ),
        (
            lambda: goal(GoalMode.SEQUENCE, [[0.0, 0, 0]], costs=np.zeros(2)),
            r"Goal.costs: must be a numeric vector of length K=1",
        ),
        (
            lambda: goal(GoalMode.SEQUENCE, [[0.0, 0, 0]], costs=np.array([-1.0])),
            r"Goal.costs: must be finite and >= 0",
        ),
        (
            lambda: Goal(GoalMode.SINGLE, np.array([["a", "b", "c"]]), 0.1),
            r"Goal.targets: must be real numbers",
        ),
        (
            lambda: Goal("spiral", np.zeros((1, D)), 0.1),  # type: ignore[arg-type]
            r"Goal.mode: ",
        ),
    ],
)
def test_a_goal_is_checked_when_built_and_names_the_field(
    make: Callable[[], Goal], error: str
) -> None:
    # In process as on the wire: the one goal check (messages.check_goal) runs in the
    # constructor, so no unchecked goal exists to reach the manager.
    with pytest.raises(MessageError, match=f"^{error}"):
        make()


@pytest.mark.parametrize(
    ("g", "reason"),
    [
        (
            goal(GoalMode.SINGLE, [[0.0, 0.0]]),
            "goal targets have dimension 2; the active feature has dimension 3",
        ),
        (Goal(GoalMode.SET, np.zeros((5, D)), 0.1), "too many targets: 5 > the limit of 4"),
    ],
)
def test_validate_checks_what_the_goal_cannot_know(g: Goal, reason: str) -> None:
    assert validate(g, D, max_targets=4) == reason


def test_valid_goal_passes_validation() -> None:
    assert validate(Goal.single(np.zeros(D), 0.1, timeout_s=5.0), D) is None


def test_rejected_goal_keeps_the_current_one() -> None:
    gm = GoalManager(D)
    assert gm.set_goal(Goal.single(np.ones(D), 0.1), 0) is None
    reason = gm.set_goal(Goal.single(np.ones(2), 0.1), 0)
    assert reason is not None and reason.startswith("goal targets have dimension 2")
    assert gm.status is GoalStatus.ACTIVE
    t = gm.active_target(np.zeros(D), 0)
    assert t is not None and t.tolist() == [1.0, 1.0, 1.0]


def test_no_goal_means_no_target() -> None:
    gm = GoalManager(D)
    assert gm.status is GoalStatus.NONE
    assert gm.active_target(np.zeros(D), 0) is None


def test_single_goal_is_reached_within_tolerance() -> None:
    gm = GoalManager(D)
    gm.set_goal(Goal.single(np.array([1.0, 0.0, 0.0]), tolerance=0.1), 0)
    t = gm.active_target(np.zeros(D), 0)
    assert t is not None and t.tolist() == [1.0, 0.0, 0.0]
    assert gm.distance == pytest.approx(1.0)
    assert gm.active_target(np.array([0.95, 0.0, 0.0]), 1) is None
    assert gm.status is GoalStatus.REACHED
    assert gm.distance == pytest.approx(0.05)
    assert gm.remaining == 0


def test_set_goal_the_closest_target_wins() -> None:
    gm = GoalManager(D)
    targets = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]
    gm.set_goal(goal(GoalMode.SET, targets, tol=0.05), 0)
    t = gm.active_target(np.array([0.0, 0.6, 0.1]), 0)
    assert t is not None and t.tolist() == [0, 1.0, 0] and gm.active_index == 1
    # The feature moved: another member of the hidden state is now the closest.
    t = gm.active_target(np.array([0.1, 0.0, 0.8]), 1)
    assert t is not None and gm.active_index == 2
    assert gm.status is GoalStatus.ACTIVE and gm.remaining == 3
    # Reaching any member reaches the hidden state.
    assert gm.active_target(np.array([1.0, 0.0, 0.02]), 2) is None
    assert gm.status is GoalStatus.REACHED and gm.active_index == 0


def test_sequence_goes_to_the_closest_remaining_and_removes_reached_targets() -> None:
    gm = GoalManager(D)
    targets = [[0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]
    gm.set_goal(goal(GoalMode.SEQUENCE, targets, tol=0.1), 0)
    s = np.array([1.2, 0.0, 0.0])
    assert gm.active_index == -1
    gm.active_target(s, 0)
    assert gm.active_index == 1 and gm.remaining == 3
    # Within tolerance of target 1: it is removed and the closest remaining one
    # (target 2 at 0.95 versus target 0 at 1.05) is chosen in the same tick.
    t = gm.active_target(np.array([1.05, 0.0, 0.0]), 1)
    assert gm.reached_count == 1 and gm.remaining == 2
    assert t is not None and gm.active_index == 2
    t = gm.active_target(np.array([1.95, 0.0, 0.0]), 2)
    assert t is not None and t.tolist() == [0, 0, 0] and gm.active_index == 0
    assert gm.remaining == 1
    assert gm.active_target(np.array([0.01, 0.0, 0.0]), 3) is None
    assert gm.status is GoalStatus.REACHED and gm.reached_count == 3


def test_sequence_costs_set_the_order() -> None:
    gm = GoalManager(D)
    targets = [[0.5, 0, 0], [1.0, 0, 0], [3.0, 0, 0]]
    # Costs make the far target first although the first is closest (paper Eq. f_h2).
    costs = np.array([10.0, 20.0, 0.0])
    gm.set_goal(goal(GoalMode.SEQUENCE, targets, tol=0.1, costs=costs), 0)
    gm.active_target(np.zeros(D), 0)
    assert gm.active_index == 2
    # Passing through target 0 does not remove it: it is not the chosen one.
    gm.active_target(np.array([0.5, 0.0, 0.0]), 1)
    assert gm.reached_count == 0 and gm.active_index == 2
    gm.active_target(np.array([3.0, 0.0, 0.0]), 2)
    assert gm.reached_count == 1 and gm.active_index == 0


def test_sequence_reaching_several_targets_in_one_tick_finishes() -> None:
    gm = GoalManager(D)
    gm.set_goal(goal(GoalMode.SEQUENCE, [[0, 0, 0], [0.01, 0, 0]], tol=0.1), 0)
    assert gm.active_target(np.zeros(D), 0) is None
    assert gm.status is GoalStatus.REACHED and gm.reached_count == 2


def test_timeout_ends_the_goal_but_reaching_is_checked_first() -> None:
    gm = GoalManager(D)
    gm.set_goal(Goal.single(np.ones(D), 0.1, timeout_s=2.0), 10 * S)
    assert gm.active_target(np.zeros(D), 11 * S) is not None
    assert gm.elapsed_s(11 * S) == pytest.approx(1.0)
    assert gm.active_target(np.zeros(D), 12 * S) is None
    assert gm.status is GoalStatus.TIMED_OUT
    gm.set_goal(Goal.single(np.ones(D), 0.1, timeout_s=2.0), 20 * S)
    assert gm.active_target(np.ones(D), 22 * S) is None
    assert gm.status is GoalStatus.REACHED


def test_non_finite_feature_holds_without_changing_the_goal_but_times_out() -> None:
    gm = GoalManager(D)
    gm.set_goal(Goal.single(np.ones(D), 0.1, timeout_s=1.0), 0)
    bad = np.array([math.nan, 1.0, 1.0])
    assert gm.active_target(bad, 0) is None
    assert gm.status is GoalStatus.ACTIVE
    assert gm.active_target(bad, 2 * S) is None
    assert gm.status is GoalStatus.TIMED_OUT


def test_cancel_and_shape_errors() -> None:
    gm = GoalManager(D)
    gm.set_goal(Goal.single(np.ones(D), 0.1), 0)
    gm.cancel()
    assert gm.status is GoalStatus.CANCELLED
    assert gm.active_target(np.zeros(D), 0) is None
    with pytest.raises(ValueError, match=r"s: expected shape \(3,\)"):
        gm.active_target(np.zeros(4), 0)
    with pytest.raises(ValueError, match="feature_dim"):
        GoalManager(0)


def test_targets_are_copied_and_returned_from_the_preallocated_buffer() -> None:
    gm = GoalManager(D)
    src = np.array([[1.0, 2.0, 3.0]])
    gm.set_goal(Goal(GoalMode.SINGLE, src, 0.1), 0)
    src[0, 0] = 99.0  # the client's array changing later does not change the goal
    t1 = gm.active_target(np.zeros(D), 0)
    t2 = gm.active_target(np.zeros(D), 1)
    assert t1 is not None and t2 is not None
    assert t1.tolist() == [1.0, 2.0, 3.0]
    assert np.shares_memory(t1, t2)


def test_switching_the_feature_dimension_cancels_the_goal() -> None:
    gm = GoalManager(D)
    gm.set_goal(Goal.single(np.ones(D), 0.1), 0)
    gm.set_feature_dim(5)
    assert gm.status is GoalStatus.CANCELLED and gm.feature_dim == 5
    assert gm.set_goal(Goal.single(np.ones(5), 0.1), 0) is None
    assert gm.active_target(np.zeros(5), 0) is not None


# ------------------------------------------------- the bounds of the decoder apply here too


@pytest.mark.parametrize(
    ("make", "error"),
    [
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], timeout_s=1e300),
            r"Goal.timeout_s: must be <= 86400 s \(24 h; 0 means no timeout\) \(got 1e\+300\)",
        ),
        (
            lambda: goal(GoalMode.SINGLE, [[0.0, 0, 0]], tol=1e308),
            r"Goal.tolerance: must be <= 1e\+06 feature units",
        ),
        (
            lambda: goal(GoalMode.SET, [[0.0, 0, 0], [1e300, 1e300, 1e300]]),
            r"Goal.targets: magnitude 1e\+300 at flat index 3 exceeds the bound 1e\+08",
        ),
        (
            lambda: goal(GoalMode.SEQUENCE, [[0.0, 0, 0]], costs=np.array([1e300])),
            r"Goal.costs: must be <= 1.28e\+10 \(the largest feature distance\)",
        ),
    ],
    ids=["timeout-1e300", "tolerance-1e308", "targets-1e300", "cost-1e300"],
)
def test_the_issue_values_cannot_make_a_goal(make: Callable[[], Goal], error: str) -> None:
    with pytest.raises(MessageError, match=f"^{error}"):
        make()


def test_a_huge_timeout_is_refused_not_an_overflow_and_the_goal_is_kept() -> None:
    gm = GoalManager(D)
    assert gm.set_goal(Goal.single(np.ones(D), 0.1, timeout_s=5.0), 0) is None
    # Once: OverflowError out of set_goal (the deadline in ns), through the daemon's handler.
    # Now no such goal can be built, so the manager keeps the one it has.
    with pytest.raises(MessageError, match=r"^Goal.timeout_s: must be <= 86400"):
        gm.set_goal(Goal.single(np.zeros(D), 0.1, timeout_s=1e300), S)
    assert gm.status is GoalStatus.ACTIVE
    t = gm.active_target(np.zeros(D), S)
    assert t is not None and t.tolist() == [1.0, 1.0, 1.0]  # the old goal, its old deadline
    assert gm.active_target(np.zeros(D), 5 * S) is None and gm.status is GoalStatus.TIMED_OUT
    # The longest accepted timeout still gives a deadline.
    assert gm.set_goal(Goal.single(np.ones(D), 0.1, timeout_s=MAX_GOAL_TIMEOUT_S), 0) is None


def test_one_goal_mode_and_a_request_becomes_a_goal() -> None:
    assert messages.GoalRequest.__annotations__["mode"] == "GoalMode"  # the one enum
    req = messages.GoalRequest(GoalMode.SET, np.ones((2, D)), 0.2, 0.0, "centroid")
    g = Goal.from_request(req)
    assert g.mode is GoalMode.SET and g.tolerance == 0.2 and math.isinf(g.timeout_s)
    assert validate(g, D) is None
    timed = Goal.from_request(
        messages.GoalRequest(GoalMode.SINGLE, np.ones((1, D)), 0.2, 3.0, "centroid")
    )
    assert timed.timeout_s == 3.0
