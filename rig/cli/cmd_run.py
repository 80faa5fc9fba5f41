"""``rig run``: the rig daemon on its own (docs/daemon.md).

Loads config/rig.toml (or ``--config``) with its component files and ``--set``
overrides, starts the control loop, the recorder and the zenoh operator interface,
prints the real-time set-up results, state transitions and loop warnings (from this,
the main thread; never from the loop), and on SIGINT/SIGTERM or after ``--duration``
stops with zero torque and closes the zenoh sessions. Exit status 0 after a clean
stop, 1 if the control loop died, 2 for a configuration or start-up error.
"""

from __future__ import annotations

import argparse
import re
import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from roller_rig.rig.daemon.daemon import Daemon

INSTANCE_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""What ``--instance`` accepts."""

RECORDING_STOP_TIMEOUT_S = 10.0
"""Longest wait for the recording's end at shutdown [s]: the queue written, the file
finished. Past it the file is left unfinished (the recorder's status says so) and the
process exits, well within the 15 s a supervisor such as `rig demo` waits."""

NAME = "run"
HELP = "run the rig daemon (control loop, safety, recorder, zenoh operator interface)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="top-level configuration (default config/rig.toml)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a value, e.g. loop.sched_fifo_priority=80 "
        "(repeatable; value parsed as TOML)",
    )
    parser.add_argument(
        "--instance",
        default="",
        metavar="ID",
        help="an identifier the status reports with this process's pid, so that whoever "
        "started the daemon (e.g. `rig demo`) can check it drives its own "
        "(1-64 letters, digits, '-' or '_')",
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: run until SIGINT/SIGTERM)",
    )


def _print_events(daemon: Daemon) -> None:
    events = daemon.events
    while events:
        print(events.popleft(), flush=True)


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.daemon.config import load_rig_config
    from roller_rig.rig.daemon.daemon import Daemon
    from roller_rig.rig.daemon.operator import OperatorInterface
    from roller_rig.rig.errors import ConfigError
    from roller_rig.rig.runtime.rt import ThreadRaiser, set_helper_rt

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if args.instance and not INSTANCE_PATTERN.fullmatch(args.instance):
        raise ConfigError(
            f"--instance {args.instance!r}: expected 1-64 letters, digits, '-' or '_'"
        )
    cfg = load_rig_config(args.config, args.set)
    daemon = Daemon(cfg, instance=args.instance)
    op = OperatorInterface(daemon)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    status = 0
    try:
        daemon.start()
        if not daemon.wait_running(5.0):
            _print_events(daemon)
            print(
                f"error: the control loop did not start: {daemon.loop_error or 'timeout'}",
                flush=True,
            )
            return 1
        for r in daemon.rt_results:
            print(f"rt: {r}", flush=True)
        helper = set_helper_rt(cfg.loop, "main thread")
        if helper is not None:
            print(f"rt: {helper}", flush=True)
        op.open()
        rec = daemon.recorder.status()
        z = cfg.operator.zenoh
        where = ", ".join(z.listen) if z.listen else "connect " + ", ".join(z.connect)
        print(
            f"rig daemon running: loop {cfg.loop.rate_hz:g} Hz, bus "
            f"{cfg.bus.interface}:{cfg.bus.channel}, operator on {where}"
            f" (keys {cfg.operator.key_prefix}/...), recording "
            f"{rec.path if rec.state == 'recording' else 'off'}",
            flush=True,
        )
        t_end = time.monotonic() + args.duration if args.duration else None
        raiser = ThreadRaiser(cfg.loop)
        while not stop.is_set():
            for r in raiser.poll():
                print(f"rt: {r}", flush=True)
            _print_events(daemon)
            if not daemon.loop_alive:
                print(
                    f"error: the control loop stopped: {daemon.loop_error or 'unknown'}", flush=True
                )
                status = 1
                break
            if t_end is not None and time.monotonic() >= t_end:
                break
            stop.wait(0.1)
    finally:
        # The order: zero torque first (loop, bus), then the operator interface (its
        # thread would otherwise keep publishing and taking the GIL from the recorder),
        # then the recording, whose queue and file end need the CPU most.
        t_stop = time.monotonic()
        try:
            daemon.stop_control()  # zero torque and the DISABLED heartbeat first
        finally:
            try:
                t_op = time.monotonic()
                op.close()  # the zenoh session, always: else the process hangs at exit
                daemon.stop_phases["operator"] = time.monotonic() - t_op
            finally:
                try:
                    daemon.stop(recording_timeout_s=RECORDING_STOP_TIMEOUT_S)
                finally:
                    for s, h in old.items():
                        signal.signal(s, h)
        phases = ", ".join(f"{k} {v:.2f} s" for k, v in daemon.stop_phases.items())
        print(f"stop took {time.monotonic() - t_stop:.2f} s ({phases})", flush=True)
    _print_events(daemon)
    res = daemon.loop_result
    if res is not None:
        p99 = res.summary.lateness_p99_s * 1e6 if res.summary is not None else float("nan")
        print(
            f"stopped: {res.cycles} cycles, {res.overruns} overruns ({res.skipped} skipped "
            f"deadlines), lateness p99 {p99:.0f} us",
            flush=True,
        )
    rec = daemon.recorder.status()
    if rec.path:
        print(
            f"recording {rec.state}: {rec.path} ({rec.written} messages, {rec.dropped} "
            f"dropped){': ' + rec.error if rec.error else ''}",
            flush=True,
        )
    print("torque zero, bus and zenoh sessions closed", flush=True)
    return status
