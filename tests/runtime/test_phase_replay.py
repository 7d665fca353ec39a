"""``tools/phase_replay.py``: the phase lock and the read rule replayed on arrival times.

Pure arithmetic on a synthetic stream (the tool's input is a recorded run's arrivals): a
steady camera with one frame 9 ms late. The read rule before session 6 (no skip of last
period's frame) turns that one late frame into a chain in which every later frame is taken
a period late; the shipped rule takes them on arrival.
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType

import numpy as np


def test_one_late_frame_starts_a_chain_only_without_the_skip(
    load_tool: Callable[[str], ModuleType],
) -> None:
    tool = load_tool("phase_replay")
    rng = np.random.default_rng(0)
    k = np.arange(1200)
    recv = (k * tool.PERIOD_NS + 12_000_000 + rng.normal(0.0, 0.3e6, k.size)).astype(np.int64)
    recv[600] += 9_000_000  # after the tick's 7 ms wait: taken by the next tick
    shipped = tool.replay(recv, 0.95, -3.0, 7.0, skip_old=True)
    old = tool.replay(recv, 0.95, -3.0, 7.0, skip_old=False)
    assert np.percentile(shipped, 99) < 3.0  # [ms]: compute only, frames taken on arrival
    # Without the skip every frame after the late one waits a period: about half the run.
    assert np.mean(old > 30.0) > 0.4
    assert np.all(old[:400] < 3.0)  # before it, the two rules agree
