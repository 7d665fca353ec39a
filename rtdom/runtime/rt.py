"""Real-time discipline for the loop thread: GC control, SCHED_FIFO, CPU affinity, mlockall,
BLAS threads.

:func:`apply_realtime` is called once, on the loop thread, after every long-lived object
and buffer has been allocated (after ``configure()``), and before the first tick. Each
option the OS refuses produces one clear log line and the daemon carries on with normal
scheduling; nothing here raises for a refusal. On Linux ``sched_setscheduler`` and
``sched_setaffinity`` with pid 0 act on the *calling thread*, which is why this must run
on the loop thread itself.

Garbage collection: ``gc.freeze()`` moves every object alive at start into a permanent
generation the collector never scans again, and ``gc.disable()`` stops automatic
collections, whose pauses (ms for a large heap) would land at random points of a tick.
Reference counting still frees acyclic garbage at once; cyclic garbage is collected by
:func:`collect_in_slack`, which the loop calls after its work when the slack allows.

BLAS threads (``blas_threads``, default 1): numpy's OpenBLAS starts one worker thread per
core and splits a large enough call (FO-GPR's O(M³) refresh, a 300 × 300 Cholesky) across
them; the calling thread then waits for its workers. The workers run at normal priority,
so under SCHED_FIFO the loop waits for threads that the simulator, the renderer or
perception can keep off the CPU: measured on the 2-core machine with the four processes
running (``tools/bench_loop.py --rt-priority 50``), the learn stage took up to 40-230 ms a
few times in 30 s, every tick over 10 ms of compute was that stage, and giving the Zenoh
callback threads SCHED_FIFO as well changed nothing. With one BLAS thread the call runs on
the loop thread at its priority. ``threadpoolctl`` (scikit-learn's dependency) sets the
limit at run time, so it holds however the process was started.

Helper threads: with SCHED_FIFO the threads that share the loop's GIL (the Zenoh callback
threads, the put worker, the recorder's writer) get the priority below the loop's
(:func:`rtdom.transport.threads.set_helper_priority`; each applies it when it next runs),
so the world and perception processes can no longer take the core of a helper that holds
the GIL while the loop thread waits for it (module docstring there, and the measurement in
the README's loop benchmark).

GIL switch interval (``gil_switch_ms``, default 0.1 ms): SCHED_FIFO does not reach the GIL.
When another thread of the process holds it (the recorder's writer encoding a batch, a Zenoh
callback), the loop thread asks for it and waits until the holder gives it up, which Python
forces only after the switch interval (5 ms by default: a whole stage budget). Measured
with the recorder's writer thread (``tools/bench_loop.py --seconds 60 --rt-priority 50
--camera markers``, two pairs back to back): 6 and 5 deadline misses in the measured window
with Python's 5 ms, every miss of those runs in the publish stage (where the loop hands its
records to the recorder), against 0 and 2 with 0.5 ms; then 0.5 ms against 0.1 ms (60 s
each): 4 misses and ``tick_jitter`` p99 0.37 ms, against 0 misses and p99 0.012 ms (the
loop thread waking at its slot waits for the GIL too).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass

from rtdom.runtime.config import RealtimeConfig
from rtdom.transport.threads import set_helper_priority

__all__ = ["RealtimeState", "apply_realtime", "collect_in_slack", "freeze_for_exit", "restore_gc"]

_log = logging.getLogger(__name__)

# mlockall(2) flags; the values differ only on alpha, powerpc and sparc.
if platform.machine().lower().startswith(("ppc", "powerpc", "sparc", "alpha")):
    MCL_CURRENT, MCL_FUTURE = 0x2000, 0x4000
else:
    MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RealtimeState:
    """What :func:`apply_realtime` achieved (for the state message and the startup log)."""

    sched_fifo_priority: int = 0  #: 0 when not running under SCHED_FIFO
    cpu_affinity: tuple[int, ...] = ()  #: () when not pinned
    memory_locked: bool = False
    gc_frozen: bool = False
    blas_threads: int = 0  #: 0 when the BLAS pools keep their default size
    gil_switch_ms: float = 0.0  #: 0 when Python's default switch interval is kept


def _mlockall(flags: int) -> int:
    """Call libc ``mlockall(flags)``; returns 0 or the errno (indirection for tests)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(ctypes.c_int(flags)) != 0:
        return ctypes.get_errno() or -1
    return 0


#: Replaceable in tests: the libc call behind memory locking.
mlockall: Callable[[int], int] = _mlockall


def _strerror(err: int) -> str:
    return os.strerror(err) if err > 0 else "unknown error"


def _apply_affinity(cpus: tuple[int, ...], state: RealtimeState) -> tuple[str, int]:
    if not cpus:
        return "CPU affinity off (cpu_affinity = [])", logging.INFO
    if not hasattr(os, "sched_setaffinity"):
        return f"CPU affinity {list(cpus)} refused: not supported on this platform", logging.WARNING
    allowed = sorted(os.sched_getaffinity(0))
    outside = sorted(set(cpus) - set(allowed))
    if outside:
        return (
            f"CPU affinity {list(cpus)} refused: CPU(s) {outside} are not available to this "
            f"process (allowed CPUs: {allowed})",
            logging.WARNING,
        )
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        return (
            f"CPU affinity {list(cpus)} refused: {exc.strerror or exc} (allowed CPUs: {allowed})",
            logging.WARNING,
        )
    state.cpu_affinity = tuple(sorted(os.sched_getaffinity(0)))
    return f"CPU affinity set to {list(state.cpu_affinity)}", logging.INFO


def _apply_mlock(enabled: bool, state: RealtimeState) -> tuple[str, int]:
    if not enabled:
        return "memory locking off (mlock = false)", logging.INFO
    if platform.system() != "Linux":
        return "memory locking (mlockall) refused: only supported on Linux", logging.WARNING
    try:
        err = mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:  # libc not loadable or without mlockall
        return f"memory locking (mlockall) refused: {exc}", logging.WARNING
    if err != 0:
        return (
            f"memory locking (mlockall) refused: {_strerror(err)} (raise RLIMIT_MEMLOCK: "
            "`ulimit -l unlimited`, LimitMEMLOCK=infinity in the systemd unit, or a memlock "
            "line in /etc/security/limits.conf; or grant CAP_IPC_LOCK)",
            logging.WARNING,
        )
    state.memory_locked = True
    return "memory locked (mlockall MCL_CURRENT|MCL_FUTURE)", logging.INFO


def _apply_fifo(priority: int, state: RealtimeState) -> tuple[str, int]:
    if priority == 0:
        return "SCHED_FIFO off (sched_fifo_priority = 0)", logging.INFO
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return (
            f"SCHED_FIFO priority {priority} refused: not supported on this platform",
            logging.WARNING,
        )
    lo = os.sched_get_priority_min(os.SCHED_FIFO)
    hi = os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        return (
            f"SCHED_FIFO priority {priority} refused: outside the system's range {lo}-{hi}",
            logging.WARNING,
        )
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return (
            f"SCHED_FIFO priority {priority} refused: {exc.strerror or exc} (run as root or "
            "grant CAP_SYS_NICE / rtprio in limits.conf, or LimitRTPRIO= in the systemd unit)",
            logging.WARNING,
        )
    state.sched_fifo_priority = priority
    helpers = max(priority - 1, lo)
    set_helper_priority(helpers)
    return (
        f"SCHED_FIFO priority {priority} set (helper threads: {helpers} as each next runs)",
        logging.INFO,
    )


def _apply_blas_threads(n: int, state: RealtimeState) -> tuple[str, int]:
    if n == 0:
        return "BLAS threads: library default (blas_threads = 0)", logging.INFO
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return f"BLAS threads: {n} refused: threadpoolctl is not installed", logging.WARNING
    threadpool_limits(limits=n)
    state.blas_threads = n
    return f"BLAS threads limited to {n}", logging.INFO


def _apply_gil_switch(ms: float, state: RealtimeState) -> tuple[str, int]:
    if ms == 0:
        return "GIL switch interval: Python's default (gil_switch_ms = 0)", logging.INFO
    sys.setswitchinterval(ms * 1e-3)
    state.gil_switch_ms = ms
    return f"GIL switch interval set to {ms:g} ms", logging.INFO


def _apply_gc(enabled: bool, state: RealtimeState) -> tuple[str, int]:
    if not enabled:
        return "garbage collector left automatic (gc_freeze = false)", logging.INFO
    # Collect first so the frozen generation holds live objects only, not garbage.
    gc.collect()
    gc.freeze()
    gc.disable()
    state.gc_frozen = True
    return (
        f"garbage collector frozen ({gc.get_freeze_count()} objects) and disabled; "
        "collections run only in the slack",
        logging.INFO,
    )


def apply_realtime(
    cfg: RealtimeConfig,
    *,
    logger: logging.Logger | None = None,
    state: RealtimeState | None = None,
) -> list[str]:
    """Apply the real-time options of ``cfg`` to the calling (loop) thread; never raises.

    Order: CPU affinity first (so later allocations are local to the pinned CPU), then
    memory locking, then SCHED_FIFO, the BLAS thread limit, the GIL switch interval, and last
    the GC freeze (everything allocated by then is frozen). Returns the log lines, each also logged (refusals at WARNING). Pass a
    :class:`RealtimeState` to learn what was achieved.
    """
    log = logger or _log
    st = state if state is not None else RealtimeState()
    lines: list[str] = []
    for line, level in (
        _apply_affinity(tuple(cfg.cpu_affinity), st),
        _apply_mlock(cfg.mlock, st),
        _apply_fifo(cfg.sched_fifo_priority, st),
        _apply_blas_threads(cfg.blas_threads, st),
        _apply_gil_switch(cfg.gil_switch_ms, st),
        _apply_gc(cfg.gc_freeze, st),
    ):
        log.log(level, "%s", line)
        lines.append(line)
    return lines


def collect_in_slack(slack_ns: int, needed_ns: int = 1_000_000) -> bool:
    """Run a young-generation GC pass if the tick's slack allows it (loop thread, per tick).

    Collects generation 0, or generation 1 once its count reached its threshold (objects
    that survive gen 0 are promoted to gen 1, which no automatic pass scans while the GC is
    disabled). Does nothing when no allocations are pending or ``slack_ns < needed_ns``.
    Returns True when a collection ran. Args in [ns].
    """
    if slack_ns < needed_ns:
        return False
    count0, count1, _ = gc.get_count()
    if count0 == 0 and count1 == 0:
        return False
    generation = 1 if count1 >= gc.get_threshold()[1] else 0
    gc.collect(generation)
    return True


def restore_gc() -> None:
    """Undo the GC part of :func:`apply_realtime` (shutdown, tests): unfreeze and enable."""
    gc.unfreeze()
    gc.enable()


def freeze_for_exit() -> None:
    """Keep every live object out of the interpreter's last collection (process exit only).

    At exit CPython runs one full collection over every tracked object. After
    :func:`restore_gc` unfroze the start-up heap (numpy, scikit-learn, pinocchio, Zenoh:
    hundreds of thousands of objects) that pass scanned it all, which delayed a stopped
    daemon's exit: measured on the 2-core machine, loaded (load average 6.6), from the
    daemon's "stopped after" line to its exit (``rtdom run --seconds 4``, four alternated
    pairs): 0.43, 0.44, 0.45, 0.37 s through :func:`rtdom.cli.main`
    alone, 0.14, 0.16, 0.17, 0.09 s through :func:`rtdom.cli.entry`; ~1.6 s was seen in the
    forest demo on a busy machine, against the supervisor's 3 s stop grace and systemd's
    ``TimeoutStopSec=3s``. Frozen objects are still freed by reference counting; only
    unreachable cycles, which the exiting process gives back to the OS anyway, are left.
    Called by :func:`rtdom.cli.entry` after the command returned; never in a process that
    goes on (a test calling :func:`rtdom.cli.main` in process), where frozen objects would
    never be collected.
    """
    gc.freeze()
