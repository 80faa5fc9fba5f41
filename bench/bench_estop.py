"""Benchmark: how long an estop takes to be answered, idle, during a command flood and
during the ``record stop`` of a large recording.

The daemon runs in this process as ``rig run`` runs it (its loop at ``--rate`` on its
own thread, python-can's virtual bus, no plant: the rig is DISABLED, which an estop
turns into ESTOP and a reset back), with its operator interface on a free loopback
port. A probe process (``bench_estop.py probe``) sends ``estop``, waits for the answer,
sends ``reset`` and repeats every ``--interval`` seconds; the latency is the probe's
``get`` to the estop's answer, so it includes zenoh on loopback both ways, the loop's
next cycle and the answering thread. Scenarios:

* idle: the probe alone;
* flood: a flood process (``bench_estop.py flood``) fires ``--flood`` commands (a mix
  of enable, reset, ref, record start, status and malformed payloads) without waiting
  for answers, again and again, while the probe runs;
* record stop: ``--preload`` messages are queued in the recorder, the probe sends
  ``record stop`` and then its estops while the stop drains them (the stop's duration is
  reported: the estops must not wait for it).

    .venv/bin/python bench/bench_estop.py [--rate 1000] [--estops 100] [--flood 10000]
        [--preload 400000] [--json FILE]

The machine is shared with other sessions: tails are the neighbours' as much as ours.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

PREFIX = "rig/daemon"
FLOOD_MIX: tuple[tuple[str, str], ...] = (
    ("cmd/enable", ""),
    ("cmd/reset", "{}"),
    ("cmd/ref", '{"y": 0.001, "relative": "false"}'),
    ("cmd/ref", "[" * 5000),
    ("cmd/record", '{"action": "start", "tag": "' + "x" * 300 + '"}'),
    ("cmd/ref", '{"y": ' + "9" * 400 + "}"),
    ("status", ""),
    ("cmd/nonsense", ""),
)
"""What the flood sends, in turn (harmless and hostile inputs)."""


def _session(endpoint: str) -> Any:
    """A session with the operator's certificate that accepts the daemon's answers."""
    from roller_rig.drivers.zenoh_session import (
        ACL_MESSAGES,
        Grant,
        ZenohSessionConfig,
        open_session,
    )

    return open_session(
        ZenohSessionConfig(connect=(endpoint,), role="operator"),
        (Grant(("daemon",), ACL_MESSAGES, ("rig/**",)),),
    )


def flood(endpoint: str, n: int, prefix: str = PREFIX, repeat: int = 1) -> dict[str, Any]:
    """Send ``n`` queries of :data:`FLOOD_MIX` without waiting, ``repeat`` times, then
    collect every answer (each query names the flood's session id as its sender, as
    :class:`rig.daemon.client.OperatorClient` does). Returns the counts and the wall
    times of the first send and the last answer."""
    import zenoh

    session = _session(endpoint)
    try:
        time.sleep(0.5)  # the link comes up
        print("flooding", flush=True)
        t_first = time.time()
        counts = {"accepted": 0, "refused": 0, "no_answer": 0, "sent": 0}
        reasons: dict[str, int] = {}
        for _ in range(repeat):
            handlers = []
            for k in range(n):
                key, payload = FLOOD_MIX[k % len(FLOOD_MIX)]
                info = zenoh.SourceInfo(session.id, k + 1)  # as OperatorClient names itself
                handlers.append(
                    session.get(f"{prefix}/{key}", payload=payload, timeout=30.0, source_info=info)
                )
            counts["sent"] += n
            for h in handlers:
                got = False
                for reply in h:
                    if reply.ok is None:
                        continue
                    got = True
                    doc = json.loads(reply.ok.payload.to_string())
                    if doc.get("accepted") is False:
                        counts["refused"] += 1
                        why = str(doc.get("reason", ""))[:40]
                        reasons[why] = reasons.get(why, 0) + 1
                    else:
                        counts["accepted"] += 1
                if not got:
                    counts["no_answer"] += 1
        t_last = time.time()
        top = sorted(reasons.items(), key=lambda kv: -kv[1])[:8]
        return {**counts, "t_first": t_first, "t_last": t_last, "top_refusals": top}
    finally:
        session.close()


def probe(
    endpoint: str, estops: int, interval_s: float, record_stop: bool, prefix: str = PREFIX
) -> dict[str, Any]:
    """estop, answer, reset, ``estops`` times every ``interval_s``; with ``record_stop``
    a ``record stop`` first. Returns the estop latencies [s] and the answers."""
    session = _session(endpoint)

    def ask(key: str, payload: str = "") -> tuple[float, dict[str, Any]]:
        t0 = time.perf_counter()
        for reply in session.get(f"{prefix}/{key}", payload=payload, timeout=10.0):
            if reply.ok is not None:
                return time.perf_counter() - t0, json.loads(reply.ok.payload.to_string())
        return time.perf_counter() - t0, {"accepted": False, "reason": "no answer"}

    try:
        time.sleep(0.5)
        out: dict[str, Any] = {"latency_s": [], "bad": [], "record": None}
        if record_stop:
            dt, a = ask("cmd/record", '{"action": "stop"}')
            out["record"] = {"answer_s": dt, **a}
            time.sleep(0.05)
        print("probing", flush=True)
        for _ in range(estops):
            dt, a = ask("cmd/estop")
            out["latency_s"].append(dt)
            if not (a.get("accepted") and a.get("state") == "ESTOP"):
                out["bad"].append(a)
            ask("cmd/reset")
            time.sleep(interval_s)
        return out
    finally:
        session.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _stats(lat: list[float]) -> dict[str, float]:
    if not lat:
        return {}
    s = sorted(lat)
    p99 = s[min(len(s) - 1, round(0.99 * (len(s) - 1)))]
    return {
        "n": len(s),
        "median_ms": statistics.median(s) * 1e3,
        "p99_ms": p99 * 1e3,
        "max_ms": s[-1] * 1e3,
    }


def _child(role: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, __file__, role, *args], stdout=subprocess.PIPE, text=True
    )


def _result(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=timeout_s)
    doc: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return doc


def _wait_line(proc: subprocess.Popen[str], text: str) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if text in line:
            return
    raise RuntimeError(f"{text!r} not printed by the child")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from roller_rig.rig.daemon.channels import Operator
    from roller_rig.rig.daemon.config import load_rig_config
    from roller_rig.rig.daemon.daemon import Daemon
    from roller_rig.rig.daemon.operator import OperatorInterface
    from roller_rig.rig.tools.keys import keys_for_run

    tmp = Path(tempfile.mkdtemp(prefix="bench-estop-"))
    keys_for_run(tmp)  # the zenoh sessions are mTLS; the probe and flood processes inherit
    port = _free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    cfg = load_rig_config(
        overrides=(
            'bus.interface="virtual"',
            f'bus.channel="b{uuid.uuid4().hex[:12]}"',
            f"loop.rate_hz={args.rate}",
            f"controller.f_s={args.rate}",
            f'operator.zenoh.listen=["{endpoint}"]',
            "recorder.enabled=true",
            f'recorder.directory="{tmp}"',
            "recorder.queue_capacity=4000000",
        )
    )
    d = Daemon(cfg, apply_rt=False)
    op = OperatorInterface(d)
    result: dict[str, Any] = {"rate_hz": args.rate, "estops": args.estops}
    d.start()
    try:
        assert d.wait_running()
        op.open()
        common = [endpoint, str(args.estops), str(args.interval)]

        p = _child("probe", *common, "0")
        result["idle"] = _stats(_result(p, 600)["latency_s"])
        result["idle_server"] = _stats(list(op.stop_latencies))
        op.stop_latencies.clear()
        print("idle:", result["idle"], flush=True)

        f = _child("flood", args.flood_endpoint or endpoint, str(args.flood), "1000",
                   args.flood_prefix)
        _wait_line(f, "flooding")
        time.sleep(0.3)
        p = _child("probe", *common, "0")
        pr = _result(p, 600)
        f.kill()
        f.wait()
        result["flood"] = {**_stats(pr["latency_s"]), "wrong_answers": len(pr["bad"])}
        result["flood_server"] = _stats(list(op.stop_latencies))
        op.stop_latencies.clear()
        print("flood:", result["flood"], result["flood_server"], flush=True)

        t0 = time.perf_counter()
        row = Operator.row("bench", "{}", True, "x" * 60)
        push = d.recorder.push
        ch = d.ch.operator
        for k in range(args.preload):
            push(ch, k, row)
        result["preload"] = {"messages": args.preload, "push_s": time.perf_counter() - t0}
        done: dict[str, float] = {}

        def watch() -> None:
            t = time.perf_counter()
            while d.recorder.status().state == "recording":
                time.sleep(0.01)
            done["stop_s"] = time.perf_counter() - t

        p = _child("probe", *common, "1")
        _wait_line(p, "probing")
        w = threading.Thread(target=watch, daemon=True)
        w.start()
        pr = _result(p, 600)
        w.join(600)
        rec = pr["record"] or {}
        result["record_stop"] = {
            **_stats(pr["latency_s"]),
            "wrong_answers": len(pr["bad"]),
            "record_answer_ms": rec.get("answer_s", 0.0) * 1e3,
            "record_reason": rec.get("reason"),
            "stop_duration_s_after_probing": done.get("stop_s"),
        }
        result["record_stop_server"] = _stats(list(op.stop_latencies))
        print("record stop:", result["record_stop"], flush=True)
    finally:
        op.close()
        d.stop()
    return result


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "flood":
        endpoint, n, repeat = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
        prefix = sys.argv[5] if len(sys.argv) > 5 else PREFIX
        print(json.dumps(flood(endpoint, n, prefix, repeat)), flush=True)
        return
    if len(sys.argv) > 1 and sys.argv[1] == "probe":
        endpoint, k, interval, rec = sys.argv[2:6]
        print(json.dumps(probe(endpoint, int(k), float(interval), rec == "1")), flush=True)
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    ap.add_argument("--estops", type=int, default=100, help="estops per scenario")
    ap.add_argument("--interval", type=float, default=0.1, help="between estops [s]")
    ap.add_argument("--flood", type=int, default=10000, help="queries per flood burst")
    ap.add_argument("--preload", type=int, default=400000,
                    help="messages queued in the recorder before the record stop")
    ap.add_argument("--flood-prefix", default=PREFIX,
                    help="key prefix the flood goes to (another one: the flood's CPU load "
                    "without the daemon serving it)")
    ap.add_argument("--flood-endpoint", default="",
                    help="zenoh endpoint the flood goes to (default: this daemon's; another "
                    "daemon's: the flood's CPU load on the machine without this daemon "
                    "serving it)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    result = run(args)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
