"""Smoke runs of the EGM benchmark: both modes run and report the required metrics."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtdom.benchmarks.egm import SMOKE_S, main


def _check_required(metrics: dict[str, dict[str, object]]) -> None:
    for name in ("egm_reply", "egm_missed_replies", "egm_lost_packets"):
        assert name in metrics
    assert metrics["egm_reply"]["unit"] == "ms"
    assert metrics["egm_missed_replies"]["unit"] == "count"
    assert metrics["egm_lost_packets"]["unit"] == "count"


def test_bench_egm_isolated_smoke_writes_the_required_metrics(tmp_path: Path) -> None:
    out = tmp_path / "egm.json"
    assert main(["--isolated", "--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    _check_required(data["metrics"])
    assert data["metrics"]["egm_reply"]["n"] > 100
    assert "machine" in data


@pytest.mark.timeout(240)
def test_bench_egm_deployment_smoke_measures_replies_while_the_daemon_works(
    tmp_path: Path,
) -> None:
    """The CI smoke size (SMOKE_S) of the real HIL deployment with FO-GPR in the daemon.

    Counts are checked against what the protocol allows, never against the machine's speed:
    on a slow or loaded machine the emulator skips cycles and the daemon skips ticks (both
    are counted and reported), so only upper bounds and consistency are asserted.
    """
    out = tmp_path / "egm.json"
    seconds = SMOKE_S
    assert main(["--smoke", "--warmup", "2", "--json", str(out)]) == 0
    metrics = json.loads(out.read_text())["metrics"]
    _check_required(metrics)
    n_replies = metrics["egm_reply"]["n"]
    robot_messages = metrics["egm_robot_messages"]["value"]
    # Replies were measured in the window, at most one per robot message (2 arms, 250 Hz).
    assert 0 < n_replies <= 2 * 250 * seconds * 1.05
    assert metrics["egm_replies"]["value"] >= n_replies - 10
    # The servo and the emulator cut their windows at slightly different times (each takes
    # its mark when its loop next gets to it): replies in the servo's window outside the
    # emulator's had no robot message counted, at most one per arm per 4 ms cycle.
    skew_s = metrics["egm_window_skew"]["value"] * 1e-3
    assert metrics["egm_replies"]["value"] <= robot_messages + 10 + 2 * 250 * skew_s * 1.05
    # The daemon ran its 30 Hz loop over the same window (never faster than its rate), and
    # every process exited cleanly.
    assert 0 < metrics["loop_ticks"]["value"] <= 30 * seconds * 1.05 + 2
    assert metrics["processes_exit_nonzero"]["value"] == 0
