"""Controller authority across real processes over the zenoh bus.

The plant simulator runs as ``rig plant`` in a subprocess (recording into tmp_path);
this process holds the controller(s), each with its own zenoh session:

* a second controller: the daemon (rig/daemon/daemon.py, its real loop thread) is
  RUNNING against the plant; then a second sender with its own instance id and
  counters (a RigCanInterface in its own session, linked to both) sends RUNNING
  heartbeats and 5 N m torque frames. The plant must zero its torque and report it
  (converters FAULT, PLANT_STATUS FAULT, a warning line, /plant/faults), the daemon
  must fault naming both instances;
* a diverging model: an open-loop sender (heartbeat READY, then RUNNING, 5 N m, no
  feedback) drives the model beyond its bounds; the plant must report it and keep
  running and answering.

zenoh peers do not relay for each other, so the links are explicit: the daemon listens
on port A; the second sender listens on B and connects to A; the plant connects to A
and B (``bus.zenoh.connect``, mirrored by ``BusConfig.for_plant``). Free ports and
channel names per test; the subprocess is always ended.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from roller_rig.drivers.can_rig import ConverterState, CtrlState, PlantState, RigCanInterface
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.config import from_table
from roller_rig.rig.daemon.config import load_rig_config
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.signals import TorqueCommand
from roller_rig.rig.sim.simulator import RECORDING_LINE

pytestmark = pytest.mark.slow

OTHER = 0x5EC0DD00
TOLERANT = (
    "safety.e2e_failure_limit=1000000",
    "safety.overrun_limit=1000000",
    "safety.laser_timeout_cycles=2000",
    "safety.plant_heartbeat_timeout_cycles=2000",
    "safety.converter_heartbeat_timeout_cycles=2000",
)
"""Watchdogs relaxed: on the shared 2-core machine the plant loses real time, which the
defaults rightly treat as a sick rig. The second-controller watchdog is not relaxed (it
has no threshold) and comes first among the causes (rig/daemon/safety.py)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _plant(
    channel: str, connect: list[int], rec: Path
) -> tuple[subprocess.Popen[str], Callable[[], tuple[str, str]]]:
    """``rig plant`` connecting to ``connect`` (the first given as the bus's listen
    endpoint, the others as its connect endpoints: mirrored, the plant connects to all)."""
    eps = [f'"tls/127.0.0.1:{p}"' for p in connect]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "roller_rig.rig.cli",
            "plant",
            "--quiet",
            "--duration",
            "120",
            "--set",
            f'bus.channel="{channel}"',
            "--set",
            f"bus.zenoh.listen=[{eps[0]}]",
            "--set",
            f"bus.zenoh.connect=[{', '.join(eps[1:])}]",
            "--set",
            f'recorder.directory="{rec}"',
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def end() -> tuple[str, str]:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                return proc.communicate(timeout=20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
        return proc.communicate(timeout=20.0)

    return proc, end


def _recording(out: str) -> Path:
    lines = [ln for ln in out.splitlines() if ln.startswith(RECORDING_LINE)]
    assert lines, out
    return Path(lines[0][len(RECORDING_LINE) :])


class Sender:
    """A controller of its own in this process: a RigCanInterface in its own zenoh
    session, driven by a thread at about 1 kHz (read, then heartbeat and torque)."""

    def __init__(self, cfg: BusConfig, instance: int | None = None) -> None:
        self.iface = RigCanInterface(cfg, instance=instance)
        self.iface.configure()
        self.iface.activate(0.0)
        self.state = CtrlState.READY
        self.command = TorqueCommand(0.0, 0.0)
        self.sending = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="second-controller")
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            t = time.monotonic() - t0
            self.iface.read(t, 1e-3)
            if self.sending:
                self.iface.set_heartbeat(self.state, 0)
                self.iface.write(t, 1e-3, self.command)
            time.sleep(1e-3)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)
        self.iface.cleanup()


def _bus(channel: str, listen: list[int], connect: list[int]) -> BusConfig:
    return from_table(
        BusConfig,
        {
            "interface": "zenoh",
            "channel": channel,
            "zenoh": {
                "listen": [f"tls/127.0.0.1:{p}" for p in listen],
                "connect": [f"tls/127.0.0.1:{p}" for p in connect],
            },
        },
        "test [bus]",
    )


def _daemon(channel: str, port: int) -> Daemon:
    """The daemon in this process, listening on the bus at ``port``, not recording."""
    cfg = load_rig_config(
        overrides=(
            f'bus.channel="{channel}"',
            f'bus.zenoh.listen=["tls/127.0.0.1:{port}"]',
            "recorder.enabled=false",
            *TOLERANT,
        )
    )
    return Daemon(cfg, apply_rt=False)


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"ca{uuid.uuid4().hex[:10]}"


def test_two_controllers_one_plant(tmp_path: Path, channel: str) -> None:
    port_a, port_b = _free_port(), _free_port()
    daemon = _daemon(channel, port_a)
    second: Sender | None = None
    proc = None
    end: Callable[[], tuple[str, str]] | None = None
    out = err = ""
    try:
        daemon.start()
        second = Sender(_bus(channel, [port_b], [port_a]), instance=OTHER)
        proc, end = _plant(channel, [port_a, port_b], tmp_path)
        iface = daemon.iface
        own = iface.instance
        assert _wait(lambda: daemon.state() is State.READY, 60.0), daemon.status()
        cmd = daemon.submit(Request.ENABLE)
        assert _wait(lambda: cmd.result is not None, 5.0) and cmd.result and cmd.result.accepted
        enabled = int(ConverterState.ENABLED)
        assert _wait(lambda: iface.conv_state == [enabled] * 4, 20.0), iface.conv_state
        assert daemon.state() is State.RUNNING and not daemon.status()["telemetry"]["fault"]

        # the second controller: RUNNING heartbeats, 5 N m, its own id and counters
        second.state = CtrlState.RUNNING
        second.command = TorqueCommand(5.0, 5.0)
        second.sending = True
        fault = f"second controller on the bus: instance 0x{OTHER:08X} beside 0x{own:08X}"
        assert _wait(lambda: daemon.state() is State.FAULT, 20.0), daemon.status()
        # Over zenoh the access control lets a daemon exchange frames with the gateway
        # only, so the first daemon never hears the second (docs/security.md): it faults
        # on the converters' FAULT, and the plant names the second controller (below).
        # On a CAN bus the daemon names it itself (tests/test_ctrl_authority.py).
        assert str(daemon.status()["telemetry"]["fault"]) in (fault, "converter fault")
        # the plant: converters FAULT, torque zero, PLANT_STATUS FAULT, while the second
        # still sends 5 N m
        faulted = int(ConverterState.FAULT)
        assert _wait(
            lambda: iface.conv_state == [faulted] * 4 and iface.plant_state == PlantState.FAULT,
            20.0,
        ), (iface.conv_state, iface.plant_state)
        assert _wait(lambda: iface.tau_act == [0.0] * 4, 5.0), iface.tau_act
        # (over zenoh neither daemon hears the other: the access control, above)
        assert proc.poll() is None, "rig plant exited"
    finally:
        if second is not None:
            second.close()
        daemon.stop()
        if end is not None:
            out, err = end()
    assert proc is not None and proc.returncode == 0, (out, err)
    assert f"warning: plant: {fault}; converters off" in err, err
    faults = logread.read_info(_recording(out)).faults
    assert any(
        m.data["code"] == "second_controller" and m.data["message"].startswith(fault)
        for m in faults
    ), [m.data for m in faults]


def test_a_diverging_model_is_reported_and_the_plant_runs_on(
    tmp_path: Path, channel: str
) -> None:
    port_a = _free_port()
    ctrl: Sender | None = None
    proc = None
    end: Callable[[], tuple[str, str]] | None = None
    out = err = ""
    try:
        ctrl = Sender(_bus(channel, [port_a], []))  # the controller listens, as the daemon
        proc, end = _plant(channel, [port_a], tmp_path)
        iface = ctrl.iface
        ctrl.command = TorqueCommand(5.0, 5.0)
        ctrl.sending = True  # READY heartbeats: the plant must see it not active first
        assert _wait(lambda: iface.laser is not None and iface.plant_state >= 0, 60.0)
        assert _wait(lambda: proc is not None and _obeys_ready(iface), 20.0)
        time.sleep(0.2)
        ctrl.state = CtrlState.RUNNING  # open loop: 5 N m, no feedback
        faulted = int(ConverterState.FAULT)
        assert _wait(
            lambda: iface.plant_state == PlantState.FAULT and iface.conv_state == [faulted] * 4,
            20.0,
        ), (iface.plant_state, iface.conv_state)
        # the plant keeps running and answering: fresh status and laser frames go on
        # (plain reads of the driver's counters; the sender thread owns the driver)
        laser_rx = iface.link.receivers[iface.codec.frame("LASER_F").frame_id]
        t_status = iface.plant_t
        n_laser = laser_rx.n_ok
        assert _wait(
            lambda: iface.plant_t > t_status + 0.5 and laser_rx.n_ok > n_laser + 100, 20.0
        ), (iface.plant_t, t_status, laser_rx.n_ok, n_laser)
        assert proc.poll() is None, "rig plant exited"
        assert iface.tau_act == [0.0] * 4
    finally:
        if ctrl is not None:
            ctrl.close()
        if end is not None:
            out, err = end()
    assert proc is not None and proc.returncode == 0, (out, err)
    assert "ValueError" not in err and "Traceback" not in err, err
    assert "warning: plant: plant model diverged at t = " in err, err
    assert "beyond its physical bounds" in err, err
    faults = logread.read_info(_recording(out)).faults
    assert any(m.data["code"] == "diverged" for m in faults), [m.data for m in faults]


def _obeys_ready(iface: RigCanInterface) -> bool:
    """The plant reports its converters READY: it hears the controller, not active."""
    return iface.conv_state == [int(ConverterState.READY)] * 4


def test_a_forged_torque_stream_after_the_daemon_is_gone_is_not_applied(
    tmp_path: Path, channel: str
) -> None:
    """The daemon runs the plant, then goes away; a forger takes its bus port (the
    plant reconnects to it) and sends valid 5 N m torque frames with RUNNING heartbeats
    of its own instance. The plant hears it (it becomes the controller heard) but does
    not apply its torque: it never said it was not active. The converters stay READY
    at zero torque and the model does not move."""
    port_a = _free_port()
    daemon = _daemon(channel, port_a)
    forger: Sender | None = None
    proc = None
    end: Callable[[], tuple[str, str]] | None = None
    out = err = ""
    try:
        daemon.start()
        proc, end = _plant(channel, [port_a], tmp_path)
        iface = daemon.iface
        assert _wait(lambda: daemon.state() is State.READY, 60.0), daemon.status()
        cmd = daemon.submit(Request.ENABLE)
        assert _wait(lambda: cmd.result is not None, 5.0) and cmd.result and cmd.result.accepted
        assert _wait(lambda: iface.conv_state == [int(ConverterState.ENABLED)] * 4, 20.0)
        daemon.stop()  # the daemon is gone; its port is free
        forger = Sender(_bus(channel, [port_a], []), instance=OTHER)
        forger.state = CtrlState.RUNNING
        forger.command = TorqueCommand(5.0, 5.0)
        forger.sending = True
        f = forger.iface
        # the plant is back on the bus (its frames reach the forger) ...
        assert _wait(lambda: f.plant_state >= 0 and f.conv_state[0] >= 0, 30.0)
        # ... and for 2 s of 5 N m frames its converters stay READY at zero torque
        ready = [int(ConverterState.READY)] * 4
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            assert f.conv_state == ready, f.conv_state
            assert f.tau_act == [0.0] * 4, f.tau_act
            time.sleep(0.01)
        assert f.plant_state == PlantState.RUNNING or f.plant_state == PlantState.DEGRADED
        # unpowered, the bridges drift slowly (the model's unstable real mode); 5 N m
        # applied would yaw them past 50 mrad within 0.1 s
        laser = f.laser
        assert laser is not None and abs(laser.y_f) < 1e-3 and abs(laser.psi_f) < 5e-3, laser
        assert proc.poll() is None
    finally:
        if forger is not None:
            forger.close()
        daemon.stop()
        if end is not None:
            out, err = end()
    assert proc is not None and proc.returncode == 0, (out, err)
    assert "diverged" not in err, err
    # the plant did receive the forged frames: its newest valid command was 5 N m on
    # many cycles, and not one of them was applied
    tq = logread.load_topic(_recording(out), "/plant/torque")
    forged = tq["cmd_fr"] == 5.0
    assert forged.sum() > 500, int(forged.sum())
    assert (tq["tau_fr"][forged] == 0.0).all() and not tq["fresh"][forged].any()
