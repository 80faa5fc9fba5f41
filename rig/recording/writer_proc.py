"""The MCAP writer process: ``python -m rig.recording.writer_proc FD``.

Started by :meth:`rig.recording.recorder.Recorder.start`. ``FD`` is its end of a
socket pair, used as a :class:`multiprocessing.connection.Connection` (each message
one pickled object). It receives the set-up, then batches of ``(channel_id, t_ns,
values)`` tuples, and does all the work the recording process must not do on its own
GIL: encoding, MCAP records (:class:`rig.recording.mcapfile.McapFile`), chunk
compression, file writes and fsync. It reports its counters back after every chunk
and at least every ``status_interval_s``.

Messages
    recording process -> writer: ``("setup", RecorderConfig, tuple[ChannelSpec, ...],
    FileContext)`` first; ``("batch", dropped, queue_depth, loop_t0_ns,
    loop_period_ns, [(channel_id, t_ns, values), ...])`` (the loop's phase, 0 0 when
    not aligned); ``("stop", dropped)`` last.
    writer -> recording process: ``("status", state, error, Counters)`` (a snapshot
    of :class:`rig.recording.mcapfile.Counters`).

Each batch carries the control loop's phase (deadline 0 and period on the system-wide
monotonic clock); the writer then encodes and closes chunks only in the gap between two cycles
(:meth:`rig.recording.recorder.Recorder.align_to_loop`). On the 2-vCPU development
machines, work on one CPU while the loop wakes on the other delays the loop
measurably even when the two share nothing (BENCHMARKS.md).

A recording ends when it receives ``stop`` (it finishes the file and reports
``stopped``) or when the recording process goes away (end of file on the socket: it
finishes the file with everything it has received, so a SIGKILL of the daemon alone
loses only the messages still queued in the daemon). After ``stopped`` it waits for the
next recording's set-up on the same socket, so an operator's start while the control
loop runs forks and imports nothing; it exits on end of file (``Recorder.close``, or
the recording process gone). SIGINT and SIGTERM are ignored: a Ctrl-C in the
terminal or systemd's stop reaches the whole process group, and the writer must
outlive its daemon long enough to write the footer. A write error (a full disk) is
reported as ``failed`` with its text and ends the process with status 1.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import time
from multiprocessing.connection import Connection
from typing import Any, Final

from roller_rig.rig.recording.mcapfile import Counters, FileContext, McapFile
from roller_rig.rig.recording.recorder import recv_within, wait_for_gap
from roller_rig.rig.recording.settings import RecorderConfig

_REPORT_S: Final = 0.02
"""Longest time between two counter reports while messages arrive [s]."""


def _report(link: Connection, state: str, error: str, c: Counters) -> None:
    """Send the counters; a vanished recording process is not an error here."""
    with contextlib.suppress(OSError):
        link.send(("status", state, error, c))  # pickled now: a snapshot


def _linger(link: Connection, timeout_s: float = 300.0) -> None:
    """Read and discard until the recording process closes its end (at most
    ``timeout_s`` [s]): closing a Unix socket with unread data in it resets the
    connection, and the peer would lose the report just sent. The recording process
    closes as soon as its shipper thread has read the report, which may take seconds
    when the process's other threads keep the GIL busy; if it dies, its end closes."""
    deadline = time.monotonic() + timeout_s
    with contextlib.suppress(OSError, EOFError):
        with socket.socket(fileno=os.dup(link.fileno())) as sock:
            sock.shutdown(socket.SHUT_WR)
        while (left := deadline - time.monotonic()) > 0:
            if link.poll(left):
                link.recv_bytes()


def serve_all(link: Connection) -> int:
    """Serve recordings one after the other until the recording process closes its end
    (exit status 0) or a recording fails (its status). The first set-up's
    ``writer_nice`` applies to the process from then on."""
    niced = False
    while True:
        try:
            setup = link.recv()
        except EOFError:
            return 0  # no further recording
        if not (isinstance(setup, tuple) and len(setup) == 4 and setup[0] == "setup"):
            sys.stderr.write(
                f"rig.recording.writer_proc: expected a set-up message, got {setup!r:.200}\n"
            )
            return 2
        config = setup[1]
        if not niced and isinstance(config, RecorderConfig) and config.writer_nice:
            with contextlib.suppress(OSError):
                os.nice(config.writer_nice)
        niced = True
        code = serve(link, setup)
        if code:
            return code


def serve(link: Connection, setup: tuple[Any, ...]) -> int:
    """Run one recording from its set-up message to the end; returns the exit status
    (0: the file is finished and ``stopped`` reported)."""
    _, config, specs, context = setup
    assert isinstance(config, RecorderConfig) and isinstance(context, FileContext)
    counters = Counters()
    dropped = depth = 0
    try:
        stream = open(context.path, "wb")  # noqa: SIM115 - closed by McapFile
    except OSError as exc:
        _report(link, "failed", f"cannot create {context.path}: {exc}", counters)
        _linger(link)
        return 1
    phase = [0, 0]  # the loop's deadline 0 [ns] and period [ns], from the batches
    after = int(config.loop_gap_after_s * 1e9)
    before = int(config.loop_gap_before_s * 1e9)

    def gap() -> None:
        wait_for_gap(phase[0], phase[1], after, before)

    file = McapFile(config, specs, stream, context, counters, gap)
    try:
        file.open()
        _report(link, "recording", "", counters)
        chunks = counters.chunks
        reported = time.monotonic()
        while True:
            try:
                msg: Any = recv_within(link, file.next_tick_s())
            except EOFError:
                break  # the recording process is gone: finish what we have
            if msg is not None:
                if msg[0] == "batch":
                    _, dropped, depth, phase[0], phase[1], items = msg
                    write = file.write
                    for cid, t_ns, values in items:
                        gap()
                        write(cid, t_ns, values)
                elif msg[0] == "stop":
                    dropped = msg[1]
                    break
            file.tick(dropped, depth)
            now = time.monotonic()
            if counters.chunks != chunks or msg is None or now - reported >= _REPORT_S:
                chunks = counters.chunks
                reported = now
                _report(link, "recording", "", counters)
        file.close(dropped)
    except Exception as failure:  # any failure stops the recording and is reported
        cause = file.cause(failure)
        file.abandon()
        error = f"write error on {context.path}: {type(cause).__name__}: {cause}"
        _report(link, "failed", error, counters)
        _linger(link)
        return 1
    _report(link, "stopped", "", counters)
    return 0


def _drop_realtime() -> None:
    """Run SCHED_OTHER whatever the starting thread ran: a child inherits its parent
    thread's policy, and a recorder started from a SCHED_FIFO thread would otherwise
    give the writer the loop's priority on its CPU."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m rig.recording.writer_proc FD``."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or not args[0].isdigit():
        sys.stderr.write("usage: python -m rig.recording.writer_proc FD (started by Recorder)\n")
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _drop_realtime()
    link = Connection(int(args[0]))
    try:
        return serve_all(link)
    finally:
        link.close()


if __name__ == "__main__":
    raise SystemExit(main())
