"""What do TLS and access control cost the bus? Put-to-callback latency across processes.

    .venv/bin/python bench/bench_bus_tls.py [--repeat 3] [--count 3000] [--rate 1000]

Two processes on loopback, as the daemon and the plant simulator: the listener (role
daemon) puts a 30-byte sample (a CAN frame's size on the bus, drivers/zenoh_can.py) on
``rig/can/<channel>/100`` at ``--rate`` Hz with its monotonic clock in the payload; the
connected peer (role gateway) takes it in a callback subscriber and records the clock
difference (CLOCK_MONOTONIC is one clock for every process of the machine). Two
transports, alternating ``--repeat`` times: plain TCP (security "none") and TLS with
mutual authentication and the bus's access control (security "mtls", the default,
drivers/zenoh_session.py). Development keys are created in a temporary folder unless
$ROLLER_RIG_KEYS names one. Each line is one run; the last lines give each transport's
median of the run medians and p99s.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import socket
import statistics
import struct
import tempfile
import time
import uuid
from typing import Any

from roller_rig.drivers.zenoh_can import bus_grants
from roller_rig.drivers.zenoh_session import KEYS_ENV, ZenohSessionConfig, open_session
from roller_rig.rig.tools.keys import ensure_keys

STAMP = struct.Struct("<q")
WARM_UP, END = -1, -2
"""Stamps of the unmeasured warm-up samples and of the end marker."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _receiver(cfg: ZenohSessionConfig, channel: str, count: int, ready: Any, out: Any) -> None:
    lat: list[int] = []
    done = multiprocessing.Event()

    def on_sample(sample: Any) -> None:
        now = time.monotonic_ns()
        (sent,) = STAMP.unpack_from(bytes(sample.payload.to_bytes()))
        if sent >= 0:
            lat.append(now - sent)
        elif sent == END:
            done.set()

    s = open_session(cfg, bus_grants(channel, cfg.role))
    try:
        sub = s.declare_subscriber(f"rig/can/{channel}/**", on_sample)
        ready.set()
        done.wait(count / 100.0 + 60.0)
        del lat[count:]
        sub.undeclare()
    finally:
        s.close()
    out.put(lat)


def run_once(security: str, count: int, rate: float) -> tuple[float, float, int]:
    """(median, p99 [us], samples received) of one run."""
    ctx = multiprocessing.get_context("spawn")
    port, channel = _free_port(), f"b{uuid.uuid4().hex[:8]}"
    proto = "tls" if security == "mtls" else "tcp"
    cfg = ZenohSessionConfig(listen=(f"{proto}/127.0.0.1:{port}",), security=security)
    ready, out = ctx.Event(), ctx.Queue()
    child = ctx.Process(target=_receiver, args=(cfg.mirrored("gateway"), channel, count,
                                                ready, out))
    sess = open_session(cfg, bus_grants(channel, "daemon"))
    child.start()
    try:
        assert ready.wait(60.0), "receiver did not start"
        pub = sess.declare_publisher(f"rig/can/{channel}/100")
        pad = bytes(30 - STAMP.size)
        # warm-up until the link carries samples: the first second is not measured
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            pub.put(STAMP.pack(WARM_UP) + pad)
            time.sleep(0.01)
        period = 1.0 / rate
        nxt = time.monotonic()
        for _ in range(count):
            nxt += period
            while (d := nxt - time.monotonic()) > 0:
                time.sleep(d)
            pub.put(STAMP.pack(time.monotonic_ns()) + pad)
        for _ in range(50):  # the end marker, repeated in case one is dropped
            pub.put(STAMP.pack(END) + pad)
            time.sleep(0.01)
        lat: list[int] = out.get(timeout=120.0)
    finally:
        child.join(30.0)
        if child.is_alive():
            child.kill()
        sess.close()
    us = sorted(v / 1e3 for v in lat)
    p99 = us[min(len(us) - 1, int(0.99 * len(us)))] if us else float("nan")
    return (statistics.median(us) if us else float("nan")), p99, len(us)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--count", type=int, default=3000, help="samples per run")
    ap.add_argument("--rate", type=float, default=1000.0, help="put rate [Hz]")
    a = ap.parse_args()
    if not os.environ.get(KEYS_ENV):
        folder = os.path.join(tempfile.mkdtemp(prefix="rig-bench-keys-"), "keys")
        ensure_keys(folder)
        os.environ[KEYS_ENV] = folder
    res: dict[str, list[tuple[float, float, int]]] = {"none": [], "mtls": []}
    for i in range(a.repeat):
        for sec in ("none", "mtls"):
            r = run_once(sec, a.count, a.rate)
            res[sec].append(r)
            print(f"run {i + 1} {sec:>4}: median {r[0]:7.1f} us  p99 {r[1]:8.1f} us  "
                  f"({r[2]} of {a.count} samples)", flush=True)
    for sec, rs in res.items():
        med = statistics.median(r[0] for r in rs)
        p99 = statistics.median(r[1] for r in rs)
        name = "plain TCP" if sec == "none" else "mTLS + ACL"
        print(f"{name:>10}: put-to-callback median {med:.1f} us, p99 {p99:.1f} us "
              f"(median over {len(rs)} runs)")


if __name__ == "__main__":
    main()
