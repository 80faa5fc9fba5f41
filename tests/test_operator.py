"""The zenoh operator interface: commands, answers, telemetry, over loopback.

The daemon runs its real loop thread at 100 Hz with the fake plant stepped inside the
cycle (tests/test_daemon.py), so the plant never misses a cycle however loaded the
machine is; the operator side talks to it over zenoh on a free loopback port.
"""

from __future__ import annotations

import collections
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from test_daemon import FakePlant, make_config

from roller_rig.drivers.zenoh_session import (
    ACL_MESSAGES,
    Grant,
    ZenohSessionConfig,
    closing_session,
)
from roller_rig.rig.daemon.channels import LoopSummary, Operator
from roller_rig.rig.daemon.client import OperatorClient
from roller_rig.rig.daemon.config import OperatorConfig
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.operator import OperatorInterface, check_reference
from roller_rig.rig.errors import OperationError
from roller_rig.rig.recording import reader as logread


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Live:
    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.port = free_port()
        self.cfg_dir = tmp_path
        self.cfg = make_config(
            tmp_path,
            "loop.rate_hz=100.0",
            "controller.f_s=100.0",
            f"operator.zenoh.listen=[\"tls/127.0.0.1:{self.port}\"]",
            "operator.telemetry_rate_hz=50.0",
            "operator.loop_stats_period_s=0.2",
            *extra,
            record=True,
        )
        self.plant = FakePlant(self.cfg.bus)
        self.daemon = Daemon(self.cfg, sim=self.plant, apply_rt=False)
        self.op = OperatorInterface(self.daemon)
        self.client: OperatorClient | None = None
        try:
            self.daemon.start()
            assert self.daemon.wait_running()
            self.op.open()
            self.client = OperatorClient(self.cfg.operator)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.op.close()
        self.daemon.stop()
        self.plant.close()

    def cmd(self, name: str, **args: Any) -> dict[str, Any]:
        assert self.client is not None
        return self.client.command(name, args)

    def record_outcome(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """The newest recording action's outcome from the status, once it is done."""
        assert self.client is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            out = self.client.status().get("record_action")
            if out is not None and out["done"]:
                return dict(out)
            time.sleep(0.05)
        raise AssertionError("the recording action did not finish")

    def wait_state(self, state: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.daemon.state().name == state:
                return
            time.sleep(0.01)
        raise AssertionError(f"state {self.daemon.state().name}, expected {state}")


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    lv = Live(tmp_path)
    try:
        yield lv
    finally:
        lv.close()


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_check_reference_range_and_slew() -> None:
    cfg = OperatorConfig()
    ok, why, new = check_reference(cfg, (0.0, 0.0), "both", 0.002)
    assert ok and new == (0.002, 0.002)
    assert "slew-limited to 20.0 mm/s, reached in 0.100 s" in why
    ok, why, new = check_reference(cfg, (0.001, 0.0), "r", -0.003)
    assert ok and new == (0.001, -0.003)
    ok, why, new = check_reference(cfg, (0.001, 0.0), "f", 0.0031)
    assert not ok and new == (0.001, 0.0)
    assert why == "y_ref_f = 3.100 mm would be outside the reference range +-3.000 mm " \
                  "(operator.y_ref_limit_m)"
    ok, why, new = check_reference(cfg, (0.001, 0.002), "both", 0.0015, relative=True)
    assert not ok and why.startswith("y_ref_r = 3.500 mm would be outside")
    ok, why, new = check_reference(cfg, (0.001, 0.002), "f", 0.0015, relative=True)
    assert ok and new == (0.0025, 0.002)
    for bad in (float("nan"), float("inf"), "0.001", True, None):
        ok, why, _ = check_reference(cfg, (0.0, 0.0), "both", bad)
        assert not ok and "finite number" in why
    ok, why, _ = check_reference(cfg, (0.0, 0.0), "x", 0.001)
    assert not ok and "bridge must be one of f, r, both" in why


def test_commands_round_trip_over_zenoh(live: Live) -> None:
    live.wait_state("READY")
    st = live.client.status() if live.client else {}
    assert st["telemetry"]["state"] == "READY" and st["loop_running"]
    assert st["recorder"]["state"] == "recording"

    a = live.cmd("enable")
    assert a["accepted"] and a["state"] == "RUNNING", a
    a = live.cmd("enable")
    assert not a["accepted"] and a["reason"] == "already RUNNING"

    a = live.cmd("ref", y=0.010)
    assert not a["accepted"] and "outside the reference range" in a["reason"]
    a = live.cmd("ref", y=0.002, bridge="f")
    assert a["accepted"] and "slew-limited" in a["reason"]
    assert (a["y_ref_f"], a["y_ref_r"]) == (0.002, 0.0)
    assert wait_for(lambda: live.daemon.cycle.reference.y_ref_f == 0.002)
    a = live.cmd("ref", z=1)
    assert not a["accepted"] and a["reason"].startswith("unknown argument(s) 'z'")

    a = live.cmd("reset")
    assert not a["accepted"] and a["reason"] == "nothing to reset (state RUNNING)"
    a = live.cmd("quickstop")
    assert a["accepted"] and a["state"] == "QUICKSTOP"
    live.wait_state("READY")
    a = live.cmd("disable")
    assert not a["accepted"] and a["reason"].startswith("not running (state READY)")

    time.sleep(0.3)  # at least one loop-statistics period (0.2 s here)
    a = live.cmd("record", action="stop")
    assert a["accepted"] and a["status"] == "stopping", a
    assert a["reason"].startswith("stopping the recording ")
    out = live.record_outcome()
    assert out["action"] == "stop" and out["accepted"], out
    assert out["result"].startswith("recording stopped: " + a["path"])
    counts = {c.topic: c.count for c in logread.read_info(a["path"]).channels}
    assert counts[LoopSummary.topic] >= 1
    ops = [m.data for m in logread.iter_messages(a["path"], Operator.topic)]
    # every command answered before the stop (the stop's own answer may race it)
    assert [o["command"] for o in ops[:8]] == [
        "enable", "enable", "ref", "ref", "ref", "reset", "quickstop", "disable"]
    assert ops[0] == {"command": "enable", "arguments": "{}", "accepted": True,
                      "reason": "enable requested by the operator"}
    a = live.cmd("record", action="stop")
    assert not a["accepted"] and a["reason"].startswith("not recording")
    a = live.cmd("record", action="start", tag="op-test")
    assert a["accepted"] and a["status"] == "starting", a
    out = live.record_outcome()
    assert out["accepted"] and out["result"].endswith("-op-test.mcap"), out
    a = live.cmd("record", action="start")
    assert not a["accepted"] and a["reason"].startswith("already recording")
    a = live.cmd("record", action="pause")
    assert not a["accepted"] and "action must be" in a["reason"]


def test_telemetry_events_heartbeat_and_token(live: Live) -> None:
    assert live.client is not None
    got: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
    lock = threading.Lock()

    def sink(name: str) -> Callable[[dict[str, Any]], None]:
        def cb(doc: dict[str, Any]) -> None:
            with lock:
                got[name].append(doc)
        return cb

    subs = [live.client.subscribe(k, sink(k)) for k in
            ("telemetry/state", "telemetry/loop", "telemetry/recorder", "events/transition",
             "heartbeat")]
    try:
        live.wait_state("READY")
        assert live.cmd("enable")["accepted"]
        assert wait_for(lambda: any(e["to_state"] == "RUNNING"
                                    for e in got["events/transition"]))
        assert wait_for(lambda: len(got["heartbeat"]) >= 3)
        assert wait_for(lambda: bool(got["telemetry/loop"]))
        assert wait_for(lambda: any(d["state"] == "RUNNING" for d in got["telemetry/state"]))
        with lock:
            tel = got["telemetry/state"][-1]
            beats = [h["cycles"] for h in got["heartbeat"]]
            loop = got["telemetry/loop"][-1]
        assert set(tel) >= {"state", "tau_f", "tau_r", "torque_limit_Nm", "y_ref_f", "y_f"}
        assert beats == sorted(beats) and beats[-1] > beats[0]  # the loop is advancing
        assert loop["period_nominal_s"] == pytest.approx(0.01)
        ev = next(e for e in got["events/transition"] if e["to_state"] == "RUNNING")
        assert ev["reason"] == "enable requested by the operator"
        assert any("READY -> RUNNING" in e for e in live.daemon.events)
    finally:
        for s in subs:
            s.undeclare()


def test_a_recorder_failure_is_reported_and_the_rig_keeps_running(live: Live) -> None:
    assert live.client is not None
    live.wait_state("READY")
    assert live.cmd("enable")["accepted"]
    live.daemon.recorder.stop()
    live.daemon.recorder.start(path="/dev/full")
    assert wait_for(lambda: live.daemon.recorder.status().state == "failed", 10.0)
    assert wait_for(lambda: any("recording failed" in e for e in live.daemon.events))
    before = live.daemon.cycle.cycles
    assert wait_for(lambda: live.daemon.cycle.cycles > before + 20)
    st = live.client.status()
    assert st["recorder"]["state"] == "failed" and "No space left" in st["recorder"]["error"]
    assert st["telemetry"]["state"] == "RUNNING" and st["loop_running"]


def test_a_command_the_loop_never_takes_times_out(tmp_path: Path) -> None:
    lv = Live(tmp_path, "operator.command_timeout_s=0.2")
    try:
        lv.wait_state("READY")
        lv.daemon.commands = collections.deque(maxlen=0)  # the loop never sees it
        a = lv.cmd("enable")
        assert not a["accepted"]
        assert a["reason"] == "no decision from the control loop within 0.2 s"
        lv.daemon.loop.request_stop()
        assert wait_for(lambda: not lv.daemon.loop_alive)
        a = lv.cmd("disable")
        assert not a["accepted"] and a["reason"] == "the control loop is not running"
    finally:
        lv.close()


def test_no_daemon_is_a_clear_error() -> None:
    cfg = OperatorConfig(zenoh=ZenohSessionConfig(listen=(f"tls/127.0.0.1:{free_port()}",)))
    with OperatorClient(cfg) as client, pytest.raises(
        OperationError, match=r"no rig daemon answering on rig/daemon/alive within 0\.3 s"
    ):
        client.command("enable", wait_s=0.3)


BENCH_ESTOP = Path(__file__).parents[1] / "bench" / "bench_estop.py"


def start_flood(endpoint: str, n: int) -> subprocess.Popen[str]:
    """A flood process (bench/bench_estop.py flood): ``n`` commands without waiting."""
    proc = subprocess.Popen([sys.executable, str(BENCH_ESTOP), "flood", endpoint, str(n), "1"],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "flooding" in line, line
    return proc


def flood_result(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=120)
    doc: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return doc


def raw_get(session: Any, key: str, payload: bytes | str = b"") -> list[dict[str, Any]]:
    docs = []
    for reply in session.get(key, payload=payload, timeout=5.0):
        assert reply.ok is not None, reply.err.payload.to_string()
        docs.append(json.loads(reply.ok.payload.to_string()))
    return docs


def test_every_malformed_input_gets_a_refusal_naming_the_problem(live: Live) -> None:
    # a zenoh session with the operator's certificate, knowing only the key expressions:
    # no source info, no client
    live.wait_state("READY")
    operator = ZenohSessionConfig(connect=(f"tls/127.0.0.1:{live.port}",), role="operator")
    with closing_session(operator, (Grant(("daemon",), ACL_MESSAGES, ("rig/**",)),)) as s:
        time.sleep(0.3)
        p = "rig/daemon/cmd/"
        cases = [
            ("ref", "[" * 100_000, "over the limit of 1024 bytes"),
            ("ref", "[" * 600, "nested deeper than 4 levels"),
            ("ref", '{"y": ' + "1" * 400 + "}", "more than 32 digits"),
            ("ref", '{"y": 0.001, "relative": "false"}', "relative must be JSON true or false"),
            ("record", '{"action": "start", "tag": "' + "t" * 300 + '"}',
             "tag of 300 characters is over the limit of 64"),
            ("record", '{"action": "start", "tag": "x\\n"}', "may hold only A-Z a-z 0-9 _ . -"),
            ("enable", "not json", "not valid JSON"),
            ("launch", "", "unknown command 'launch'"),
            ("*", "", "a command needs its own key"),
        ]
        for name, payload, why in cases:
            docs = raw_get(s, p + name, payload)
            assert len(docs) == 1, (name, docs)
            assert docs[0]["accepted"] is False and why in docs[0]["reason"], (name, docs)
        assert live.daemon.state().name == "READY"  # nothing was done
        assert live.daemon.reference_target == (0.0, 0.0)
        assert not any(p.name.endswith(".mcap") and "t" * 300 in p.name
                       for p in (live.cfg_dir / "rec").iterdir())
    assert any("refused ref from anonymous: bad payload" in e for e in live.daemon.events)


def test_the_rate_limit_refuses_a_sender_and_never_the_estop(tmp_path: Path) -> None:
    lv = Live(tmp_path, "operator.rate_limit_per_s=1.0", "operator.rate_limit_burst=3")
    try:
        assert lv.client is not None
        lv.wait_state("READY")
        answers = [lv.cmd("ref", y=0.0) for _ in range(5)]
        assert [a["accepted"] for a in answers[:3]] == [True] * 3
        refused = [a for a in answers[3:] if not a["accepted"]]
        assert refused and refused[0]["reason"].startswith("rate limit: more than 3 commands")
        sender = str(lv.client.session.zid())
        assert sender in refused[0]["reason"]
        assert wait_for(lambda: any(e.startswith(f"refused ref from {sender}: rate limit")
                                    for e in lv.daemon.events))
        for _ in range(5):  # estop has no bucket
            a = lv.cmd("estop")
            assert a["accepted"] and a["state"] == "ESTOP", a
    finally:
        lv.close()


def test_estop_during_a_flood_of_10000_commands(tmp_path: Path) -> None:
    lv = Live(tmp_path)
    try:
        assert lv.client is not None
        lv.wait_state("READY")
        assert lv.cmd("enable")["accepted"]
        lv.wait_state("RUNNING")
        moves: list[dict[str, Any]] = []
        sub = lv.client.subscribe("events/transition", moves.append)
        flood = start_flood(f"tls/127.0.0.1:{lv.port}", 10_000)
        # the flood has reached the daemon (its refusals are being logged)
        assert wait_for(lambda: any("refused" in e for e in lv.daemon.events), 30.0)
        t0 = time.monotonic()
        a = lv.client.command("estop")
        answered = time.monotonic() - t0
        flooding = flood.poll() is None
        state = lv.daemon.state().name
        result = flood_result(flood)
        assert a["accepted"] and a["state"] == "ESTOP", a
        assert state == "ESTOP"
        assert answered < 0.5, f"estop answered after {answered:.3f} s"
        assert flooding, "the flood ended before the estop: no flood to test against"
        assert result["sent"] == 10_000 and result["no_answer"] == 0, result
        assert result["refused"] > 9_000, result  # the rate limit, the payload limits
        # the flood's own resets and enables could not undo the estop at once: none
        # took the rig out of ESTOP within the reset hold (operator.estop_reset_hold_s)
        assert wait_for(lambda: any(m["to_state"] == "ESTOP" for m in moves))
        sub.undeclare()
        i = next(k for k, m in enumerate(moves) if m["to_state"] == "ESTOP")
        assert moves[i - 1]["to_state"] == "RUNNING" if i else True
        after = moves[i + 1:]
        if after:
            assert after[0]["t_ns"] - moves[i]["t_ns"] >= 0.9e9, moves[i:]
    finally:
        lv.close()


def test_estop_during_the_record_stop_of_a_large_recording(tmp_path: Path) -> None:
    lv = Live(tmp_path, "recorder.queue_capacity=4000000")
    try:
        assert lv.client is not None
        lv.wait_state("READY")
        assert lv.cmd("enable")["accepted"]
        lv.wait_state("RUNNING")
        d = lv.daemon
        row = Operator.row("preload", "{}", True, "x" * 60)
        for k in range(300_000):  # a large backlog: the stop must write all of it
            d.recorder.push(d.ch.operator, k, row)
        t0 = time.monotonic()
        a = lv.cmd("record", action="stop")
        assert a["accepted"] and a["status"] == "stopping", a
        assert time.monotonic() - t0 < 0.5
        time.sleep(0.05)
        t1 = time.monotonic()
        e = lv.cmd("estop")
        answered = time.monotonic() - t1
        still_stopping = d.recorder.status().state == "recording"
        assert e["accepted"] and e["state"] == "ESTOP", e
        assert d.state().name == "ESTOP"
        assert answered < 0.5, f"estop answered after {answered:.3f} s"
        assert still_stopping, "the stop finished before the estop: no stop to test against"
        out = lv.record_outcome(120.0)
        assert out["action"] == "stop" and out["accepted"], out
        info = logread.read_info(a["path"])
        assert {c.topic: c.count for c in info.channels}[Operator.topic] >= 300_000
    finally:
        lv.close()
