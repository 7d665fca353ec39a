"""Shared-memory seqlock channel: values, lifetime, errors, and torn-read freedom under stress."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from rtdom.transport.base import ChannelError, ChannelNotFoundError
from rtdom.transport.shm_channel import (
    BUSY,
    NEVER_WRITTEN,
    ShmChannelReader,
    ShmChannelWriter,
    _segment_exists,
)


def _name(tag: str) -> str:
    """A channel name unique to this test process (tests may run in parallel processes)."""
    return f"rtdom_test_{os.getpid()}_{tag}"


def test_reader_gets_the_last_value_and_stamp() -> None:
    with ShmChannelWriter(_name("basic"), 14) as w, ShmChannelReader(_name("basic"), 14) as r:
        out = np.full(14, -1.0)
        assert r.read(out) == NEVER_WRITTEN and np.all(out == -1.0)  # untouched
        assert w.write(np.arange(14.0), 1_000) == 2
        assert w.write(np.arange(14.0) * 2, 2_000) == 4
        assert r.read(out) == 4
        assert out.tolist() == (np.arange(14.0) * 2).tolist()
        assert r.stamp_ns == 2_000 and r.seq == 4
        assert r.read(out) == 4  # same seq: nothing new
        assert r.peek_seq() == w.seq == 4


def test_many_readers_see_the_same_value() -> None:
    with ShmChannelWriter(_name("many"), 3) as w:
        readers = [ShmChannelReader(_name("many"), 3) for _ in range(3)]
        w.write(np.array([1.0, 2.0, 3.0]), 5)
        outs = [np.zeros(3) for _ in readers]
        assert [r.read(o) for r, o in zip(readers, outs, strict=True)] == [2, 2, 2]
        assert all(o.tolist() == [1.0, 2.0, 3.0] for o in outs)
        for r in readers:
            r.close()


def test_float32_and_int_inputs_are_stored_as_float64() -> None:
    with ShmChannelWriter(_name("cast"), 2) as w, ShmChannelReader(_name("cast"), 2) as r:
        w.write(np.array([0.5, 1.5], np.float32), 1)
        out = np.zeros(2)
        r.read(out)
        assert out.tolist() == [0.5, 1.5]


def test_bad_writes_are_refused_before_touching_the_channel() -> None:
    with ShmChannelWriter(_name("badw"), 3) as w, ShmChannelReader(_name("badw"), 3) as r:
        w.write(np.ones(3), 1)
        with pytest.raises(ValueError, match=r"values: must have shape \(3,\)"):
            w.write(np.ones(4), 2)
        with pytest.raises(ValueError, match=r"values: must be real"):
            w.write(np.ones(3, complex), 2)
        with pytest.raises(ValueError, match=r"stamp_ns"):
            w.write(np.ones(3), -1)
        assert w.seq == 2 and r.peek_seq() == 2  # still even: readers are not stuck
        out = np.zeros(3)
        assert r.read(out) == 2 and out.tolist() == [1.0, 1.0, 1.0]
        with pytest.raises(ValueError, match=r"out: must be a float64 array of shape \(3,\)"):
            r.read(np.zeros(3, np.float32))


def test_missing_channel_is_a_clear_error() -> None:
    with pytest.raises(ChannelNotFoundError, match=r"does not exist \(has its writer started\?\)"):
        ShmChannelReader(_name("absent"), 3)
    assert issubclass(ChannelNotFoundError, FileNotFoundError)


def test_reader_can_wait_for_the_writer() -> None:
    name = _name("late")
    created = threading.Event()

    def create_later() -> None:
        time.sleep(0.1)
        w = ShmChannelWriter(name, 2)
        w.write(np.array([4.0, 5.0]), 9)
        created.set()
        time.sleep(0.3)
        w.close()

    t = threading.Thread(target=create_later)
    t.start()
    try:
        r = ShmChannelReader(name, 2, timeout_s=5.0)
        assert created.wait(5.0)
        out = np.zeros(2)
        assert r.read(out) == 2 and out.tolist() == [4.0, 5.0]
        r.close()
    finally:
        t.join()


def test_size_mismatch_and_name_clash_are_refused() -> None:
    name = _name("clash")
    with ShmChannelWriter(name, 7):
        with pytest.raises(ChannelError, match=r"carries 7 values, reader expects 14"):
            ShmChannelReader(name, 14)
        with pytest.raises(ChannelError, match=r"already exists"):
            ShmChannelWriter(name, 7)


def test_replace_takes_over_a_stale_segment() -> None:
    name = _name("stale")
    crashed = ShmChannelWriter(name, 2)
    crashed.write(np.array([1.0, 1.0]), 1)
    old_reader = ShmChannelReader(name, 2)
    with ShmChannelWriter(name, 2, replace=True) as fresh:
        fresh.write(np.array([2.0, 2.0]), 2)
        fresh.write(np.array([3.0, 3.0]), 3)
        out = np.zeros(2)
        new_reader = ShmChannelReader(name, 2)
        assert new_reader.read(out) == 4 and out.tolist() == [3.0, 3.0]
        assert old_reader.read(out) == 2 and out.tolist() == [1.0, 1.0]  # still the old segment
        new_reader.close()
        crashed.close(unlink=False)  # its segment was already unlinked by the replacement
    old_reader.close()


def test_writer_close_unlinks_and_reader_close_does_not() -> None:
    name = _name("life")
    w = ShmChannelWriter(name, 2)
    r = ShmChannelReader(name, 2)
    r.close()
    r.close()  # idempotent
    assert _segment_exists(name)
    w.close()
    assert not _segment_exists(name)
    with pytest.raises(ChannelNotFoundError):
        ShmChannelReader(name, 2)
    with pytest.raises(ChannelError, match="closed"):
        w.write(np.zeros(2), 0)


def test_a_reader_process_exiting_does_not_unlink_the_channel() -> None:
    # multiprocessing's resource tracker unlinks segments attached with SharedMemory(name)
    # when the attaching process exits (Python < 3.13); the reader must not go that way.
    name = _name("exit")
    with ShmChannelWriter(name, 2) as w:
        w.write(np.array([6.0, 7.0]), 1)
        script = textwrap.dedent(
            f"""
            import numpy as np
            from rtdom.transport.shm_channel import ShmChannelReader
            r = ShmChannelReader({name!r}, 2)
            out = np.zeros(2)
            assert r.read(out) == 2 and out.tolist() == [6.0, 7.0]
            """
        )
        subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
        assert _segment_exists(name)
        r = ShmChannelReader(name, 2)
        r.close()


def test_writer_stuck_mid_write_gives_busy() -> None:
    with ShmChannelWriter(_name("busy"), 2) as w, ShmChannelReader(_name("busy"), 2) as r:
        w.write(np.zeros(2), 1)
        w._header[8] = 3  # seq odd forever: as if the writer died inside write()
        assert r.read(np.zeros(2), max_spins=100) == BUSY
        assert r.retries == 100


def test_no_torn_reads_under_a_writer_process() -> None:
    """A writer process floods the channel with vectors whose elements all equal the write
    counter (also the stamp); every read the seqlock accepts must be one such vector."""
    name = _name("stress")
    n_values, n_writes = 2048, 40_000  # 16 KB copies: a torn window of microseconds
    script = textwrap.dedent(
        f"""
        import sys
        import time
        import numpy as np
        from rtdom.transport.shm_channel import ShmChannelWriter
        w = ShmChannelWriter({name!r}, {n_values})
        v = np.zeros({n_values})
        print("ready", flush=True)
        sys.stdin.readline()
        for k in range(1, {n_writes} + 1):
            v.fill(k)
            w.write(v, k)
            if k % 32 == 0:
                time.sleep(0)  # let the reader in now and then, as a 250 Hz writer would
        print("done", flush=True)
        sys.stdin.readline()
        w.close()
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdin is not None and proc.stdout is not None
    try:
        assert proc.stdout.readline().strip() == "ready"
        reader = ShmChannelReader(name, n_values)
        out = np.zeros(n_values)
        proc.stdin.write("go\n")
        proc.stdin.flush()
        accepted, torn, last_seen, distinct = 0, 0, 0, 0
        while True:
            finished = proc.poll() is not None or last_seen == n_writes
            seq = reader.read(out)
            if seq > 0:
                k = reader.stamp_ns
                if not (out[0] == k and out[-1] == k and np.all(out == k)):
                    torn += 1
                assert seq == 2 * k  # the seq and stamp belong to the same write
                assert k >= last_seen  # never goes back in time
                distinct += k != last_seen
                last_seen = k
                accepted += 1
            if finished:
                break
        assert proc.stdout.readline().strip() == "done"
        proc.stdin.write("exit\n")
        proc.stdin.flush()
        assert proc.wait(30) == 0
        reader.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert torn == 0
    assert last_seen == n_writes
    assert accepted > 100 and distinct > 20
    assert reader.retries > 0  # the reader really overlapped writes (and rejected those copies)
