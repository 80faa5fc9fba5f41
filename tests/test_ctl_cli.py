"""`rig run` in a subprocess, driven by `rig ctl`; `rig ctl` without a daemon; SIGTERM.

The daemon runs on python-can's virtual bus with no plant (so it stays DISABLED: the
commands that need a healthy rig are refused with their reason), at 100 Hz to spare
the shared machine, with its operator interface on a free loopback port.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

RIG = str(Path(sys.executable).with_name("rig"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class DaemonProcess:
    def __init__(self, tmp_path: Path) -> None:
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.rec_dir = tmp_path / "rec"
        self.proc = subprocess.Popen(
            [RIG, "run",
             "--set", "bus.interface=\"virtual\"",
             "--set", "loop.rate_hz=100.0", "--set", "controller.f_s=100.0",
             "--set", f"operator.zenoh.listen=[\"{self.endpoint}\"]",
             "--set", f"recorder.directory=\"{self.rec_dir}\""],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait_for(self, text: str, timeout_s: float = 20.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            self.output.append(line)
            if text in line:
                return line
        raise AssertionError(f"{text!r} not seen; output so far:\n{''.join(self.output)}")

    def ctl(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([RIG, "ctl", "--connect", self.endpoint, *args],
                              capture_output=True, text=True, timeout=30)


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[DaemonProcess]:
    d = DaemonProcess(tmp_path)
    try:
        d.wait_for("rig daemon running")
        yield d
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait(10)


def test_ctl_against_a_running_daemon_and_sigterm(daemon: DaemonProcess) -> None:
    r = daemon.ctl("status")
    assert r.returncode == 0, r.stderr
    assert "state:      DISABLED" in r.stdout and "recorder:   recording" in r.stdout

    r = daemon.ctl("enable")
    assert r.returncode == 1
    assert r.stdout.startswith("enable: refused: not ready: ")

    r = daemon.ctl("ref", "0.01")
    assert r.returncode == 1
    assert "y_ref_f = 10.000 mm and y_ref_r = 10.000 mm would be outside the reference " \
           "range +-3.000 mm" in r.stdout

    r = daemon.ctl("step", "0.001", "--bridge", "f")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "accepted: y_ref_f 0.000 -> 1.000 mm" in r.stdout

    r = daemon.ctl("--json", "record", "stop")
    assert r.returncode == 0, r.stdout + r.stderr
    assert '"accepted": true' in r.stdout

    t0 = time.monotonic()
    daemon.proc.send_signal(signal.SIGTERM)
    rc = daemon.proc.wait(10)
    elapsed = time.monotonic() - t0
    daemon.wait_for("torque zero, bus and zenoh sessions closed", 5)
    assert rc == 0
    assert elapsed < 5.0, f"exit took {elapsed:.1f} s"
    assert list(daemon.rec_dir.glob("*.mcap"))


def test_ctl_without_a_daemon_is_a_clear_error() -> None:
    port = free_port()
    t0 = time.monotonic()
    r = subprocess.run([RIG, "ctl", "--connect", f"tls/127.0.0.1:{port}", "enable"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "error: no rig daemon answering on rig/daemon/alive within 2 s" in r.stderr
    assert time.monotonic() - t0 < 15


def test_run_refuses_a_bad_override() -> None:
    r = subprocess.run([RIG, "run", "--set", "loop.rate_hz=-5"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2
    assert "rate_hz" in r.stderr and "out of range" in r.stderr


BENCH_ESTOP = Path(__file__).parents[1] / "bench" / "bench_estop.py"


def test_estop_of_a_rig_run_process_during_a_flood_from_another(daemon: DaemonProcess) -> None:
    from roller_rig.rig.daemon.client import OperatorClient
    from roller_rig.rig.daemon.config import OperatorConfig

    flood = subprocess.Popen(
        [sys.executable, str(BENCH_ESTOP), "flood", daemon.endpoint, "10000", "1"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert flood.stdout is not None
        assert "flooding" in flood.stdout.readline()
        first = daemon.wait_for("refused", 30)  # the flood has reached the daemon
        with OperatorClient(OperatorConfig(), (daemon.endpoint,)) as client:
            t0 = time.monotonic()
            a = client.command("estop")
            answered = time.monotonic() - t0
            flooding = flood.poll() is None
        out, _ = flood.communicate(timeout=120)
    finally:
        if flood.poll() is None:
            flood.kill()
            flood.wait(10)
    result = json.loads(out.strip().splitlines()[-1])
    assert a["accepted"] and a["state"] == "ESTOP", a
    assert answered < 0.5, f"estop answered after {answered:.3f} s"
    assert flooding, "the flood ended before the estop: no flood to test against"
    assert result["no_answer"] == 0 and result["refused"] > 9_000, result
    daemon.wait_for("DISABLED -> ESTOP: estop requested by the operator", 10)
    # refusals are logged with their sender (the flood's zenoh session id)
    assert re.search(r"refused \S+ from [0-9a-f]{16,32}: ", first), first
