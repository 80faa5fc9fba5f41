"""`rig demo` drives only its own processes (real processes, free loopback ports).

* With another daemon on a port the demo is told to use, the demo refuses before it
  starts anything, and the other daemon is untouched.
* With its default ports (free ones from the OS) it runs beside another daemon that
  listens on the configuration's default operator port with the default key prefix:
  that daemon's state, reference and recorded operator commands are unchanged.
* When its plant simulator is killed, the demo stops within a bound and names the
  child, its pid and the signal.
* The daemon's status carries its pid and ``--instance``; the demo's check refuses a
  daemon that reports another.

The demo runs its shorter scenario (``--quick``); each full-process test takes 15-40 s
on a loaded 2-CPU machine.
"""

from __future__ import annotations

import json
import os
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

from roller_rig.rig.errors import RigError
from roller_rig.rig.tools.demo import check_own_daemon, port_taken

RIG = str(Path(sys.executable).with_name("rig"))
DEFAULT_OPERATOR_PORT = 7470  # config/rig.toml [operator.zenoh] listen


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Process:
    """A subprocess whose merged output lines are collected by a thread."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd,
            start_new_session=True,
        )
        self.lines: queue.Queue[tuple[float, str]] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put((time.monotonic(), line))

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> tuple[float, re.Match[str]]:
        """(arrival time, match) of the first line matching ``pattern``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                t, line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            self.output.append(line)
            m = re.search(pattern, line)
            if m:
                return t, m
        raise AssertionError(f"{pattern!r} not seen; output so far:\n{''.join(self.output)}")

    def finish(self, timeout_s: float = 90.0) -> str:
        """Wait for the exit; all output."""
        self.proc.wait(timeout_s)
        while True:
            try:
                self.output.append(self.lines.get(timeout=1.0)[1])
            except queue.Empty:
                if self.proc.stdout is None or self.proc.stdout.closed or self.lines.empty():
                    break
        return "".join(self.output)

    def end(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)


class OtherDaemon(Process):
    """A daemon the demo must not touch: python-can's virtual bus, 100 Hz, recording."""

    def __init__(self, tmp_path: Path, port: int) -> None:
        self.endpoint = f"tls/127.0.0.1:{port}"
        self.rec_dir = tmp_path / "other-rec"
        super().__init__(
            [RIG, "run", "--instance", "other",
             "--set", 'bus.interface="virtual"',
             "--set", "loop.rate_hz=100.0", "--set", "controller.f_s=100.0",
             "--set", f'operator.zenoh.listen=["{self.endpoint}"]',
             "--set", f'recorder.directory="{self.rec_dir}"'],
            tmp_path,
        )

    def status(self) -> dict[str, object]:
        r = subprocess.run([RIG, "ctl", "--connect", self.endpoint, "--json", "status"],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stdout + r.stderr
        doc = json.loads(r.stdout)
        assert isinstance(doc, dict)
        return doc


@pytest.fixture
def other(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[OtherDaemon]:
    # the configuration's default operator port when it is free (where a demo that used
    # the defaults would find it), else any free port: the demo never looks at either
    port = getattr(request, "param", None) or (
        DEFAULT_OPERATOR_PORT if not port_taken(DEFAULT_OPERATOR_PORT) else free_port()
    )
    d = OtherDaemon(tmp_path, port)
    try:
        d.wait_for("rig daemon running")
        yield d
    finally:
        d.end()


def demo(tmp_path: Path, *args: str) -> Process:
    return Process([RIG, "demo", "--quick", "--out", str(tmp_path / "demo"), *args], tmp_path)


def unchanged(before: dict[str, object], after: dict[str, object]) -> None:
    tb, ta = before["telemetry"], after["telemetry"]
    assert isinstance(tb, dict) and isinstance(ta, dict)
    for key in ("state", "y_target_f", "y_target_r", "fault"):
        assert ta[key] == tb[key], (key, tb[key], ta[key])
    assert after["process"] == before["process"]
    assert ta["cycles"] > tb["cycles"]  # still running


def test_status_carries_pid_and_instance_and_the_check_refuses_another(
    other: OtherDaemon,
) -> None:
    st = other.status()
    assert st["process"] == {"pid": other.proc.pid, "instance": "other"}
    check_own_daemon(st, other.proc.pid, "other", other.endpoint)
    with pytest.raises(RigError, match=r"not the one this demo started.*refusing to drive it"):
        check_own_daemon(st, other.proc.pid + 1, "other", other.endpoint)
    with pytest.raises(RigError, match=r"instance 'other'.*instance 'mine'"):
        check_own_daemon(st, other.proc.pid, "mine", other.endpoint)
    with pytest.raises(RigError, match="pid None"):
        check_own_daemon({"telemetry": {}}, other.proc.pid, "other", other.endpoint)


def test_run_refuses_a_bad_instance(tmp_path: Path) -> None:
    r = subprocess.run([RIG, "run", "--instance", "a/b"], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert r.returncode == 2
    assert "--instance 'a/b'" in r.stdout + r.stderr


def test_demo_refuses_a_port_taken_by_another_daemon(tmp_path: Path, other: OtherDaemon) -> None:
    before = other.status()
    port = int(other.endpoint.rsplit(":", 1)[1])
    d = demo(tmp_path, "--operator-port", str(port))
    out = d.finish(60)
    assert d.proc.returncode != 0
    assert f"port {port} (--operator-port) on 127.0.0.1 is taken by another process" in out
    assert not (tmp_path / "demo" / "daemon.log").exists()  # nothing was started
    unchanged(before, other.status())


@pytest.mark.parametrize("option", ["--bus-port", "--plant-port"])
def test_demo_refuses_a_taken_bus_or_plant_port(tmp_path: Path, option: str) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        d = demo(tmp_path, option, str(port))
        out = d.finish(60)
    assert d.proc.returncode != 0
    assert f"port {port} ({option}) on 127.0.0.1 is taken" in out


def test_demo_beside_another_daemon_leaves_it_alone(tmp_path: Path, other: OtherDaemon) -> None:
    from roller_rig.rig.daemon.channels import Operator
    from roller_rig.rig.recording.reader import load_topic

    before = other.status()
    d = demo(tmp_path)
    try:
        d.wait_for(r"the daemon answering is the demo's own \(pid \d+, instance \w+\)")
        # it drives its own daemon: a command answered
        d.wait_for(r"demo: (enable|reset|ref) .*-> (accepted|refused)")
        out = d.finish(120)
    finally:
        d.end()
    # the demo passes, or its step does not settle (1), or its runs end in FAULT (2: its
    # watchdogs on a loaded machine); either way the other daemon saw nothing of it
    assert d.proc.returncode in (0, 1, 2), out
    unchanged(before, other.status())
    other.proc.send_signal(signal.SIGTERM)
    other.finish(30)
    (rec,) = other.rec_dir.glob("*.mcap")
    ops = load_topic(rec, Operator.topic)
    assert len(ops["t_ns"]) == 0, list(ops.get(Operator.command.name, []))


def test_demo_stops_when_its_plant_is_killed(tmp_path: Path) -> None:
    d = demo(tmp_path)
    try:
        _, m = d.wait_for(r"plant simulator started \(pid (\d+)\)")
        plant_pid = int(m.group(1))
        d.wait_for(r"the daemon answering is the demo's own")
        t_kill = time.monotonic()
        os.kill(plant_pid, signal.SIGKILL)
        t_seen, _ = d.wait_for(
            rf"demo: stopping: the plant simulator \(pid {plant_pid}\) was killed by SIGKILL",
            timeout_s=30,
        )
        out = d.finish(60)
    finally:
        d.end()
    # bound: the watcher wakes at the exit; a command in flight is answered by the
    # still-running daemon within its command timeout; 5 s leaves room for a loaded
    # machine
    assert t_seen - t_kill < 5.0, out
    assert d.proc.returncode == 2  # a RigError: `error: ...`
    assert "error: the plant simulator" in out
    assert "daemon exited with status 0" in out  # its own daemon stopped cleanly


def test_a_faulted_run_names_the_run_the_phase_the_fault_and_the_child(tmp_path: Path) -> None:
    from roller_rig.rig.tools.demo import Children, FaultedRun, fault_source

    kids = Children(tmp_path)
    procs = {n: subprocess.Popen([sys.executable, "-c", "pass"]) for n in ("plant", "daemon")}
    for name, proc in procs.items():
        kids.add(name, proc)
    log = tmp_path / "plant.log"
    log.write_text("plant: old line\nwarning: plant loop: 2 loop overrun(s) in the last "
                   "1000 cycles (more than 0), 5 deadline(s) skipped\n")
    e2e = fault_source("4 end-to-end check failures (more than 3)", kids, log, 0)
    assert f"from the plant simulator (pid {procs['plant'].pid})" in e2e
    assert "the plant simulator said: 'warning: plant loop: 2 loop overrun(s)" in e2e
    # only what the plant printed after the run started counts
    assert "said" not in fault_source("converter fault", kids, log, log.stat().st_size)
    own = fault_source("3 loop overruns in the overrun window (more than 2)", kids, log, 0)
    assert own == f"from the daemon (pid {procs['daemon'].pid}): its own control loop overran"
    run = FaultedRun(2, 3, "step back", "4 end-to-end check failures (more than 3)", e2e)
    assert str(run).startswith(
        "run 2 of 3: FAULT during 'step back': 4 end-to-end check failures (more than 3) "
        f"(from the plant simulator (pid {procs['plant'].pid})"
    )
    for proc in procs.values():
        proc.wait(10)
    kids.exited.wait(10)
    with pytest.raises(RigError, match=r"exited with status 0 .* after the demo started it"):
        kids.check()
