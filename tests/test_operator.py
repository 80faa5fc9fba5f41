"""The zenoh operator interface: commands, answers, telemetry, over loopback.

The daemon runs its real loop thread at 100 Hz with the fake plant stepped inside the
cycle (tests/test_daemon.py), so the plant never misses a cycle however loaded the
machine is; the operator side talks to it over zenoh on a free loopback port.
"""

from __future__ import annotations

import collections
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from test_daemon import FakePlant, make_config

from roller_rig.drivers.zenoh_session import ZenohSessionConfig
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
    assert not a["accepted"] and "unknown: z" in a["reason"]

    a = live.cmd("reset")
    assert not a["accepted"] and a["reason"] == "nothing to reset (state RUNNING)"
    a = live.cmd("quickstop")
    assert a["accepted"] and a["state"] == "QUICKSTOP"
    live.wait_state("READY")
    a = live.cmd("disable")
    assert not a["accepted"] and a["reason"].startswith("not running (state READY)")

    time.sleep(0.3)  # at least one loop-statistics period (0.2 s here)
    a = live.cmd("record", action="stop")
    assert a["accepted"] and "recording stopped" in a["reason"], a
    counts = {c.topic: c.count for c in logread.read_info(a["path"]).channels}
    assert counts[Operator.topic] == 8  # every command answered before the stop
    assert counts[LoopSummary.topic] >= 1
    ops = [m.data for m in logread.iter_messages(a["path"], Operator.topic)]
    assert ops[0] == {"command": "enable", "arguments": "{}", "accepted": True,
                      "reason": "enable requested by the operator"}
    a = live.cmd("record", action="stop")
    assert not a["accepted"] and a["reason"].startswith("not recording")
    a = live.cmd("record", action="start", tag="op-test")
    assert a["accepted"] and a["path"].endswith("-op-test.mcap")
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
