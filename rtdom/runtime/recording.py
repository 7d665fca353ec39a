"""A run's recording: one MCAP file per daemon run, written by a thread of its own.

A run folder holds ``recording.mcap`` (MCAP, zstd-compressed chunks): the per-tick row
(``/rtdom/{robot}/tick``, :data:`~rtdom.runtime.record_json.TICK_DTYPE`), the state at the
loop rate, feature messages, goals and commands with their replies, and events, each as JSON
with a JSON Schema (:mod:`rtdom.runtime.record_json`), so Foxglove opens it without a plugin.
The run's description (rate, controller, robot, start time) is the MCAP metadata record
``rtdom.run``, written first.

Threading: the loop thread hands records over and never waits. A tick row is a slot of a
preallocated ring (:meth:`RunRecorder.row` then :meth:`RunRecorder.commit`); a message is a
reference to the message object the daemon built or received anyway (:meth:`RunRecorder.put`).
The writer thread wakes every ``flush_s``, turns what was handed over into JSON and MCAP
records and flushes the file, but only in the loop's slack: the loop marks its tick's work
(:meth:`RunRecorder.busy` at the tick's start, :meth:`RunRecorder.idle` when its work is
done) and the writer waits before each record while the loop is busy. The mark is a plain
flag and the writer's wake-up a :class:`~rtdom.transport.wakeup.Wakeup`, not a
``threading.Event``: an Event's lock would be shared with the writer, a normal-priority
thread, and the loop thread would wait in :meth:`~RunRecorder.busy` whenever the writer
held it and the scheduler ran something else on its core (a priority inversion). Why: the writer's
JSON encoding is Python, so it takes the GIL, and with the loop's short switch interval
(``gil_switch_ms``) the two threads would interleave every 0.1 ms through the whole tick.
Measured on the 2-core machine (``tools/bench_loop.py --seconds 40 --rt-priority 50
--camera markers``, alternated, 2026-12-18), before this gate: ``tick_compute`` p99 8.4,
8.1, 9.5 ms with the messages recorded against 4.6, 5.7, 5.7 ms with the tick rows only,
every stage slower alike; then, messages recorded, with the gate against without it (three
pairs, the machine slower that hour): p99 9.5, 6.7, 6.3 ms against 10.0, 9.5, 6.5 ms, and
3, 0, 0 deadline misses against 6, 14, 2. Records wait at most ``gate_timeout_s`` for the loop (a loop that
never idles cannot stop the recording). Both rings are bounded (``queue_len``); when one is full the
record is dropped and counted (:attr:`RunRecorder.dropped`), the loop never blocks. One
producer (the loop thread) and one consumer (the writer): each index is written by one
thread only, so the hand-off needs no lock.

Offline writers (``rtdom record``, the evaluation suite's episode traces) use the same class
with ``block_when_full=True``: a lockstep loop runs faster than real time and must not lose
a record, so a full ring wakes the writer and waits for room instead of dropping. They may
also add topics of their own (``extra_topics``: a frozen message dataclass each, its JSON
Schema from its type hints, :func:`~rtdom.runtime.record_json.dataclass_schema`) and name
the file (``file_name``).

A killed daemon (SIGKILL, power loss) leaves a file without its summary and footer; every
chunk written before the kill reads back (:func:`read_messages` stops at the truncation),
so at most the open chunk (``chunk_kb`` of JSON, about a second at 30 Hz) is lost.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from rtdom.runtime.record_json import (
    STAGE_NAMES,
    TICK_DTYPE,
    dataclass_schema,
    encode,
    schema_of_topic,
    tick_dict,
    tick_row,
    topic_dict,
    topics,
)
from rtdom.transport.threads import adopt_helper_priority, name_this_thread
from rtdom.transport.wakeup import Wakeup

log = logging.getLogger("rtdom.recording")

RECORDING_FILE = "recording.mcap"
META_NAME = "rtdom.run"
#: Records each ring holds (about 34 s of ticks at 30 Hz).
QUEUE_LEN = 1024


class RunRecorder:
    """Records a run to ``<run_dir>/recording.mcap`` (module docstring).

    Args:
        run_dir: the run folder (created).
        meta: the run's description (JSON-able), stored as the ``rtdom.run`` metadata;
            ``robot`` and ``feature`` name the topics.
        queue_len: records each ring holds before it drops.
        chunk_kb: uncompressed size of an MCAP chunk [kB]; a killed run loses at most one.
        flush_s: how often the writer thread drains the rings and flushes the file [s].
        file_name: the file in ``run_dir`` (offline writers name their own).
        block_when_full: a full ring waits for the writer instead of dropping (offline
            writers only: the daemon's loop must never wait).
        extra_topics: more topics, ``{kind: (topic, message dataclass)}``, for :meth:`put`.
        message_topics: register the daemon's message topics (state, features, goals,
            commands, events); False: the tick rows and ``extra_topics`` only (lockstep).
        epoch_offset_ns: added to the stamps of rows and messages to make MCAP log times
            (wall clock [ns]); default: wall clock minus monotonic clock now. A lockstep
            writer passes ``time.time_ns() - SIM_T0_NS`` (sim time 0 = when it started).
    """

    def __init__(
        self,
        run_dir: Path | str,
        meta: dict[str, Any],
        *,
        queue_len: int = QUEUE_LEN,
        chunk_kb: int = 64,
        flush_s: float = 0.1,
        file_name: str = RECORDING_FILE,
        block_when_full: bool = False,
        extra_topics: Mapping[str, tuple[str, type]] | None = None,
        message_topics: bool = True,
        epoch_offset_ns: int | None = None,
    ) -> None:
        if queue_len < 1 or chunk_kb < 1 or not flush_s > 0:
            raise ValueError(
                f"RunRecorder: queue_len, chunk_kb, flush_s must be > 0 (got {queue_len}, "
                f"{chunk_kb}, {flush_s})"
            )
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / file_name
        self.topics = topics(str(meta.get("robot", "yumi")), str(meta.get("feature", "points")))
        if not message_topics:
            self.topics = {"tick": self.topics["tick"]}
        schemas = {kind: schema_of_topic(kind) for kind in self.topics}
        for kind, (topic, cls) in (extra_topics or {}).items():
            if kind in self.topics:
                raise ValueError(f"extra_topics: {kind!r} is already a topic of the run")
            self.topics[kind] = topic
            schemas[kind] = (f"rtdom.{cls.__name__}", dataclass_schema(cls))
        self._block = block_when_full
        header = {
            "format": "rtdom-recording",
            "version": 1,
            "stages": STAGE_NAMES,
            "started_unix_s": time.time(),  # wall clock for humans only, never for control
            **meta,
        }
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(
            self._file, chunk_size=chunk_kb * 1024, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="", library="rtdom")
        self._writer.add_metadata(META_NAME, {"json": json.dumps(header)})
        self._channels: dict[str, int] = {}
        for kind, topic in self.topics.items():
            name, schema = schemas[kind]
            sid = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode("utf-8")
            )
            self._channels[kind] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        self._file.flush()
        self.capacity = queue_len
        # Tick rows: slot i % capacity; the loop advances _row_head, the writer _row_tail.
        self._rows = np.zeros(queue_len, dtype=TICK_DTYPE)
        self._scratch = np.zeros(1, dtype=TICK_DTYPE)  # filled and dropped when full
        self._row_head = 0
        self._row_tail = 0
        self._row_full = False
        # Messages: (topic kind, log time [ns], message) by slot, the same discipline.
        self._msgs: list[tuple[str, int, Any] | None] = [None] * queue_len
        self._msg_head = 0
        self._msg_tail = 0
        #: Records dropped because a ring was full (tick rows and messages).
        self.dropped = 0
        #: Records written to the file; messages that could not be encoded (logged once).
        self.written = 0
        self.encode_errors = 0
        self.rows_written = 0
        self._flush_s = flush_s
        # MCAP log times are wall-clock ns (Foxglove shows dates); rows and messages carry
        # monotonic stamps, shifted by this offset taken once at start-up.
        self._epoch_offset_ns = (
            time.time_ns() - time.monotonic_ns() if epoch_offset_ns is None else epoch_offset_ns
        )
        #: Why the writer stopped (a write failed: disk full, …); "" while it writes.
        self.failed = ""
        self._stop = threading.Event()
        self._wake = threading.Event()  # set: drain now (a blocked offline writer, close)
        # The loop's work mark (module doc): a flag the loop writes, and a wake-up it signals
        # when the work ends; no lock shared with the writer.
        self._in_work = False
        self._slack = Wakeup()
        self.gate_timeout_s = 0.1
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rtdom-recorder", daemon=True)
        self._thread.start()

    # -- loop thread -----------------------------------------------------------------------

    def busy(self) -> None:
        """The loop starts a tick's work: the writer holds off (loop thread; no lock, no
        system call)."""
        self._in_work = True

    def idle(self) -> None:
        """The loop's tick work is done: the writer may run until the next :meth:`busy`."""
        self._in_work = False
        self._slack.signal()

    def _in_slack(self) -> None:
        """Writer thread: wait (bounded) while the loop is in a tick's work. Clear, check,
        wait: an :meth:`idle` between the check and the wait ends the wait at once."""
        if self._in_work:
            self._slack.clear()
            if self._in_work:
                self._slack.wait(self.gate_timeout_s)

    def row(self) -> np.void:
        """The next tick row to fill (a preallocated slot; loop thread). Reset to "nothing
        measured" (-1 durations, NaN errors). With the ring full it is a scratch row that
        :meth:`commit` drops and counts."""
        full = self._row_head - self._row_tail >= self.capacity
        if full and self._block:
            full = not self._wait_for_room(lambda: self._row_head - self._row_tail)
        self._row_full = full
        r = self._scratch[0] if full else self._rows[self._row_head % self.capacity]
        r["stage_ns"][:] = -1
        r["feature_age_ns"] = -1
        r["feature_to_command_ns"] = -1
        r["feature_error"] = np.nan
        r["variance"] = np.nan
        r["miss_mask"] = 0
        r["envelope_flags"] = 0
        r["held"] = 0
        r["hold_reason"] = 0
        r["missed"] = 0
        return r  # type: ignore[no-any-return]

    def commit(self) -> None:
        """Hand the row returned by :meth:`row` to the writer (loop thread; never blocks)."""
        if self._row_full:
            self.dropped += 1
        else:
            self._row_head += 1

    def put(self, kind: str, msg: Any, log_time_ns: int | None = None) -> bool:
        """Hand a message to the writer under the topic ``kind`` (a key of
        :func:`~rtdom.runtime.record_json.topics`; loop thread; never blocks). The message
        must not change afterwards (rtdom's messages are frozen). ``log_time_ns``: when it
        was received or sent, monotonic clock [ns] (default now). False: dropped, counted."""
        if self._msg_head - self._msg_tail >= self.capacity and not (
            self._block and self._wait_for_room(lambda: self._msg_head - self._msg_tail)
        ):
            self.dropped += 1
            return False
        t = time.monotonic_ns() if log_time_ns is None else log_time_ns  # monotonic [ns]
        self._msgs[self._msg_head % self.capacity] = (kind, t, msg)
        self._msg_head += 1
        return True

    def _wait_for_room(self, used: Any) -> bool:
        """Offline writers only: wake the writer and wait until ``used()`` < capacity.
        False if the writer stopped (a write failed, or closed) and there is no room."""
        while used() >= self.capacity:
            if self.failed or self._stop.is_set() or not self._thread.is_alive():
                return False
            self._wake.set()
            time.sleep(0.001)
        return True

    # -- writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        name_this_thread("rtdom-recorder")
        try:
            while True:
                adopt_helper_priority()
                self._wake.wait(self._flush_s)
                self._wake.clear()
                if self._stop.is_set():
                    return
                self._drain()
        except OSError as exc:  # the disk: stop writing, the loop goes on (and drops, counted)
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.failed = f"{self.path}: {exc}"
        log.error("recording stopped: %s; records from now on are dropped", self.failed)

    def _drain(self) -> None:
        w, cap = self._writer, self.capacity
        head = self._row_head
        ch = self._channels["tick"]
        for i in range(self._row_tail, head):
            self._in_slack()
            row = self._rows[i % cap]
            t = int(row["start_ns"]) + self._epoch_offset_ns
            w.add_message(ch, log_time=t, data=encode(tick_dict(row)), publish_time=t, sequence=i)
        self.rows_written += head - self._row_tail
        self._row_tail = head  # the slots are the loop's again
        head = self._msg_head
        for i in range(self._msg_tail, head):
            slot = self._msgs[i % cap]
            self._msgs[i % cap] = None
            if slot is None:
                continue
            kind, t, msg = slot
            t += self._epoch_offset_ns
            self._in_slack()
            try:
                data = encode(topic_dict(msg))
            except (TypeError, ValueError) as exc:  # a bug in a converter: count, log once
                self.encode_errors += 1
                if self.encode_errors == 1:
                    log.error("recording: cannot encode a %s message: %s", kind, exc)
                continue
            w.add_message(self._channels[kind], log_time=t, data=data, publish_time=t)
            self.written += 1
        self._msg_tail = head
        self._file.flush()

    def close(self) -> None:
        """Stop the writer, write what is left, the summary and the footer (once)."""
        if self._closed:
            return
        self._closed = True
        self._in_work = False  # the close drain runs on this thread, in no tick
        self._slack.signal()
        self._stop.set()
        self._wake.set()
        self._thread.join()
        try:
            if not self.failed:
                self._drain()
                self._writer.finish()
        except OSError as exc:
            self._fail(exc)
        self._slack.close()
        try:
            self._file.close()  # flushes: fails again on a full disk, already reported
        except OSError as exc:
            if not self.failed:
                self._fail(exc)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading ---------------------------------------------------------------------------------


def read_messages(path: Path | str) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of an MCAP file in file order, as ``(schema, channel, message)``.

    Tolerates a file cut short (a killed writer): reading stops at the first record that
    is not complete, so every chunk written before the cut is returned.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    chan = channels.get(record.channel_id)
                    if chan is not None:
                        yield schemas.get(chan.schema_id), chan, record
        except (EndOfFile, McapError):
            return


def read_metadata(path: Path | str) -> dict[str, Any]:
    """The run's description (the ``rtdom.run`` metadata record); {} if there is none."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Metadata) and record.name == META_NAME:
                    return json.loads(record.metadata["json"])  # type: ignore[no-any-return]
        except (EndOfFile, McapError):
            pass
    return {}


def read_run(run_dir: Path | str) -> tuple[dict[str, Any], np.ndarray]:
    """A run's description and its tick rows (:data:`TICK_DTYPE`, in tick order).

    Reads ``<run_dir>/recording.mcap`` (or ``run_dir`` itself when it is a file: a recording
    of ``rtdom record``, an episode trace), whole or cut short by a kill
    (:func:`read_messages`). Raises FileNotFoundError, naming the folder, when it holds no
    recording.
    """
    path = Path(run_dir)
    if not path.is_file():
        path = path / RECORDING_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: no {RECORDING_FILE} (is this an rtdom run folder?)")
    header = read_metadata(path)
    dicts = [
        json.loads(m.data)
        for _, ch, m in read_messages(path)
        if ch.topic.endswith("/tick") and ch.message_encoding == "json"
    ]
    rows = np.zeros(len(dicts), dtype=TICK_DTYPE)
    for i, d in enumerate(dicts):
        tick_row(d, rows[i])
    return header, rows


__all__ = [
    "META_NAME",
    "QUEUE_LEN",
    "RECORDING_FILE",
    "STAGE_NAMES",
    "TICK_DTYPE",
    "RunRecorder",
    "read_messages",
    "read_metadata",
    "read_run",
]
