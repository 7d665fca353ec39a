"""SIGTERM / SIGINT as a stop request, the one helper every process uses."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

from rtdom.config import Config
from rtdom.runtime.daemon import run_daemon
from rtdom.runtime.signals import STOP_SIGNALS, stop_signals
from rtdom.transport.session import free_tcp_port


def test_sigterm_and_sigint_set_the_flag_and_the_old_handlers_come_back() -> None:
    before = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    for sig in STOP_SIGNALS:
        stop = threading.Event()
        with stop_signals(stop, "test"):
            os.kill(os.getpid(), sig)
            assert stop.wait(5.0), f"{signal.Signals(sig).name} did not set the stop flag"
        assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before


def test_off_the_main_thread_nothing_is_installed_and_the_daemon_still_runs() -> None:
    # A process function run in a thread (tests, an embedding program) cannot install
    # handlers; the daemon must run and stop on its own flag or time, like the servo and
    # the world, instead of failing in signal.signal.
    cfg = Config()
    cfg = dataclasses.replace(
        cfg,
        robot=f"sig{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
    )
    codes: list[int] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            codes.append(run_daemon(cfg, seconds=0.3))
        except BaseException as exc:
            errors.append(exc)

    before = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    thread = threading.Thread(target=run)
    thread.start()
    thread.join(120.0)
    assert not thread.is_alive()
    assert errors == [] and codes == [0]
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before
