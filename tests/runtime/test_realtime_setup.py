"""apply_realtime: clear log lines, refusals never raise, GC freeze and slack collection."""

from __future__ import annotations

import errno
import gc
import logging
import os
import sys
import threading
import weakref
from collections.abc import Iterator

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController, threadpool_info

from rtdom.runtime import rt
from rtdom.runtime.config import RealtimeConfig
from rtdom.transport import threads


@pytest.fixture(autouse=True)
def _keep_gc_and_affinity() -> Iterator[None]:
    cpus = os.sched_getaffinity(0)
    blas = ThreadpoolController().info()
    switch_s = sys.getswitchinterval()
    helpers = threads.helper_priority()
    yield
    threads.set_helper_priority(helpers)  # no later test's threads may ask for SCHED_FIFO
    sys.setswitchinterval(switch_s)
    rt.restore_gc()
    os.sched_setaffinity(0, cpus)
    for pool in blas:  # the pools' sizes as they were (apply_realtime limits them for good)
        ThreadpoolController().select(filepath=pool["filepath"]).limit(limits=pool["num_threads"])


def test_everything_off_says_so() -> None:
    lines = rt.apply_realtime(RealtimeConfig(gc_freeze=False, blas_threads=0, gil_switch_ms=0.0))
    assert lines == [
        "CPU affinity off (cpu_affinity = [])",
        "memory locking off (mlock = false)",
        "SCHED_FIFO off (sched_fifo_priority = 0)",
        "BLAS threads: library default (blas_threads = 0)",
        "GIL switch interval: Python's default (gil_switch_ms = 0)",
        "garbage collector left automatic (gc_freeze = false)",
    ]
    assert gc.isenabled()


def test_blas_pools_are_limited_to_one_thread_by_default() -> None:
    # numpy's BLAS pool (one thread per core by default) runs its workers at normal
    # priority; the real-time processes keep every BLAS call on the loop thread.
    assert np.dot(np.ones(2), np.ones(2)) == 2.0  # numpy's BLAS is loaded
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(gc_freeze=False), state=state)
    assert "BLAS threads limited to 1" in lines
    pools = [p for p in threadpool_info() if p["user_api"] == "blas"]
    assert pools and all(p["num_threads"] == 1 for p in pools)
    assert state.blas_threads == 1


def test_the_gil_switch_interval_is_shortened_by_default() -> None:
    # Another thread holding the GIL keeps the SCHED_FIFO loop waiting up to the interval.
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(gc_freeze=False), state=state)
    assert "GIL switch interval set to 0.1 ms" in lines
    assert abs(sys.getswitchinterval() - 0.0001) < 1e-9 and state.gil_switch_ms == 0.1


def test_affinity_to_the_current_cpu_set_works() -> None:
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(cpu_affinity=cpus, gc_freeze=False), state=state)
    assert lines[0] == f"CPU affinity set to {list(cpus)}"
    assert state.cpu_affinity == cpus


def test_affinity_outside_the_allowed_set_is_refused_with_the_allowed_list(
    caplog: pytest.LogCaptureFixture,
) -> None:
    allowed = sorted(os.sched_getaffinity(0))
    bad = max(allowed) + 100
    with caplog.at_level(logging.INFO, logger="rtdom.runtime.rt"):
        lines = rt.apply_realtime(RealtimeConfig(cpu_affinity=(bad,), gc_freeze=False))
    assert lines[0] == (
        f"CPU affinity [{bad}] refused: CPU(s) [{bad}] are not available to this process "
        f"(allowed CPUs: {allowed})"
    )
    refusal = [r for r in caplog.records if r.getMessage() == lines[0]]
    assert refusal and refusal[0].levelno == logging.WARNING
    assert sorted(os.sched_getaffinity(0)) == allowed


def test_affinity_os_error_is_a_log_line(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(pid: int, cpus: object) -> None:
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    cpu = min(os.sched_getaffinity(0))
    lines = rt.apply_realtime(RealtimeConfig(cpu_affinity=(cpu,), gc_freeze=False))
    assert lines[0].startswith(f"CPU affinity [{cpu}] refused: Invalid argument")


def test_sched_fifo_refusal_is_a_clear_line_and_does_not_raise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def refuse(pid: int, policy: int, param: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(sched_fifo_priority=80, gc_freeze=False), state=state)
    assert lines[2] == (
        "SCHED_FIFO priority 80 refused: Operation not permitted (run as root or grant "
        "CAP_SYS_NICE / rtprio in limits.conf, or LimitRTPRIO= in the systemd unit)"
    )
    assert state.sched_fifo_priority == 0


def test_sched_fifo_success_asks_for_fifo_on_the_calling_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[tuple[int, int, int]] = []

    def accept(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append((pid, policy, param.sched_priority))

    monkeypatch.setattr(os, "sched_setscheduler", accept)
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(sched_fifo_priority=80, gc_freeze=False), state=state)
    assert calls == [(0, os.SCHED_FIFO, 80)]
    assert lines[2] == "SCHED_FIFO priority 80 set (helper threads: 79 as each next runs)"
    assert state.sched_fifo_priority == 80
    # A helper thread takes the priority below the loop's on its next run, once.
    helper: list[tuple[int, int, int]] = []

    def run_helper() -> None:
        start = len(calls)
        threads.adopt_helper_priority()
        threads.adopt_helper_priority()
        helper.extend(calls[start:])

    t = threading.Thread(target=run_helper)
    t.start()
    t.join()
    assert helper == [(0, os.SCHED_FIFO, 79)]


def test_mlock_refusal_names_the_limit_to_raise(monkeypatch: pytest.MonkeyPatch) -> None:
    flags: list[int] = []

    def refuse(f: int) -> int:
        flags.append(f)
        return errno.ENOMEM

    monkeypatch.setattr(rt, "mlockall", refuse)
    lines = rt.apply_realtime(RealtimeConfig(mlock=True, gc_freeze=False))
    assert flags == [rt.MCL_CURRENT | rt.MCL_FUTURE]
    assert lines[1].startswith("memory locking (mlockall) refused: Cannot allocate memory")
    assert "RLIMIT_MEMLOCK" in lines[1]


def test_mlock_success_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rt, "mlockall", lambda f: 0)
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(mlock=True, gc_freeze=False), state=state)
    assert lines[1] == "memory locked (mlockall MCL_CURRENT|MCL_FUTURE)"
    assert state.memory_locked


def test_real_libc_binding_reports_errno() -> None:
    # flags = 0 is invalid for mlockall(2): exercises the ctypes path without locking memory.
    assert rt._mlockall(0) == errno.EINVAL


def test_gc_freeze_then_collect_only_in_the_slack() -> None:
    state = rt.RealtimeState()
    lines = rt.apply_realtime(RealtimeConfig(), state=state)
    assert state.gc_frozen
    assert not gc.isenabled()
    assert gc.get_freeze_count() > 0
    assert lines[-1].startswith("garbage collector frozen (")

    class Node:
        other: object = None

    a, b = Node(), Node()
    a.other, b.other = b, a  # a reference cycle: only the cyclic GC frees it
    alive = weakref.ref(a)
    del a, b
    assert alive() is not None  # automatic collection is off
    assert not rt.collect_in_slack(slack_ns=100_000, needed_ns=1_000_000)
    assert alive() is not None  # not enough slack: nothing ran
    assert rt.collect_in_slack(slack_ns=5_000_000, needed_ns=1_000_000)
    assert alive() is None

    rt.restore_gc()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_the_process_entry_exits_with_the_heap_frozen_and_main_alone_does_not() -> None:
    # The interpreter's last collection skips frozen objects, so a stopped daemon exits
    # without scanning its whole heap; an in-process caller of main() must keep its GC.
    import subprocess

    probe = (
        "import atexit, gc, sys\n"
        "atexit.register(lambda: print('frozen', gc.get_freeze_count()))\n"
        "from rtdom import cli\n"
        "{call}\n"
    )
    out = {}
    for name, call in (
        ("entry", "cli.entry(['config', 'show'])"),
        ("main", "sys.exit(cli.main(['config', 'show']))"),
    ):
        done = subprocess.run(
            [sys.executable, "-c", probe.format(call=call)],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert done.returncode == 0, done.stderr
        out[name] = int(done.stdout.rsplit("frozen", 1)[1])
    assert out["entry"] > 1000
    assert out["main"] == 0
