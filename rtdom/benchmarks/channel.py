"""Transport latency between processes: the shm seqlock channel and Zenoh on loopback.

Metrics (all across two processes on this host, stamps from CLOCK_MONOTONIC, which all
processes share):

- ``shm_write_to_read`` [us]: writer stamps and writes a 14-value channel (2 arms × 7 joints)
  every ~1 ms; the reader spins on the sequence number and reports now − stamp after its copy.
- ``zenoh_put_to_callback`` [ms]: a ~3 KB msgpack FeatureMsg (encoded beforehand) put by one
  process, arrival in the other process's subscriber callback; one put per ~1 ms.
- ``zenoh_query_roundtrip`` [ms]: ``request()`` of a GoalRequest answered by a RequestServer
  whose owner thread polls (the path of ``rtdom goal``, querier declaration included).
- ``zenoh_frame_shm_put_to_callback`` / ``zenoh_frame_tcp_put_to_callback`` [ms]: a
  640×480 RGB-D frame (encode included) through :class:`FramePublisher` with Zenoh shared
  memory, and with shared memory off in both sessions (bytes over loopback TCP); their p50
  ratio is ``frame_tcp_over_shm_p50``.
- ``feature_encode`` / ``feature_decode`` [us]: msgpack cost of that FeatureMsg in-process.

``--iterations N`` sets the number of shm writes, puts and queries (frames: N/10, at most
200); ``--smoke`` runs a tiny size for CI.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.stats import Report
from rtdom.transport import keys
from rtdom.transport.auth import DeploymentUsers, Role, SessionAuth
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import FeatureMsg, GoalReply, GoalRequest, RgbdFrameMsg
from rtdom.transport.session import (
    FramePublisher,
    MsgPublisher,
    RequestServer,
    free_tcp_port,
    open_session,
    request,
)
from rtdom.transport.shm_channel import ShmChannelReader, ShmChannelWriter
from rtdom.transport.testing import loopback_auth, wait_until
from rtdom.vocabulary import GoalMode

SMOKE_ITERATIONS = 20
#: Values in the benchmark channel: 2 arms × 7 joints, as for joint targets.
SHM_VALUES = 14
#: Values in the benchmark feature: 350 float64 → about 3 KB of msgpack.
FEATURE_VALUES = 350
PUT_PERIOD_S = 0.001
FRAME_PERIOD_S = 0.01
FRAME_SIZE_PX = (480, 640)
#: A child process must be up within this long [s] (imports zenoh and numpy).
STARTUP_TIMEOUT_S = 60.0


def _wait(ready: Any, proc: Any, what: str) -> None:
    """Wait for a child's ready signal (Event or Connection), failing fast if it died."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not (ready.poll(0.05) if hasattr(ready, "poll") else ready.wait(0.05)):
        if not proc.is_alive():
            raise RuntimeError(f"{what} process exited with code {proc.exitcode}")
        if time.monotonic() >= deadline:
            raise RuntimeError(f"{what} process did not start within {STARTUP_TIMEOUT_S} s")


def _shm_writer(name: str, iterations: int, ready: Any, go: Any, done: Any) -> None:
    """Child process: create the channel, then write one stamped value per ~1 ms."""
    with ShmChannelWriter(name, SHM_VALUES) as writer:
        values = np.zeros(SHM_VALUES)
        ready.set()
        go.wait(STARTUP_TIMEOUT_S)
        for k in range(1, iterations + 1):
            time.sleep(PUT_PERIOD_S)
            values.fill(k)
            writer.write(values, time.monotonic_ns())
        done.wait(STARTUP_TIMEOUT_S)  # keep the segment until the reader is finished


def bench_shm(iterations: int) -> np.ndarray:
    """Write-to-read latencies [us] of the shm channel across two processes.

    The reader polls the sequence number and yields the CPU between polls (as a polling
    servo thread would): on a loaded 2-core machine a reader that spins without yielding
    starves the writer's wake-ups and measures the scheduler instead of the channel.
    """
    ctx = mp.get_context("spawn")  # no fork: the parent may hold Zenoh runtime threads
    name = f"rtdom_bench_{os.getpid()}"
    ready, go, done = ctx.Event(), ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_shm_writer, args=(name, iterations, ready, go, done), daemon=True)
    proc.start()
    try:
        _wait(ready, proc, "shm writer")
        reader = ShmChannelReader(name, SHM_VALUES)
        out = np.zeros(SHM_VALUES)
        latencies = np.zeros(iterations)
        count, last = 0, 0
        go.set()
        deadline = time.monotonic() + 10.0 + iterations * PUT_PERIOD_S * 10
        while count < iterations and time.monotonic() < deadline:
            seq = reader.peek_seq()
            if seq == last or seq & 1:
                os.sched_yield()
                continue
            seq = reader.read(out)
            now = time.monotonic_ns()
            if seq > last:
                latencies[count] = (now - reader.stamp_ns) / 1e3
                count += 1
                last = seq
        reader.close()
        return latencies[:count]
    finally:
        done.set()
        proc.join(10)
        if proc.is_alive():
            proc.kill()


def _feature_msg() -> FeatureMsg:
    values = np.linspace(0.0, 1.0, FEATURE_VALUES)
    return FeatureMsg("bench", values, True, "", 0, time.monotonic_ns())


def _frame_msg() -> RgbdFrameMsg:
    rng = np.random.default_rng(0)
    h, w = FRAME_SIZE_PX
    return RgbdFrameMsg(
        seq=0,
        stamp_ns=0,
        rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        depth_m=rng.uniform(0.3, 2.0, size=(h, w)).astype(np.float32),
        intrinsics=(600.0, 600.0, w / 2, h / 2),
        T_world_camera=np.eye(4),
    )


def _zenoh_peer(
    port: int, users_path: str, n_puts: int, n_frames: int, shared_memory: bool, conn: Connection
) -> None:
    """Child process: subscriber callbacks that only stamp arrivals, and a goal server."""
    cfg = ZenohConfig.connecting_to(port).replace(shared_memory=shared_memory)
    session = open_session(cfg, SessionAuth(Role.CLIENT, DeploymentUsers.load(users_path)))
    puts = np.zeros(n_puts, dtype=np.int64)
    frames = np.zeros(n_frames, dtype=np.int64)

    def on_put(sample: Any) -> None:
        now = time.monotonic_ns()
        puts[int.from_bytes(sample.attachment.to_bytes(), "little")] = now

    def on_frame(sample: Any) -> None:
        now = time.monotonic_ns()
        frames[int.from_bytes(sample.attachment.to_bytes(), "little")] = now

    subs = [
        session.declare_subscriber(keys.features("bench"), on_put),
        session.declare_subscriber(keys.camera_rgbd(), on_frame),
    ]
    server = RequestServer(session, keys.goal(), GoalRequest, GoalReply)
    stop = threading.Event()

    def owner() -> None:
        while not stop.is_set():
            server.poll(lambda req: GoalReply(True, "", 1), timeout_s=0.05)

    thread = threading.Thread(target=owner, daemon=True)
    thread.start()
    conn.send("ready")
    conn.recv()  # "done"
    conn.send((puts, frames))
    stop.set()
    thread.join(5)
    server.close()
    for sub in subs:
        sub.undeclare()
    session.close()


def bench_zenoh(n_puts: int, n_frames: int, *, shared_memory: bool = True) -> dict[str, np.ndarray]:
    """Latencies across processes [ms]: put→callback, query round trip, frame put→callback.

    ``shared_memory=False`` disables Zenoh shared memory in both sessions, so frames travel as
    bytes over loopback TCP (with it on, Zenoh's transport optimisation also moves plain puts
    larger than 3 KB through its own pool, so only this shows the TCP cost).
    """
    ctx = mp.get_context("spawn")
    port = free_tcp_port()
    auth = loopback_auth()  # both ends are users of one throwaway deployment, as in rtdom
    hub = open_session(ZenohConfig.listening_on(port).replace(shared_memory=shared_memory), auth)
    parent_conn, child_conn = ctx.Pipe()
    proc = ctx.Process(
        target=_zenoh_peer,
        args=(port, str(auth.users.path), n_puts, n_frames, shared_memory, child_conn),
        daemon=True,
    )
    proc.start()
    try:
        _wait(parent_conn, proc, "zenoh peer")
        parent_conn.recv()
        feature_pub = MsgPublisher(hub, keys.features("bench"))
        frame_pub = FramePublisher(hub, keys.camera_rgbd(), use_shm=shared_memory)
        if not wait_until(lambda: feature_pub.matching and frame_pub.matching, 10.0):
            raise RuntimeError("zenoh peer process did not connect")

        msg = _feature_msg()
        sent = np.zeros(n_puts, dtype=np.int64)
        for i in range(n_puts):
            time.sleep(PUT_PERIOD_S)
            sent[i] = time.monotonic_ns()
            feature_pub.put(msg, attachment=i.to_bytes(4, "little"))

        goal = GoalRequest(GoalMode.SINGLE, msg.values[None, :6].copy(), 0.01, 0.0, "bench")
        roundtrip_ms = np.zeros(n_puts)
        for i in range(n_puts):
            t0 = time.perf_counter()
            request(hub, keys.goal(), goal, timeout_s=2.0)
            roundtrip_ms[i] = (time.perf_counter() - t0) * 1e3

        frame = _frame_msg()
        frame_sent = np.zeros(n_frames, dtype=np.int64)
        for i in range(n_frames):
            time.sleep(FRAME_PERIOD_S)
            frame_sent[i] = time.monotonic_ns()
            frame_pub.put(frame, attachment=i.to_bytes(4, "little"))
        time.sleep(0.2)  # let the last samples land
        parent_conn.send("done")
        if not parent_conn.poll(30.0):
            raise RuntimeError("zenoh peer process did not report")
        arrived, frames_arrived = parent_conn.recv()
        return {
            "put": _latencies_ms(sent, arrived),
            "query": roundtrip_ms,
            "frame": _latencies_ms(frame_sent, frames_arrived),
            "shm_puts": np.array([frame_pub.shm_puts]),
            "payload_bytes": np.array([len(msg.encode())]),
        }
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
        hub.close()


def _latencies_ms(sent_ns: np.ndarray, arrived_ns: np.ndarray) -> np.ndarray:
    got = arrived_ns > 0  # 0: lost (congestion control drops rather than blocks)
    return (arrived_ns[got] - sent_ns[got]) / 1e6


def bench_codec(iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Encode / decode times [us] of the ~3 KB FeatureMsg, in this process."""
    msg = _feature_msg()
    data = msg.encode()
    enc, dec = np.zeros(iterations), np.zeros(iterations)
    for i in range(iterations):
        t0 = time.perf_counter_ns()
        msg.encode()
        t1 = time.perf_counter_ns()
        FeatureMsg.decode(data)
        t2 = time.perf_counter_ns()
        enc[i], dec[i] = (t1 - t0) / 1e3, (t2 - t1) / 1e3
    return enc, dec


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0] if __doc__ else "transport latency")
    p.add_argument("--iterations", type=int, default=2000, help="shm writes, puts and queries")
    p.add_argument(
        "--smoke", action="store_true", help=f"tiny CI run ({SMOKE_ITERATIONS} iterations)"
    )
    args = p.parse_args(argv)
    n = SMOKE_ITERATIONS if args.smoke else args.iterations
    if n < 1:
        p.error("--iterations must be >= 1")
    n_frames = max(2, min(n // 10, 200))
    report = Report(
        "channel: transport latency between processes",
        {"iterations": n, "frames": n_frames, "shm_values": SHM_VALUES, "frame": "640x480"},
    )
    report.latency("shm_write_to_read", bench_shm(n), "us")
    z = bench_zenoh(n, n_frames)
    tcp = bench_zenoh(0, n_frames, shared_memory=False)
    report.latency("zenoh_put_to_callback", z["put"], "ms")
    report.latency("zenoh_query_roundtrip", z["query"], "ms")
    report.latency("zenoh_frame_shm_put_to_callback", z["frame"], "ms")
    report.latency("zenoh_frame_tcp_put_to_callback", tcp["frame"], "ms")
    if z["frame"].size and tcp["frame"].size:
        ratio = float(np.median(tcp["frame"]) / np.median(z["frame"]))
        report.value("frame_tcp_over_shm_p50", round(ratio, 3), "x")
    report.value("zenoh_puts_lost", int(n - z["put"].size), "count")
    report.value("frames_via_shm", int(z["shm_puts"][0]), "count")
    report.value("feature_payload", int(z["payload_bytes"][0]), "B")
    enc, dec = bench_codec(n)
    report.latency("feature_encode", enc, "us")
    report.latency("feature_decode", dec, "us")
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
