"""Closed loop across two processes over zenoh on loopback.

The plant simulator runs as ``rig plant`` in a subprocess; this process runs the
controller: control/cascade.py ``step`` with the gains of config/control.toml, through
drivers/can_rig.py ``RigCanInterface`` and rig/runtime/loop.py at 1 kHz (RIG_CLOSED_LOOP_HZ
lowers the rate on a loaded machine; the controller's f_s follows it). The reference
steps by 2 mm on both bridges; both lateral displacements must be within 5 % of the
step from 1 s after it on. Then a fault sent over the plant's zenoh command session
must show at the controller. Free ports per test; the subprocess is always ended.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from typing import Any

import pytest

from roller_rig.control.cascade import RESET_STATE, CascadeState, load_controller_params, step
from roller_rig.drivers.can_rig import CtrlState, PlantState, RigCanInterface
from roller_rig.drivers.registry import BusConfig
from roller_rig.drivers.zenoh_session import ZenohSessionConfig, closing_session
from roller_rig.rig.config import from_table
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.runtime.rt import LoopConfig
from roller_rig.rig.signals import LateralReference, TorqueCommand
from roller_rig.rig.sim.faults import Fault, FaultKind, commander_grants, send_fault

STEP = 0.002
"""The reference step [m] (the paper's Figures 8 and 9)."""
RATE_HZ = float(os.environ.get("RIG_CLOSED_LOOP_HZ", "1000"))
SETTLE_AFTER = 1.0
"""Within 5 % of the step this long after it [s]."""
HOLD = 0.5
"""... and for this long after that [s]."""
SPIN_S = 50e-6
"""Busy-spin before each deadline, both loops [s]: a third of the default 150 us, so the
two 1 kHz loops leave more of the 2 cores to each other (timer slack is 1 us)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Controller:
    """The controller cycle: read lasers, cascade step, write torques; records y."""

    def __init__(self, iface: RigCanInterface, rate_hz: float) -> None:
        self.iface = iface
        self.p = load_controller_params().replace(f_s=rate_hz)
        self.state: CascadeState = RESET_STATE
        self.cmd = TorqueCommand(0.0, 0.0)
        self.t_enable: float | None = None
        self.t_step: float | None = None
        n = int((SETTLE_AFTER + HOLD + 1.0) * rate_hz) + 10
        self.rec_t = [0.0] * n
        self.rec_yf = [0.0] * n
        self.rec_yr = [0.0] * n
        self.n = 0
        self.done = threading.Event()
        self.zero = LateralReference(0.0, 0.0)
        self.ref = LateralReference(STEP, STEP)

    def read(self, t: float, dt: float) -> None:
        self.iface.read(t, dt)

    def update(self, t: float, dt: float) -> None:
        m = self.iface.laser
        if m is None:
            return
        if self.t_enable is None:
            self.t_enable = t + 0.2  # frames arrive: wait for both bridges to settle
            self.t_step = self.t_enable + 0.3
        assert self.t_step is not None
        enabled = t >= self.t_enable
        # the converters obey only a live heartbeat that says RUNNING, after READY
        self.iface.set_heartbeat(CtrlState.RUNNING if enabled else CtrlState.READY, 0)
        ref = self.ref if t >= self.t_step else self.zero
        self.state, out = step(self.p, self.state, m, ref, self.p.tau_max, enabled)
        self.cmd = out.command
        if t >= self.t_step - 0.1 and self.n < len(self.rec_t):
            k = self.n
            self.rec_t[k] = t - self.t_step
            self.rec_yf[k] = m.y_f
            self.rec_yr[k] = m.y_r
            self.n = k + 1
            if self.rec_t[k] >= SETTLE_AFTER + HOLD:
                self.done.set()

    def write(self, t: float, dt: float) -> None:
        self.iface.write(t, dt, self.cmd)


def _end(proc: subprocess.Popen[str]) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # rig plant stops its loop and closes its sessions
        try:
            return proc.communicate(timeout=15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.communicate(timeout=15.0)


@pytest.mark.slow
def test_two_process_closed_loop_tracks_a_2mm_step() -> None:
    bus_port, cmd_port = _free_port(), _free_port()
    channel = f"cl{uuid.uuid4().hex[:8]}"
    cfg = from_table(
        BusConfig,
        {
            "interface": "zenoh",
            "channel": channel,
            "zenoh": {"listen": [f"tls/127.0.0.1:{bus_port}"]},
        },
        "test [bus]",
    )
    iface = RigCanInterface(cfg)
    iface.configure()  # the controller listens; the plant connects (BusConfig.for_plant)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from rig.cli import main; sys.exit(main())",
            "plant",
            "--quiet",
            "--duration",
            "60",
            "--no-record",
            "--set",
            f'bus.channel="{channel}"',
            "--set",
            f'bus.zenoh.listen=["tls/127.0.0.1:{bus_port}"]',
            "--set",
            "plant_sim.command.enabled=true",
            "--set",
            f'plant_sim.command.zenoh.listen=["tls/127.0.0.1:{cmd_port}"]',
            "--set",
            f"loop.spin_s={SPIN_S}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out = err = ""
    loop: Loop | None = None
    thread: threading.Thread | None = None
    try:
        iface.activate(0.0)
        ctrl = Controller(iface, RATE_HZ)
        loop = Loop(
            ctrl,
            LoopConfig(rate_hz=RATE_HZ, switch_interval_s=1e-4, timer_slack_s=1e-6, spin_s=SPIN_S),
        )
        result: dict[str, Any] = {}

        def run() -> None:
            try:
                result["loop"] = loop.run() if loop is not None else None
            except BaseException as exc:  # shown by the assertion below
                result["error"] = exc

        thread = threading.Thread(target=run, name="controller-loop")
        thread.start()
        finished = ctrl.done.wait(60.0)
        assert proc.poll() is None, "rig plant exited early"
        assert finished, f"no step response recorded (laser seen: {iface.laser is not None})"

        # a fault over the plant's zenoh command session shows at the controller
        commander = ZenohSessionConfig(connect=(f"tls/127.0.0.1:{cmd_port}",), role="fault")
        with closing_session(commander, commander_grants(channel)) as s:
            deadline = time.monotonic() + 10.0
            answer = None
            while answer is None and time.monotonic() < deadline:
                try:
                    answer = send_fault(
                        s,
                        channel,
                        Fault(None, FaultKind.CORRUPT_CRC, 0.05, "LASER_F"),
                        timeout_s=1.0,
                    )
                except ConfigError as exc:
                    assert "no plant answered" in str(exc)
            assert answer is not None and answer.startswith("corrupt_crc LASER_F")
        time.sleep(0.3)
        loop.request_stop()
        thread.join(10.0)
        assert "error" not in result, result.get("error")
        health = iface.health(ctrl.rec_t[ctrl.n - 1] + (ctrl.t_step or 0.0))
    finally:
        if loop is not None:
            loop.request_stop()
        if thread is not None:
            thread.join(10.0)
        iface.cleanup()
        out, err = _end(proc)

    n = ctrl.n
    rec = list(zip(ctrl.rec_t[:n], ctrl.rec_yf[:n], ctrl.rec_yr[:n], strict=True))
    before = [(yf, yr) for t, yf, yr in rec if t < 0.0]
    assert before and all(abs(yf) < 0.1 * STEP and abs(yr) < 0.1 * STEP for yf, yr in before)
    late = [(t, yf, yr) for t, yf, yr in rec if t >= SETTLE_AFTER]
    assert len(late) >= 0.8 * HOLD * RATE_HZ, f"only {len(late)} samples after 1 s"
    worst = max(max(abs(yf - STEP), abs(yr - STEP)) for _, yf, yr in late)
    summary = (
        f"rate {RATE_HZ:g} Hz; worst |y - 2 mm| after {SETTLE_AFTER} s: "
        f"{worst * 1e6:.1f} um; plant stderr: {err[-2000:]}"
    )
    print(summary)
    assert worst <= 0.05 * STEP, summary
    # the link worked and the plant reported itself; the injected CRC fault was counted
    crc = dict(health.e2e)["LASER_F"].crc
    # 50 ms of corrupted LASER_F: up to 50 frames, fewer when the plant skips periods
    assert crc >= 10, f"LASER_F CRC errors {crc}; {summary}"
    assert health.plant_state in (PlantState.RUNNING, PlantState.DEGRADED)
    assert "plant: stopped after" in out, (out, err)
    assert proc.returncode == 0, (out, err)
