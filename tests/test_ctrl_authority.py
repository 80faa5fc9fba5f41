"""The plant and its converters obey only their controller; the plant survives a
diverging model (drivers/can_plant.py, rig/sim/simulator.py, drivers/can_rig.py,
rig/daemon/safety.py).

In process on python-can's virtual bus, every cycle stepped by hand (t = k * 1 ms), so
the counts are exact. The controller is drivers/can_rig.py's RigCanInterface; a second
controller is a second RigCanInterface on the same bus (its own instance id and
counters), or raw frames from an E2ESender. The daemon test runs the daemon's real
cycle (rig/daemon/cycle.py) against the plant simulator. The real-process tests over
zenoh are in tests/test_ctrl_authority_zenoh.py.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from roller_rig.drivers.can_plant import ControllerWatch
from roller_rig.drivers.can_rig import (
    ConverterState,
    CtrlState,
    PlantState,
    RigCanInterface,
)
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.e2e import E2ESender
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.daemon.config import load_rig_config
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.signals import TorqueCommand
from roller_rig.rig.sim.faults import Fault, FaultKind
from roller_rig.rig.sim.simulator import PlantSimConfig, PlantSimulator, load_setup

CODEC = Codec.from_file()
DT = 1e-3
OWN = 0x0000A11C
OTHER = 0x0000B0B0
QUIET = (
    "plant_sim.sensor.noise_y=0.0",
    "plant_sim.sensor.noise_psi=0.0",
    "plant_sim.sensor.latency_samples=0",
)


class Bench:
    """A plant simulator, its controller and a raw sender on one virtual bus."""

    def __init__(self, *overrides: str, record: Path | None = None) -> None:
        self.channel = f"ca-{uuid.uuid4().hex}"
        base = [
            'bus.interface="virtual"',
            f'bus.channel="{self.channel}"',
            f"recorder.enabled={'true' if record else 'false'}",
            *([f'recorder.directory="{record}"'] if record else []),
        ]
        self.sim = PlantSimulator(load_setup(overrides=[*base, *overrides]), codec=CODEC)
        self.ctrl = self.controller(OWN)
        self.raw = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.hb = E2ESender(CODEC.frame("CTRL_HEARTBEAT"))
        self.tq = E2ESender(CODEC.frame("TORQUE_CMD"))
        self.k = 0
        self.sim.open()

    def controller(self, instance: int) -> RigCanInterface:
        c = RigCanInterface(
            BusConfig(interface="virtual", channel=self.channel), CODEC, instance=instance
        )
        c.configure()
        c.activate(0.0)
        return c

    def close(self) -> None:
        self.sim.close()
        self.ctrl.cleanup()
        self.raw.shutdown()

    @property
    def t(self) -> float:
        return self.k * DT

    def step(
        self,
        n: int = 1,
        state: CtrlState | None = None,
        command: TorqueCommand | None = None,
        others: tuple[tuple[RigCanInterface, CtrlState, TorqueCommand], ...] = (),
    ) -> None:
        """n cycles: the controller sends ``command`` with heartbeat ``state`` (nothing
        if ``state`` is None), each of ``others`` its own; then the plant's cycle."""
        for _ in range(n):
            t = self.t
            if state is not None:
                self.ctrl.set_heartbeat(state, 0)
                self.ctrl.write(t, DT, command or TorqueCommand(0.0, 0.0))
            for c, st, cmd in others:
                c.set_heartbeat(st, 0)
                c.write(t, DT, cmd)
            self.sim.read(t, DT)
            self.sim.update(t, DT)
            self.sim.write(t, DT)
            self.ctrl.read(t, DT)
            for c, _, _ in others:
                c.read(t, DT)
            self.k += 1

    def arm(self, command: TorqueCommand) -> None:
        """READY heartbeats for 40 ms (the plant sees the controller not active), then
        RUNNING until the torque is applied."""
        self.step(40, CtrlState.READY, command)
        self.step(11, CtrlState.RUNNING, command)
        assert self.sim.obeyed and self.sim.conv_state == [ConverterState.ENABLED] * 4

    def raw_torque(self, values: list[float]) -> None:
        f = CODEC.frame("TORQUE_CMD")
        buf = bytearray(f.length)
        self.tq.encode_into(buf, values)
        self.raw.send(can.Message(arbitration_id=f.frame_id, data=buf, is_extended_id=False))

    def raw_heartbeat(self, state: CtrlState, instance: int) -> None:
        f = CODEC.frame("CTRL_HEARTBEAT")
        buf = bytearray(f.length)
        self.hb.encode_into(buf, [float(state), 0.0, float(instance)])
        self.raw.send(can.Message(arbitration_id=f.frame_id, data=buf, is_extended_id=False))


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench(*QUIET)
    try:
        yield b
    finally:
        b.close()


# -- the heartbeat gates the torque ------------------------------------------------------


def test_torque_frames_without_a_heartbeat_are_not_applied(bench: Bench) -> None:
    for _ in range(200):  # valid counters and CRCs, 5 N m, no heartbeat at all
        bench.raw_torque([5.0, -5.0, 5.0, -5.0])
        bench.step()
    assert bench.sim.iface.torque_frames == 199  # received and valid (the first syncs)
    assert bench.sim.tau_act == [0.0] * 4 and bench.sim.tau_applied == (0.0, 0.0)
    assert bench.sim.conv_state == [ConverterState.READY] * 4
    assert not bench.sim.obeyed and bench.sim.status().controller_instance == -1


def test_a_heartbeat_that_is_not_active_gets_no_torque(bench: Bench) -> None:
    cmd = TorqueCommand(2.0, -1.0)
    bench.step(200, CtrlState.READY, cmd)
    assert bench.sim.iface.ctrl_state == CtrlState.READY
    assert bench.sim.iface.ctrl_instance == OWN
    assert bench.sim.tau_act == [0.0] * 4 and bench.sim.conv_state == [ConverterState.READY] * 4
    bench.step(11, CtrlState.RUNNING, cmd)
    assert bench.sim.tau_act == pytest.approx([2.0, -2.0, -1.0, 1.0])
    assert bench.sim.status().controller_obeyed


@pytest.mark.parametrize("stop", [CtrlState.ESTOP, CtrlState.FAULT, CtrlState.DISABLED])
def test_a_heartbeat_leaving_running_zeroes_the_torque_at_once(stop: CtrlState) -> None:
    # a slow converter lag, to show the zero does not go through it
    b = Bench(*QUIET, "plant_sim.converter.lag_s=0.01")
    try:
        cmd = TorqueCommand(0.2, 0.1)
        b.step(40, CtrlState.READY, cmd)
        b.step(100, CtrlState.RUNNING, cmd)  # 10 lag time constants
        assert b.sim.tau_act[0] == pytest.approx(0.2, rel=1e-3)
        while b.k % 10:  # up to the next heartbeat, which carries the new state
            b.step(1, CtrlState.RUNNING, cmd)
        b.step(1, stop, cmd)  # the torque frames still say 2 N m
        assert b.sim.iface.ctrl_state == stop
        assert b.sim.tau_act == [0.0] * 4 and b.sim.tau_applied == (0.0, 0.0)
        assert b.sim.conv_state == [ConverterState.READY] * 4
    finally:
        b.close()


def test_a_lost_heartbeat_zeroes_the_torque_after_its_timeout(bench: Bench) -> None:
    bench.arm(TorqueCommand(1.0, 1.0))
    last_hb = bench.sim.iface.heartbeat_t
    assert last_hb is not None
    for _ in range(200):  # torque frames go on, the heartbeat stops
        bench.raw_torque([1.0, -1.0, 1.0, -1.0])
        bench.step()
        if bench.sim.tau_act == [0.0] * 4:
            break
    # 50 ms (heartbeat_timeout_s) after the newest valid heartbeat: zero
    assert bench.t - DT - last_hb == pytest.approx(0.051, abs=1e-9)
    assert bench.sim.conv_state == [ConverterState.CMD_TIMEOUT] * 4


def test_a_controller_must_be_seen_not_active_before_it_is_obeyed(bench: Bench) -> None:
    """A sender whose heartbeats say RUNNING from the start (a forger's replay) is heard
    but not obeyed, until it says READY."""
    for _ in range(300):
        if bench.k % 10 == 0:
            bench.raw_heartbeat(CtrlState.RUNNING, OTHER)
        bench.raw_torque([5.0, -5.0, 5.0, -5.0])
        bench.step()
    iface = bench.sim.iface
    assert iface.ctrl_instance == OTHER and iface.ctrl_state == CtrlState.RUNNING
    assert not iface.armed and bench.sim.tau_act == [0.0] * 4
    for st in (CtrlState.READY, CtrlState.READY, CtrlState.RUNNING):
        bench.raw_heartbeat(st, OTHER)
        bench.raw_torque([1.0, -1.0, 1.0, -1.0])
        bench.step()
    assert bench.sim.tau_act == pytest.approx([1.0, -1.0, 1.0, -1.0])


def test_a_new_instance_takes_over_only_after_the_owner_went_silent(bench: Bench) -> None:
    bench.arm(TorqueCommand(0.5, 0.5))
    bench.step(60)  # the daemon is gone: nothing for 60 ms > heartbeat_timeout_s
    assert bench.sim.tau_act == [0.0] * 4
    new = bench.controller(0x0000C0DE)
    try:
        bench.step(40, others=((new, CtrlState.READY, TorqueCommand(0.0, 0.0)),))
        assert bench.sim.iface.ctrl_instance == 0x0000C0DE and bench.sim.iface.takeovers == 2
        assert not bench.sim.status().fault
        bench.step(11, others=((new, CtrlState.RUNNING, TorqueCommand(0.7, 0.0)),))
        assert bench.sim.tau_act == pytest.approx([0.7, -0.7, 0.0, 0.0])
    finally:
        new.cleanup()


# -- a second controller -----------------------------------------------------------------


def test_a_second_instance_faults_the_plant_and_is_named(tmp_path: Path) -> None:
    b = Bench(*QUIET, record=tmp_path)
    second = b.controller(OTHER)
    try:
        cmd = TorqueCommand(0.1, 0.1)
        b.arm(cmd)
        b.step(30, CtrlState.RUNNING, cmd, ((second, CtrlState.RUNNING, TorqueCommand(5.0, 5.0)),))
        text = f"second controller on the bus: instance 0x{OTHER:08X} beside 0x{OWN:08X}"
        st = b.sim.status()
        assert st.fault == text and st.plant_state == PlantState.FAULT
        assert b.sim.tau_act == [0.0] * 4 and b.sim.conv_state == [ConverterState.FAULT] * 4
        assert not st.controller_obeyed and st.controller_instance == OWN
        assert list(b.sim.alarms) == [f"{text}; converters off"]
        # the controller sees it in the plant's frames: converters FAULT, plant FAULT
        h = b.ctrl.health(b.t)
        assert h.converter_state == (ConverterState.FAULT,) * 4
        assert h.plant_state == PlantState.FAULT
        assert b.ctrl.tau_act == [0.0] * 4
        # ... and the second controller's frames themselves (a bus never echoes a
        # sender's own): both controllers see each other
        assert h.foreign_frames > 0 and h.foreign_instance == OTHER
        assert second.health(b.t).foreign_instance == OWN
        # the second goes away; the fault holds while the owner runs, clears 1 s after
        # the last sign of the second once the owner says READY (operator reset)
        b.step(1500, CtrlState.RUNNING, cmd)
        assert b.sim.status().fault == text
        b.step(30, CtrlState.READY, cmd)
        assert b.sim.status().fault == "" and b.sim.iface.armed
        b.step(11, CtrlState.RUNNING, cmd)
        assert b.sim.tau_act == pytest.approx([0.1, -0.1, 0.1, -0.1])
    finally:
        second.cleanup()
        b.close()
    path = Path(b.sim.recorder.status().path)
    codes = [(m.data["code"], m.data["message"]) for m in logread.read_info(path).faults]
    assert ("second_controller", f"{text}; converters off") in codes
    assert any(c == "second_controller_ended" for c, _ in codes)


def test_interleaved_counters_fault_the_plant_without_a_second_id(bench: Bench) -> None:
    """A second sender that replays the controller's torque frames with its own
    counters, and sends no heartbeat: only the counters show it."""
    cmd = TorqueCommand(1.0, 1.0)
    bench.arm(cmd)
    errors_before = bench.sim.iface.counter_errors
    for _ in range(30):
        bench.raw_torque([1.0, -1.0, 1.0, -1.0])
        bench.step(1, CtrlState.RUNNING, cmd)
    st = bench.sim.status()
    assert st.fault.startswith("second controller on the bus: 10 counter errors of TORQUE_CMD"), st
    assert f"obeyed instance 0x{OWN:08X}" in st.fault
    assert bench.sim.iface.counter_errors - errors_before >= 10
    assert bench.sim.tau_act == [0.0] * 4 and bench.sim.conv_state == [ConverterState.FAULT] * 4


def test_one_lost_frame_now_and_then_is_not_a_second_controller(bench: Bench) -> None:
    cmd = TorqueCommand(0.0, 0.0)
    bench.arm(cmd)
    sender = bench.ctrl.link.senders["TORQUE_CMD"]
    before = bench.sim.iface.counter_errors  # the SYNC of each stream's first frame
    for _ in range(20):  # a jump of 5 counters every 50 ms: one SEQUENCE error each
        sender.counter = (sender.counter + 4) & 0x0F
        bench.step(50, CtrlState.RUNNING, cmd)
    assert bench.sim.iface.counter_errors - before == 20
    assert bench.sim.status().fault == "" and bench.sim.obeyed


def test_the_daemon_faults_on_a_second_controller() -> None:
    """The daemon's real cycle against the plant simulator, and a second controller
    (its own instance id and counters) on the same bus."""
    channel = f"cd-{uuid.uuid4().hex}"
    cfg = load_rig_config(
        overrides=('bus.interface="virtual"', f'bus.channel="{channel}"', "recorder.enabled=false")
    )
    sim = PlantSimulator(
        load_setup(
            overrides=[
                'bus.interface="virtual"',
                f'bus.channel="{channel}"',
                "recorder.enabled=false",
            ]  # with the laser noise: the daemon's stuck-sensor watchdog sees live lasers
        ),
        codec=CODEC,
    )
    sim.open()
    t_now = [0.0]

    def plant(t: float, dt: float) -> None:
        sim.read(t, dt)
        sim.update(t, dt)
        sim.write(t, dt)
        t_now[0] = t

    daemon = Daemon(cfg, sim=plant, apply_rt=False)
    daemon.start(run_loop=False)
    other = RigCanInterface(BusConfig(interface="virtual", channel=channel), CODEC, instance=OTHER)
    other.configure()
    other.activate(0.0)
    c = daemon.cycle
    k = 0

    def cycle(n: int, second: bool = False) -> None:
        nonlocal k
        for _ in range(n):
            t = k * DT
            if second:
                other.set_heartbeat(CtrlState.RUNNING, 0)
                other.write(t, DT, TorqueCommand(5.0, 5.0))
            c.read(t, DT)
            c.update(t, DT)
            c.write(t, DT)
            k += 1

    try:
        cycle(300)
        assert daemon.state() is State.READY
        daemon.submit(Request.ENABLE)
        cycle(300)
        assert daemon.state() is State.RUNNING and sim.obeyed
        cycle(20, second=True)
        own = daemon.iface.instance
        out = c.safety_out
        assert out is not None and out.state is State.FAULT
        assert out.fault.startswith(
            f"second controller on the bus: instance 0x{OTHER:08X} beside 0x{own:08X}"
        ), out.fault
        assert daemon.status()["telemetry"]["fault"] == out.fault
        assert sim.status().fault == (
            f"second controller on the bus: instance 0x{OTHER:08X} beside 0x{own:08X}"
        )
        assert sim.tau_act == [0.0] * 4
        # a reset is refused while the other controller sends ...
        cmd = daemon.submit(Request.RESET)
        cycle(5, second=True)
        assert cmd.result is not None and not cmd.result.accepted
        assert "second controller on the bus" in cmd.result.reason
        # ... and accepted once its frames have left the window (1 s)
        cycle(1100)
        cmd = daemon.submit(Request.RESET)
        cycle(5)
        assert cmd.result is not None and cmd.result.accepted, cmd.result
    finally:
        other.cleanup()
        daemon.stop()
        sim.close()


# -- a diverging model -------------------------------------------------------------------


def test_a_nan_state_is_reported_and_the_plant_runs_on(tmp_path: Path) -> None:
    b = Bench(*QUIET, record=tmp_path)
    try:
        cmd = TorqueCommand(0.5, 0.5)
        b.arm(cmd)
        b.sim.x[4] = math.nan  # as if the integrator had blown up
        b.step(1, CtrlState.RUNNING, cmd)
        st = b.sim.status()
        assert st.fault.startswith("plant model diverged at t = ")
        assert "the model state is not finite (y_f, y_r, psi_f, psi_r, dy_f" in st.fault
        assert "model reset to equilibrium; converters off" in st.fault
        assert all(math.isfinite(v) for v in st.x)
        b.step(100, CtrlState.RUNNING, cmd)  # no ValueError; frames go on
        assert b.sim.tau_act == [0.0] * 4 and b.sim.conv_state == [ConverterState.FAULT] * 4
        h = b.ctrl.health(b.t)
        assert h.plant_state == PlantState.FAULT and h.plant_heartbeat_age < 0.011
        assert not h.laser_stale and h.e2e_errors == 0
        assert b.ctrl.laser is not None
        assert b.sim.model_faults == 1 and len(b.sim.alarms) == 1
        # clear (the fault port's "clear") resets the model and the fault
        b.sim.inject(Fault(None, FaultKind.CLEAR))
        b.step(1, CtrlState.READY, cmd)
        assert b.sim.status().fault == ""
        b.step(40, CtrlState.READY, cmd)
        b.step(11, CtrlState.RUNNING, cmd)
        assert b.sim.obeyed
    finally:
        b.close()
    info = logread.read_info(Path(b.sim.recorder.status().path))
    codes = [m.data["code"] for m in info.faults]
    assert "diverged" in codes and "diverged_ended" in codes


def test_a_constant_5_nm_diverges_the_model_and_the_plant_goes_safe(bench: Bench) -> None:
    """Open loop (no feedback), 5 N m on both bridges: the bridges yaw past the model's
    bound within about 0.1 s; the plant holds the model and switches the converters off."""
    cmd = TorqueCommand(5.0, 5.0)
    bench.step(40, CtrlState.READY, cmd)
    for _ in range(2000):
        bench.step(1, CtrlState.RUNNING, cmd)
        if bench.sim.model_fault:
            break
    fault = bench.sim.model_fault
    assert "beyond its physical bounds" in fault and "mrad > 50.00 mrad" in fault, fault
    held = list(bench.sim.x)
    bench.step(200, CtrlState.RUNNING, cmd)
    assert list(bench.sim.x) == held  # held, not integrated on
    assert bench.sim.tau_act == [0.0] * 4
    h = bench.ctrl.health(bench.t)
    assert h.converter_state == (ConverterState.FAULT,) * 4 and h.plant_state == PlantState.FAULT
    assert max(abs(v) for v in held[:2]) <= 0.01 + 1e-12 or max(abs(v) for v in held[2:4]) > 0.05


# -- configuration -----------------------------------------------------------------------


def test_the_fault_port_is_off_unless_configured() -> None:
    assert PlantSimConfig().command.enabled is False
    assert load_setup().sim.command.enabled is False
    assert load_setup(overrides=["plant_sim.command.enabled=true"]).sim.command.enabled


def test_controller_watch_limits_are_checked() -> None:
    with pytest.raises(ValueError, match="heartbeat_timeout_s must be > 0 s"):
        ControllerWatch(heartbeat_timeout_s=0.0)
    with pytest.raises(ValueError, match="counter_error_limit must be >= 1"):
        ControllerWatch(counter_error_limit=0)
    with pytest.raises(ValueError, match=r"controller instance must be in 1\.\."):
        RigCanInterface(BusConfig(interface="virtual"), CODEC, instance=0)
