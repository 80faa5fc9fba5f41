"""The plant simulator (rig/plant_sim.py, rig/faults.py) on python-can's virtual bus.

Most tests step the simulator's cycle by hand (t = k * 1 ms), so they are exact and do
not depend on the machine's load; the controller side is drivers/can_rig.py's
RigCanInterface, as in the real set-up. The overrun test runs the real loop.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import statistics
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from roller_rig.drivers.can_rig import (
    ConverterState,
    CtrlState,
    LaserState,
    PlantState,
    RigCanInterface,
    RollerState,
)
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.e2e import E2ESender
from roller_rig.drivers.registry import BusConfig
from roller_rig.drivers.zenoh_session import ZenohSessionConfig, closing_session
from roller_rig.plant.integrate import Ros2
from roller_rig.plant.linear import STATE_NAMES
from roller_rig.plant.nonlinear import make_rhs
from roller_rig.rig.config import CONFIG_DIR
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.signals import TorqueCommand
from roller_rig.rig.sim.faults import (
    Fault,
    FaultKind,
    commander_grants,
    fault_from_json,
    fault_key,
    fault_to_json,
    load_scenario,
    parse_scenario,
    send_fault,
    status_key,
)
from roller_rig.rig.sim.simulator import PlantSimSetup, PlantSimulator, load_setup

CODEC = Codec.from_file()
DT = 1e-3
QUIET = [
    "plant_sim.sensor.noise_y=0.0",
    "plant_sim.sensor.noise_psi=0.0",
    "plant_sim.sensor.latency_samples=0",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _setup(*overrides: str, channel: str | None = None) -> PlantSimSetup:
    """Recording off unless an override turns it on (see _recorded)."""
    ch = channel or f"ps-{uuid.uuid4().hex}"
    base = [
        'bus.interface="virtual"',
        f'bus.channel="{ch}"',
        "plant_sim.command.enabled=false",
        "recorder.enabled=false",
    ]
    return load_setup(overrides=[*base, *overrides])


class Rig:
    """A simulator, the controller's interface and a raw listener on one virtual bus."""

    def __init__(self, setup: PlantSimSetup, scenario: Sequence[Fault] = ()) -> None:
        self.sim = PlantSimulator(setup, scenario=scenario, codec=CODEC)
        ch = setup.bus.channel
        self.ctrl = RigCanInterface(BusConfig(interface="virtual", channel=ch), CODEC)
        self.raw = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
        self.raw_frames: list[tuple[int, can.Message]] = []
        self.k = 0
        self.hb_state: CtrlState | None = None
        """The heartbeat state to send instead of READY-then-RUNNING (None)."""
        self.first_cmd_k: int | None = None
        self.sim.open()
        self.ctrl.configure()
        self.ctrl.activate(0.0)

    def close(self) -> None:
        self.sim.close()
        self.ctrl.cleanup()
        self.raw.shutdown()

    def step(self, n: int = 1, command: TorqueCommand | None = None) -> None:
        """n plant cycles; the controller sends ``command`` first (none if None).

        The controller's heartbeat (sent with the first command, then every 10 ms) says
        READY for the first three (the plant's E2E check uses the second, or the third
        when the first came after its timeout; the converters obey a controller only
        after they have seen it not active), then RUNNING
        (:attr:`hb_state` if set): the torque is applied from the :data:`ARM`-th
        cycle with a command on."""
        for _ in range(n):
            t = self.k * DT
            if command is not None:
                if self.hb_state is not None:
                    self.ctrl.set_heartbeat(self.hb_state, 0)
                else:
                    if self.first_cmd_k is None:
                        self.first_cmd_k = self.k
                    since = (self.k - self.first_cmd_k) * DT
                    ready = since < 3 * self.ctrl.heartbeat_period - DT / 2
                    self.ctrl.set_heartbeat(CtrlState.READY if ready else CtrlState.RUNNING, 0)
                self.ctrl.write(t, DT, command)
            self.sim.read(t, DT)
            self.sim.update(t, DT)
            self.sim.write(t, DT)
            self.ctrl.read(t, DT)
            while (m := self.raw.recv(timeout=0.0)) is not None:
                self.raw_frames.append((self.k, m))
            self.k += 1

    def counts(self, name: str) -> Any:
        return dict(self.ctrl.health(self.k * DT).e2e)[name]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(_setup())
    try:
        yield r
    finally:
        r.close()


def _make(*overrides: str, scenario: Sequence[Fault] = ()) -> Rig:
    return Rig(_setup(*overrides), scenario)


# -- frames and periods -----------------------------------------------------------------


def test_frames_on_the_wire_with_the_dbc_periods(rig: Rig) -> None:
    rig.step(1000)
    per_id: dict[int, list[int]] = {}
    for k, m in rig.raw_frames:
        if m.arbitration_id != CODEC.frame("TORQUE_CMD").frame_id:
            per_id.setdefault(m.arbitration_id, []).append(k)
    for name in (
        "LASER_F",
        "LASER_R",
        "MOTOR_FR",
        "MOTOR_FL",
        "MOTOR_RR",
        "MOTOR_RL",
        "ROLLER",
        "PLANT_STATUS",
    ):
        f = CODEC.frame(name)
        assert f.cycle_time is not None
        every = round(f.cycle_time / DT)
        ks = per_id[f.frame_id]
        assert len(ks) == 1000 // every, name
        assert {b - a for a, b in itertools.pairwise(ks)} == {every}, name
    h = rig.ctrl.health(rig.k * DT)
    assert h.e2e_errors == 0 and not h.laser_stale and not h.motor_stale
    assert h.plant_state == PlantState.RUNNING and not h.fault_injection_active
    m = rig.ctrl.motor_status()
    assert m.v_R == pytest.approx(2.0, abs=5e-4) and m.roller_state == RollerState.AT_SPEED
    r0 = rig.sim.params.r0
    assert m.omega == pytest.approx((-2.0 / r0,) * 4, abs=0.006)  # omega_ij < 0 for v_R > 0
    assert m.conv_state == (ConverterState.READY,) * 4  # no torque command yet


# -- converters -------------------------------------------------------------------------


def test_converter_timeout_zeroes_the_torque_after_n_ms() -> None:
    r = _make(*QUIET, "plant_sim.converter.cmd_timeout_s=0.02")
    try:
        r.step(50, TorqueCommand(1.0, -0.5))
        assert r.sim.tau_act == pytest.approx([1.0, -1.0, -0.5, 0.5])
        assert r.sim.tau_applied == pytest.approx((1.0, -0.5))
        assert r.sim.conv_state == [ConverterState.ENABLED] * 4
        last = r.sim.iface.torque_t
        assert last == pytest.approx(49 * DT)
        zero_at = None
        for _ in range(40):
            r.step()
            if zero_at is None and r.sim.tau_act == [0.0, 0.0, 0.0, 0.0]:
                zero_at = r.k - 1
        assert zero_at is not None
        # no frame for more than 20 ms: the first cycle with t - 49 ms > 20 ms is 70 ms
        assert zero_at == 70
        assert r.sim.conv_state == [ConverterState.CMD_TIMEOUT] * 4
        h = r.ctrl.health(r.k * DT)
        assert h.converter_state == (ConverterState.CMD_TIMEOUT,) * 4
        # commands again: enabled again
        r.step(5, TorqueCommand(0.5, 0.5))
        assert r.sim.conv_state == [ConverterState.ENABLED] * 4
        assert r.sim.tau_act == pytest.approx([0.5, -0.5, 0.5, -0.5])
    finally:
        r.close()


def _raw_torque(r: Rig, sender: E2ESender, values: list[float]) -> None:
    f = CODEC.frame("TORQUE_CMD")
    buf = bytearray(f.length)
    sender.encode_into(buf, values)
    r.raw.send(can.Message(arbitration_id=f.frame_id, data=buf, is_extended_id=False))


def _raw_heartbeat(r: Rig, sender: E2ESender, state: CtrlState, instance: int = 0x1234) -> None:
    f = CODEC.frame("CTRL_HEARTBEAT")
    buf = bytearray(f.length)
    sender.encode_into(buf, [float(state), 0.0, float(instance)])
    r.raw.send(can.Message(arbitration_id=f.frame_id, data=buf, is_extended_id=False))


def _arm_raw(r: Rig, sender: E2ESender, instance: int = 0x1234) -> None:
    """Raw heartbeats READY, READY, READY, RUNNING, one per cycle: the plant obeys the
    raw sender (its first heartbeat only synchronises the E2E check)."""
    for st in (CtrlState.READY, CtrlState.READY, CtrlState.READY, CtrlState.RUNNING):
        _raw_heartbeat(r, sender, st, instance)
        r.step()


ARM = 31
"""Cycles of Rig.step with a command until the plant obeys (heartbeats at 0, 10, 20,
30 ms: READY (synchronises), READY (arms), READY, RUNNING)."""


def test_asymmetric_commands_apply_what_each_motor_got() -> None:
    r = _make(*QUIET)
    try:
        _arm_raw(r, E2ESender(CODEC.frame("CTRL_HEARTBEAT")))
        sender = E2ESender(CODEC.frame("TORQUE_CMD"))
        for _ in range(5):
            _raw_torque(r, sender, [2.0, -1.0, 0.5, -0.5])
            r.step()
        assert r.sim.tau_act == pytest.approx([2.0, -1.0, 0.5, -0.5])
        assert r.sim.tau_applied == pytest.approx((1.5, 0.5))
        assert r.sim.asymmetric_cycles == 4  # the first frame only synchronised
        _raw_torque(r, sender, [1.0, -1.0, 0.5, -0.5])
        r.step()
        assert r.sim.asymmetric_cycles == 4
    finally:
        r.close()


def test_converter_lag_and_rate_limit() -> None:
    r = _make(*QUIET, "plant_sim.converter.lag_s=0.005")
    try:
        r.step(ARM, TorqueCommand(0.0, 0.0))
        r.step(5, TorqueCommand(2.0, 0.0))
        # first-order lag: 1 - exp(-5 ms / 5 ms) of the step after 5 periods
        assert r.sim.tau_act[0] == pytest.approx(2.0 * (1.0 - math.exp(-1.0)), rel=1e-9)
    finally:
        r.close()
    r = _make(*QUIET, "plant_sim.converter.rate_limit=500.0")
    try:
        r.step(ARM, TorqueCommand(0.0, 0.0))
        r.step(3, TorqueCommand(5.0, 0.0))
        assert r.sim.tau_act[0] == pytest.approx(1.5)  # 0.5 N m per 1 ms
        assert r.sim.tau_act[1] == pytest.approx(-1.5)
    finally:
        r.close()


# -- sensors ----------------------------------------------------------------------------


def _laser_series(r: Rig, n: int) -> tuple[list[float], list[float]]:
    ys, psis = [], []
    for _ in range(n):
        r.step()
        assert r.ctrl.laser is not None or r.k < 3
        if r.ctrl.laser is not None:
            ys.append(r.ctrl.laser.y_f)
            psis.append(r.ctrl.laser.psi_r)
    return ys, psis


def test_noise_statistics_at_the_dbc_resolution() -> None:
    r = _make("plant_sim.sensor.latency_samples=0")  # noise 1 um / 10 urad, DBC steps
    try:
        ys, psis = _laser_series(r, 3000)
    finally:
        r.close()
    n = len(ys)
    # rms = sqrt(sigma^2 + q^2 / 12): 1.04 um and 10.02 urad; 10 % is > 3 standard errors
    assert statistics.pstdev(ys) == pytest.approx(math.hypot(1e-6, 1e-6 / math.sqrt(12)), rel=0.1)
    assert statistics.pstdev(psis) == pytest.approx(
        math.hypot(10e-6, 2e-6 / math.sqrt(12)), rel=0.1
    )
    assert abs(statistics.fmean(ys)) < 4 * 1e-6 / math.sqrt(n)
    assert all(abs(y / 1e-6 - round(y / 1e-6)) < 1e-6 for y in ys)
    assert all(abs(p / 2e-6 - round(p / 2e-6)) < 1e-6 for p in psis)


def test_coarse_quantisation_and_its_floor() -> None:
    r = _make(
        "plant_sim.sensor.noise_y=3e-6",
        "plant_sim.sensor.quant_y=1e-5",
        "plant_sim.sensor.latency_samples=0",
    )
    try:
        ys, _ = _laser_series(r, 3000)
    finally:
        r.close()
    assert all(abs(y / 1e-5 - round(y / 1e-5)) < 1e-6 for y in ys)
    assert len(set(ys)) >= 3
    # q = 10 um > sigma = 3 um: not q^2/12 but the exact rms of round(n / q) q
    q, sig = 1e-5, 3e-6

    def p_level(k: int) -> float:
        def cdf(v: float) -> float:
            return 0.5 * (1.0 + math.erf(v / (sig * math.sqrt(2.0))))

        return cdf((k + 0.5) * q) - cdf((k - 0.5) * q)

    rms = math.sqrt(sum((k * q) ** 2 * p_level(k) for k in range(-5, 6)))
    assert rms == pytest.approx(3.09e-6, rel=0.01)
    assert statistics.pstdev(ys) == pytest.approx(rms, rel=0.1)
    with pytest.raises(ConfigError, match=r"quant_y.*finer than the DBC resolution"):
        PlantSimulator(_setup("plant_sim.sensor.quant_y=5e-7"), codec=CODEC)


def test_latency_delays_the_laser_by_k_samples() -> None:
    r = _make(*QUIET, "plant_sim.sensor.latency_samples=3")
    try:
        r.step(5)
        r.sim.x[0] = 1.0e-3  # the front bridge jumps 1 mm (between two cycles)
        seen = []
        for _ in range(6):
            r.step()
            seen.append(r.sim.laser_out[0])
        # the model samples it in the cycle after the jump; 3 samples later it is sent
        assert seen[:3] == [0.0, 0.0, 0.0]
        assert seen[3] == pytest.approx(1.0e-3, abs=5e-6)
    finally:
        r.close()


def test_laser_out_of_range_is_flagged_and_not_used() -> None:
    r = _make(*QUIET)
    try:
        r.step(5)
        assert r.ctrl.laser is not None
        r.sim.x[1] = 0.040  # rear bridge beyond the laser's 32 mm (config/rig.dbc)
        r.raw_frames.clear()
        r.step(3)
        assert r.sim.laser_state == [LaserState.OK, LaserState.OUT_OF_RANGE]
        rid = CODEC.frame("LASER_R").frame_id
        states = [
            CODEC.decode("LASER_R", m.data)[2] for _, m in r.raw_frames if m.arbitration_id == rid
        ]
        assert states and all(s == LaserState.OUT_OF_RANGE for s in states)
        assert r.ctrl.laser.y_r == 0.0  # the controller keeps the last OK value
        r.step(10)
        assert r.ctrl.health(r.k * DT).laser_cycles_r > 5
    finally:
        r.close()


# -- faults on the receiving side --------------------------------------------------------


def test_corrupted_crc_is_counted_by_the_controller_and_flagged() -> None:
    r = _make(scenario=[Fault(0.1, FaultKind.CORRUPT_CRC, 0.05, "LASER_F")])
    try:
        r.step(120)
        h = r.ctrl.health(r.k * DT)
        assert h.fault_injection_active  # PLANT_STATUS at 110 ms carries the flag
        assert h.laser_stale
        r.step(100)
        c = r.counts("LASER_F")
        assert c.crc == 50  # cycles 100..149
        assert r.counts("LASER_R").crc == 0
        h = r.ctrl.health(r.k * DT)
        assert not h.fault_injection_active and not h.laser_stale
        assert [e for _, e in r.sim.events] == [
            "applied: corrupt_crc LASER_F for 0.05 s at 0.1 s",
            "ended: corrupt_crc LASER_F",
        ]
    finally:
        r.close()


def test_frozen_counter_is_counted_as_repeated() -> None:
    r = _make(scenario=[Fault(0.05, FaultKind.FREEZE_COUNTER, 0.1, "MOTOR_FR")])
    try:
        r.step(120)
        c = r.counts("MOTOR_FR")
        assert c.repeated >= 6  # 60..110 ms: one valid then repeats every 10 ms
        assert r.ctrl.health(r.k * DT).motor_stale
        r.step(100)
        assert not r.ctrl.health(r.k * DT).motor_stale
        assert r.counts("MOTOR_FL").repeated == 0
    finally:
        r.close()


def test_dropped_frames_make_the_data_stale() -> None:
    r = _make(scenario=[Fault(0.1, FaultKind.DROP, 0.02, "LASER_R")])
    try:
        r.step(100)
        assert not r.ctrl.health(r.k * DT).laser_stale
        r.step(10)
        h = r.ctrl.health(r.k * DT)
        assert h.laser_stale and h.laser_cycles_r == 10
        r.step(20)
        h = r.ctrl.health(r.k * DT)
        assert not h.laser_stale
        c = r.counts("LASER_R")
        assert c.timeout == 1 and c.crc == 0
        rid = CODEC.frame("LASER_R").frame_id
        ks = [k for k, m in r.raw_frames if m.arbitration_id == rid]
        assert [k for k in range(130) if k not in ks] == list(range(100, 120))
    finally:
        r.close()


def test_stuck_sensor_holds_its_value() -> None:
    r = _make(
        "plant_sim.sensor.latency_samples=0",
        scenario=[Fault(0.05, FaultKind.STUCK_SENSOR, 0.05, "LASER_F")],
    )
    try:
        vals = []
        for _ in range(150):
            r.step()
            if r.ctrl.laser is not None:
                vals.append((r.k - 1, r.ctrl.laser.y_f, r.ctrl.laser.y_r))
        during = {y for k, y, _ in vals if 51 <= k < 100}
        assert len(during) == 1  # held (noise of 1 um would change it)
        assert len({y for k, y, _ in vals if 100 <= k}) > 3
        assert len({yr for k, _, yr in vals if 51 <= k < 100}) > 3  # rear unaffected
        assert r.counts("LASER_F").crc == 0  # a stuck sensor is a valid frame
    finally:
        r.close()


def test_error_burst_and_bus_off() -> None:
    r = _make(
        scenario=[Fault(0.01, FaultKind.ERROR_BURST, count=7), Fault(0.05, FaultKind.BUS_OFF, 0.03)]
    )
    try:
        r.step(30)
        h = r.ctrl.health(r.k * DT)
        assert h.error_frames == 7 and not h.bus_off
        r.step(30)
        h = r.ctrl.health(r.k * DT)
        assert h.bus_off and h.error_frames == 8
        r.step(30)
        h = r.ctrl.health(r.k * DT)
        assert not h.bus_off and h.error_frames == 9  # the "restarted" error frame at 80 ms
    finally:
        r.close()


def test_clear_ends_every_fault() -> None:
    r = _make(
        scenario=[
            Fault(0.01, FaultKind.DROP, 10.0, "LASER_F"),
            Fault(0.01, FaultKind.CORRUPT_CRC, 10.0, "LASER_R"),
            Fault(0.05, FaultKind.CLEAR),
        ]
    )
    try:
        r.step(40)
        assert r.sim.fault_active
        r.step(40)
        assert not r.sim.fault_active
        assert not r.sim.iface.sender("LASER_R").corrupt_crc
        h = r.ctrl.health(r.k * DT)
        assert not h.laser_stale and not h.fault_injection_active
    finally:
        r.close()


# -- real time: overruns ----------------------------------------------------------------


def test_skipped_periods_are_counted_not_simulated() -> None:
    r = _make(*QUIET, "plant_sim.degraded_hold_s=0.05")
    try:
        r.step(20)
        r.k += 5  # the loop skipped 5 deadlines
        r.step(20)
        s = r.sim.status()
        assert (s.overruns, s.lost_periods) == (1, 5)
        assert s.sim_time == pytest.approx(40 * DT)  # one nominal period per cycle run
        assert s.lost_time_s == pytest.approx(5 * DT)
        h = r.ctrl.health(r.k * DT)
        assert h.plant_state == PlantState.DEGRADED and h.plant_overruns == 1
        r.step(60)
        assert r.ctrl.health(r.k * DT).plant_state == PlantState.RUNNING
    finally:
        r.close()


def test_a_stalled_cycle_is_reported_as_overrun() -> None:
    """The real loop at 100 Hz (10 ms periods, so machine hiccups hardly overrun) with
    a 45 ms stall injected at 0.1 s."""
    setup = _setup(
        *QUIET, "loop.rate_hz=100.0", "loop.timer_slack_s=0.0", "loop.switch_interval_s=0.0"
    )
    sim = PlantSimulator(setup, scenario=[Fault(0.1, FaultKind.STALL, 0.045)], codec=CODEC)
    raw = can.Bus(interface="virtual", channel=setup.bus.channel, receive_own_messages=False)
    sim.open()
    try:
        res = sim.run(duration_s=0.4)
    finally:
        sim.close()
    frames = []
    while (m := raw.recv(timeout=0.0)) is not None:
        frames.append(m)
    raw.shutdown()
    assert res.overruns >= 1 and res.skipped >= 4
    assert sim.overruns == res.overruns and sim.lost_periods == res.skipped
    assert sim.sim_time == pytest.approx(sim.cycles * 0.01)
    sid = CODEC.frame("PLANT_STATUS").frame_id
    status = [CODEC.decode("PLANT_STATUS", m.data) for m in frames if m.arbitration_id == sid]
    assert status[-1][2] == PlantState.DEGRADED and status[-1][3] >= 1
    assert any(s[4] == 1 for s in status)  # the stall shows as an active injection


# -- ramp -------------------------------------------------------------------------------


def test_roller_ramp_keeps_wheel_speeds_continuous() -> None:
    r = _make(
        *QUIET,
        "plant_sim.roller.v_R_start=1.0",
        "plant_sim.roller.v_R=2.0",
        "plant_sim.roller.ramp_s=0.1",
        "plant_sim.roller.ramp_step=0.25",
    )
    try:
        assert r.sim.levels == pytest.approx((1.0, 1.25, 1.5, 1.75, 2.0))
        r0 = r.sim.params.r0
        omegas, speeds = [], []
        for _ in range(150):
            r.step()
            omegas.append(-r.sim.v_R / r0 + float(r.sim.x[8]))
            speeds.append(r.sim.v_R)
        assert speeds[0] == 1.0 and speeds[-1] == 2.0
        assert speeds == sorted(speeds)
        jumps = [abs(b - a) for a, b in itertools.pairwise(omegas)]
        assert max(jumps) < 0.2 * 0.25 / r0  # a level change of v_R is 2.7 rad/s
        assert omegas[-1] == pytest.approx(-2.0 / r0, abs=0.05)  # the wheels followed
        m = r.ctrl.motor_status()
        assert m.roller_state == RollerState.AT_SPEED and m.v_R == pytest.approx(2.0, abs=1e-3)
    finally:
        r.close()


# -- scenario files ---------------------------------------------------------------------


def test_example_scenarios_parse() -> None:
    files = sorted((CONFIG_DIR / "scenarios").glob("*.toml"))
    assert files
    for f in files:
        faults = load_scenario(f)
        assert faults and [x.at for x in faults] == sorted(x.at or 0.0 for x in faults)


def test_scenario_is_parsed_and_sorted(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text(
        '[[fault]]\nat = 2.0\nfault = "drop"\nframe = "ROLLER"\nduration = 0.1\n'
        '[[fault]]\nat = 0.5\nfault = "error_burst"\ncount = 3\n'
        '[[fault]]\nat = 1\nfault = "stuck_sensor"\nframe = "LASER_R"\nduration = 1\n'
    )
    faults = load_scenario(p)
    assert faults == (
        Fault(0.5, FaultKind.ERROR_BURST, 0.0, None, 3),
        Fault(1.0, FaultKind.STUCK_SENSOR, 1.0, "LASER_R"),
        Fault(2.0, FaultKind.DROP, 0.1, "ROLLER"),
    )


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ('at = 1\nfault = "explode"', r"fault #1: unknown fault 'explode'; known faults: drop"),
        ('fault = "drop"\nframe = "LASER_F"\nduration = 1', r"missing key 'at'"),
        ('at = 1\nframe = "LASER_F"', r"missing key 'fault'"),
        ('at = 1\nfault = "drop"\nduration = 1', r"'drop' needs 'frame' \(one of LASER_F"),
        (
            'at = 1\nfault = "drop"\nframe = "TORQUE_CMD"\nduration = 1',
            r"cannot act on frame 'TORQUE_CMD'",
        ),
        (
            'at = 1\nfault = "stuck_sensor"\nframe = "MOTOR_FR"\nduration = 1',
            r"takes one of LASER_F, LASER_R",
        ),
        ('at = 1\nfault = "corrupt_crc"\nframe = "LASER_F"', r"needs 'duration' > 0"),
        ('at = -1\nfault = "error_burst"', r"'at' = -1.0 s must be >= 0"),
        ('at = 1\nfault = "error_burst"\ncount = 0', r"'count' = 0 must be in 1..100"),
        (
            'at = 1\nfault = "drop"\nframe = "LASER_F"\nduration = 1\nspeed = 3',
            r"unknown key\(s\) 'speed'",
        ),
        ('at = "soon"\nfault = "error_burst"', r"'at' must be a finite number"),
        ('at = 1\nfault = "stall"\nduration = 5', r"longer than the 1.0 s allowed"),
        ('at = 1\nfault = "bus_off"\nframe = "ROLLER"', r"'bus_off' takes no 'frame'"),
    ],
)
def test_bad_scenario_entries_are_refused(tmp_path: Path, entry: str, message: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(f"[[fault]]\n{entry}\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_scenario(p)
    assert str(p) in str(info.value)


def test_bad_scenario_documents_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no \[\[fault\]\] entries"):
        parse_scenario({}, "x")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) 'faults'"):
        parse_scenario({"faults": []}, "x")
    with pytest.raises(ConfigError, match="array of tables"):
        parse_scenario({"fault": {"at": 1}}, "x")
    p = tmp_path / "broken.toml"
    p.write_text("[[fault]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "missing.toml")


def test_fault_json_round_trip() -> None:
    for f in (
        Fault(None, FaultKind.DROP, 0.5, "LASER_F"),
        Fault(3.0, FaultKind.BUS_OFF),
        Fault(None, FaultKind.ERROR_BURST, count=5),
        Fault(None, FaultKind.CLEAR),
    ):
        assert fault_from_json(fault_to_json(f), "cmd") == f
    with pytest.raises(ConfigError, match="not valid JSON"):
        fault_from_json("{drop", "cmd")


def test_bad_setup_is_refused(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"section must be plant_sim, loop, files, recorder or bus"
    ):
        load_setup(overrides=["plant.x=1"])
    with pytest.raises(ConfigError, match=r"\[plant_sim\]\.sensor: unknown key"):
        load_setup(overrides=["plant_sim.sensor.gain=2"])
    with pytest.raises(ConfigError, match=r"'cmd_timeout_s' = 0.0 s is out of range"):
        load_setup(overrides=["plant_sim.converter.cmd_timeout_s=0.0"])
    p = tmp_path / "ps.toml"
    p.write_text("[plant_sim]\n[bus]\n")
    with pytest.raises(ConfigError, match=r"unknown table\(s\) 'bus'"):
        load_setup(p)


# -- recording ----------------------------------------------------------------------------

PLANT_TOPICS = {
    "/can/rx",
    "/can/tx",
    "/plant/state",
    "/plant/torque",
    "/plant/laser",
    "/plant/timing",
    "/plant/faults",
    "/rig/recorder/status",
}


def _recorded(tmp_path: Path, *overrides: str, scenario: Sequence[Fault] = ()) -> Rig:
    return Rig(
        _setup("recorder.enabled=true", f'recorder.directory="{tmp_path}"', *overrides), scenario
    )


def _run_recorded(r: Rig, n_idle: int, n_step: int, command: TorqueCommand) -> Path:
    """n_idle cycles without torque frames, n_step with ``command``; returns the file."""
    try:
        r.step(n_idle)
        r.step(n_step, command)
    finally:
        r.close()
    st = r.sim.recorder.status()
    assert st.state == "stopped" and st.error == ""
    return Path(st.path)


def test_plant_records_every_channel(tmp_path: Path) -> None:
    faults = [
        Fault(0.1, FaultKind.DROP, 0.02, "LASER_F"),
        Fault(0.15, FaultKind.ERROR_BURST, count=2),
    ]
    r = _recorded(tmp_path, scenario=faults)
    path = _run_recorded(r, 50, 250, TorqueCommand(0.2, -0.1))
    assert path.parent == tmp_path and path.name.endswith("-plant.mcap")
    info = logread.read_info(path)
    assert info.complete and info.drops == 0 and info.invalid == 0
    counts = {c.topic: c.count for c in info.channels}
    assert set(counts) == PLANT_TOPICS
    for topic in ("/plant/state", "/plant/torque", "/plant/laser", "/plant/timing"):
        assert counts[topic] == 300, topic  # one per cycle
    off = logread.epoch_offset_ns(info.metadata)  # log time: pushed stamp + epoch offset
    assert [(m.data["code"], m.log_time_ns - off) for m in info.faults] == [
        ("drop", 100_000_000),
        ("drop_ended", 120_000_000),
        ("error_burst", 150_000_000),
    ]
    units = {c.topic: c.schema for c in info.channels}["/plant/state"]["properties"]
    assert units["y_f"]["description"].endswith("[m]")
    assert units["dpsi_r"]["description"].endswith("[rad/s]")
    # the DBC and the resolved configuration travel inside the file
    assert logread.read_attachment(path, "rig.dbc").decode() == r.sim.setup.bus.dbc_path.read_text()
    doc = json.loads(logread.read_attachment(path, "config.json"))
    assert doc["plant_sim"]["sensor"]["latency_samples"] == 1
    assert doc["recorder"]["default_tag"] == "plant"
    assert doc["recorder"]["directory"] == str(tmp_path)
    assert doc["plant"]["name"] == r.sim.params.name
    assert doc["bus"]["channel"] == r.sim.setup.bus.channel
    assert f'recorder.directory="{tmp_path}"' in doc["setup"]["overrides"]
    # the injected error frames are among the frames sent
    errors = [f for f in logread.iter_frames(path, "/can/tx") if f.is_error]
    assert len(errors) == 2 and all(f.t_ns - off == 150_000_000 for f in errors)


def test_logged_state_follows_the_model_under_a_torque_step(tmp_path: Path) -> None:
    r = _recorded(tmp_path, *QUIET)
    path = _run_recorded(r, 50, 400, TorqueCommand(0.3, -0.2))
    tq = logread.load_topic(path, "/plant/torque")
    st = logread.load_topic(path, "/plant/state")
    off = logread.epoch_offset_ns(logread.read_info(path).metadata)
    assert (tq["t_ns"] - off == np.arange(450) * 1_000_000).all()
    assert (st["t_ns"] == tq["t_ns"]).all()
    # the converters: the newest valid torque frame from cycle 51 on (the first frame,
    # at cycle 50, only synchronises the E2E counter), applied once the heartbeat says
    # RUNNING (cycle 50 + ARM - 1: three READY heartbeats first; the first two only
    # synchronise, as the plant's E2E timeout passed before them), then what each motor got
    on = 50 + ARM - 1
    assert not tq["fresh"][:on].any() and tq["fresh"][on:].all()
    assert (tq["conv_state"][:on] == ConverterState.READY).all()
    assert (tq["conv_state"][on:] == ConverterState.ENABLED).all()
    assert tq["cmd_fr"][51:] == pytest.approx(0.3) and tq["cmd_fl"][51:] == pytest.approx(-0.3)
    assert tq["cmd_rr"][51:] == pytest.approx(-0.2) and tq["cmd_rl"][51:] == pytest.approx(0.2)
    assert (tq["tau_f"][:on] == 0.0).all() and tq["tau_f"][on:] == pytest.approx(0.3)
    assert tq["tau_r"][on:] == pytest.approx(-0.2)
    assert (tq["tau_f"] == 0.5 * (tq["tau_fr"] - tq["tau_fl"])).all()
    # the logged state is the model driven by the logged torques, step by step
    p = r.sim.params
    stepper = Ros2.about_equilibrium(make_rhs(p, 2.0), DT, 1)
    x = np.zeros(12)
    logged = np.column_stack([st[n] for n in STATE_NAMES])
    for k in range(450):
        x = stepper.step(x, (float(tq["tau_f"][k]), float(tq["tau_r"][k])))
        np.testing.assert_allclose(logged[k], x, rtol=0.0, atol=1e-12, err_msg=f"cycle {k}")
    assert logged[-1].tolist() == r.sim.x.tolist()
    assert st["t_sim"] == pytest.approx((np.arange(450) + 1) * DT)
    assert (st["v_R"] == 2.0).all()
    # and it moved: a positive tau_f pushes y_f one way, the opposite tau_r y_r the other
    assert (st["y_f"][:on] == 0.0).all()
    assert abs(st["y_f"][-1]) > 1e-5 and np.sign(st["y_f"][-1]) != np.sign(st["y_r"][-1])
    # without noise and latency the lasers show the state, quantised to the DBC step
    la = logread.load_topic(path, "/plant/laser")
    assert np.abs(la["y_f"] - st["y_f"]).max() <= 0.5e-6 + 1e-12
    assert np.abs(la["psi_r"] - st["psi_r"]).max() <= 1e-6 + 1e-12


def test_logged_can_frames_decode_to_the_logged_values(tmp_path: Path) -> None:
    """With the default noise and latency: LASER_F/R in /can/tx decode (with the DBC
    from the file) to the logged laser values of the same cycle, TORQUE_CMD in /can/rx
    to the logged commands (from the second frame: the first only synchronises the E2E
    counter and is recorded, before its check, but not used)."""
    r = _recorded(tmp_path, scenario=[Fault(0.2, FaultKind.DROP, 0.03, "LASER_R")])
    path = _run_recorded(r, 20, 280, TorqueCommand(0.25, 0.1))
    dbc = tmp_path / "from-log.dbc"
    dbc.write_bytes(logread.read_attachment(path, "rig.dbc"))
    codec = Codec.from_file(dbc)
    laser = logread.load_topic(path, "/plant/laser")
    st = logread.load_topic(path, "/plant/state")
    tq = logread.load_topic(path, "/plant/torque")
    row = {int(t): i for i, t in enumerate(laser["t_ns"])}
    n = {"f": 0, "r": 0}
    torque_frames = 0
    for f in logread.iter_frames(path):
        if f.is_error:
            continue
        name = codec.frame(f.can_id).name
        i = row[f.t_ns]
        if name in ("LASER_F", "LASER_R"):
            assert f.direction == "tx"
            b = name[-1].lower()
            d = codec.frame(name).decode_dict(f.data)
            assert laser[f"sent_{b}"][i]
            assert d[f"y_{b}"] == pytest.approx(laser[f"y_{b}"][i], abs=1e-12)
            assert d[f"psi_{b}"] == pytest.approx(laser[f"psi_{b}"][i], abs=1e-12)
            assert d[f"laser_state_{b}"] == laser[f"laser_state_{b}"][i]
            n[b] += 1
        elif name == "TORQUE_CMD":
            assert f.direction == "rx"
            d = codec.frame(name).decode_dict(f.data)
            for w in ("fr", "fl", "rr", "rl"):
                assert tq[f"cmd_{w}"][i] == (d[f"tau_{w}"] if torque_frames else 0.0)
            torque_frames += 1
    assert n == {"f": 300, "r": 270}
    assert n["f"] == laser["sent_f"].sum() and n["r"] == laser["sent_r"].sum()
    assert torque_frames == 280
    # noise and one sample of latency: the value sent at k is the state of k - 1
    err = laser["y_f"][1:] - st["y_f"][:-1]
    assert 0.3e-6 < np.std(err) < 3e-6 and np.abs(err).max() < 8e-6
    assert abs(st["y_f"][-1]) > 1e-5  # the torque moved the bridge beyond the noise


def test_recording_off_and_a_failed_start(tmp_path: Path) -> None:
    r = Rig(_setup(f'recorder.directory="{tmp_path}"'))  # _setup: recorder.enabled=false
    try:
        assert r.sim.iface.frame_tap is None
        r.step(20, TorqueCommand(0.1, 0.1))
        assert r.sim.recorder.status().state == "idle"
    finally:
        r.close()
    assert list(tmp_path.iterdir()) == []
    # a recording that cannot start leaves the plant running, and says why
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    r = _recorded(blocker)
    try:
        assert "cannot create" in r.sim.recorder_start_error
        r.step(20, TorqueCommand(0.1, 0.1))
        assert r.sim.cycles == 20 and r.ctrl.laser is not None
        assert r.sim.status().recorder.state == "failed"
    finally:
        r.close()


def test_bad_recorder_settings_are_refused(tmp_path: Path) -> None:
    bogus = r"\[recorder\] \(with overrides\): unknown key\(s\) 'bogus'"
    with pytest.raises(ConfigError, match=bogus):
        _setup("recorder.bogus=1")
    with pytest.raises(ConfigError, match=r"'queue_capacity' = 1 is out of range"):
        _setup("recorder.queue_capacity=1")
    p = tmp_path / "ps.toml"
    p.write_text("[plant_sim]\n[recorder]\nbogus_key = 1\n")
    with pytest.raises(ConfigError, match=rf"{p} \[recorder\]: unknown key\(s\) 'bogus_key'"):
        load_setup(p)
    shared = tmp_path / "rec.toml"
    shared.write_text("[recorder]\ndirectory = 'x'\nspeed = 2\n")
    with pytest.raises(ConfigError, match=r"rec.toml \[recorder\] with .*unknown key\(s\) 'speed'"):
        load_setup(overrides=[f'files.recorder="{shared}"'])
    shared.write_text("[recorders]\n")
    with pytest.raises(ConfigError, match=r"rec.toml: missing table \[recorder\]"):
        load_setup(overrides=[f'files.recorder="{shared}"'])
    with pytest.raises(ConfigError, match=r"\[files\]: unknown key\(s\) 'recorders'"):
        load_setup(overrides=['files.recorders="x.toml"'])
    # the plant's own keys replace the shared file's, overrides replace both
    shared.write_text("[recorder]\ndirectory = 'shared'\ndefault_tag = 'run'\n")
    s = load_setup(overrides=[f'files.recorder="{shared}"', "recorder.chunk_size=4096"])
    assert (s.recorder.directory, s.recorder.default_tag) == ("shared", "plant")
    assert s.recorder.chunk_size == 4096 and s.sources["recorder"] == str(shared)


def test_real_loop_recording_has_loop_times_and_the_lost_periods(tmp_path: Path) -> None:
    """The real loop at 100 Hz with a 45 ms stall at 0.1 s: log times are the loop's
    deadlines on the monotonic clock, and the lost periods show in /plant/timing."""
    setup = _setup(
        *QUIET,
        "loop.rate_hz=100.0",
        "loop.timer_slack_s=0.0",
        "loop.switch_interval_s=0.0",
        "recorder.enabled=true",
        f'recorder.directory="{tmp_path}"',
    )
    sim = PlantSimulator(setup, scenario=[Fault(0.1, FaultKind.STALL, 0.045)], codec=CODEC)
    before = time.monotonic_ns()
    sim.open()
    try:
        res = sim.run(duration_s=0.4)
    finally:
        sim.close()
    assert sim.loop is not None
    t0 = sim.loop.t0_ns
    path = Path(sim.recorder.status().path)
    tm = logread.load_topic(path, "/plant/timing")
    off = logread.epoch_offset_ns(logread.read_info(path).metadata)
    assert t0 > before and tm["t_ns"][0] - off == t0
    steps = np.diff(tm["t_ns"]) // 10_000_000
    assert (np.diff(tm["t_ns"]) % 10_000_000 == 0).all()
    assert int((steps - 1).sum()) == res.skipped == int(tm["skipped"].sum())
    assert (tm["skipped"][1:] == steps - 1).all()
    assert tm["lost_periods"][-1] == sim.lost_periods and tm["overruns"][-1] == sim.overruns
    assert tm["update"].max() > 0.04  # the stalled cycle's update phase, one cycle later
    assert tm["plant_state"][-1] == PlantState.DEGRADED
    assert len(tm["t_ns"]) == sim.cycles
    codes = [m.data["code"] for m in logread.read_info(path).faults]
    assert codes == ["stall"]


# -- commands over zenoh ----------------------------------------------------------------


def test_fault_commands_and_status_over_zenoh() -> None:
    port = _free_port()
    setup = _setup(
        "plant_sim.command.enabled=true", f'plant_sim.command.zenoh.listen=["tls/127.0.0.1:{port}"]'
    )
    r = Rig(setup)
    ch = setup.bus.channel
    try:
        client = ZenohSessionConfig(connect=(f"tls/127.0.0.1:{port}",), role="fault")
        with closing_session(client, commander_grants(ch)) as session:
            # the TLS link and the plant start-up on a loaded machine
            deadline = time.monotonic() + 30.0
            answer = None
            while answer is None and time.monotonic() < deadline:
                try:
                    answer = send_fault(
                        session, ch, Fault(None, FaultKind.DROP, 0.02, "LASER_F"), timeout_s=0.5
                    )
                except ConfigError as exc:
                    assert "no plant answered" in str(exc)
            assert answer == "drop LASER_F for 0.02 s now"
            replies = list(session.get(fault_key(ch), payload='{"fault": "explode"}', timeout=2.0))
            err = json.loads(replies[0].ok.payload.to_string())["error"]
            assert "unknown fault 'explode'; known faults: drop" in err
            session.put(fault_key(ch), json.dumps({"fault": "error_burst", "count": 2}))
            session.put(fault_key(ch), b"not json")
            deadline = time.monotonic() + 5.0
            while len(r.sim._commands) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            r.step(15)
            h = r.ctrl.health(r.k * DT)
            assert h.laser_stale and h.error_frames == 2
            assert r.sim.faults_applied == 2
            deadline = time.monotonic() + 5.0
            while r.sim.n_command_errors < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert r.sim.n_command_errors == 2
            assert "not valid JSON" in r.sim.command_errors[-1]
            replies = list(session.get(status_key(ch), timeout=2.0))
            status = json.loads(replies[0].ok.payload.to_string())
            assert status["cycles"] == 15 and status["faults_applied"] == 2
            assert status["plant_state"] == PlantState.RUNNING
    finally:
        r.close()


# -- the command line -------------------------------------------------------------------


def test_rig_plant_runs_a_scenario_and_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from roller_rig.rig.cli import main
    from roller_rig.rig.sim.simulator import RECORDING_LINE

    ch = f"cli-{uuid.uuid4().hex}"
    scenario = tmp_path / "dropout.toml"  # as config/scenarios/laser-dropout.toml, sooner
    text = (CONFIG_DIR / "scenarios" / "laser-dropout.toml").read_text()
    scenario.write_text(
        text.replace("at = 2.0", "at = 0.05")
        .replace("at = 3.0", "at = 0.1")
        .replace("at = 4.0", "at = 0.15")
    )
    status = main(
        [
            "plant",
            "--duration",
            "0.3",
            "--faults",
            str(scenario),
            "--set",
            'bus.interface="virtual"',
            "--set",
            f'bus.channel="{ch}"',
            "--set",
            "plant_sim.command.enabled=false",
            "--set",
            f'recorder.directory="{tmp_path}"',
        ]
    )
    out = capsys.readouterr().out
    assert status == 0
    assert "3 scheduled fault(s), fault port off" in out
    assert "plant: stopped after" in out and "simulated 0." in out
    # recording on by default, the file named at the start and in the summary
    (path,) = tmp_path.glob("*-plant.mcap")
    assert f"{RECORDING_LINE}{path}\n" in out
    assert f"plant: recording stopped: {path} (" in out and " 0 dropped)" in out
    info = logread.read_info(path)
    assert info.complete and info.invalid == 0
    codes = [m.data["code"] for m in info.faults]
    assert codes.count("drop") == 3 and codes.count("drop_ended") == 3


def test_rig_plant_no_record(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from roller_rig.rig.cli import main

    ch = f"cli-{uuid.uuid4().hex}"
    args = [
        "plant",
        "--duration",
        "0.05",
        "--set",
        'bus.interface="virtual"',
        "--set",
        f'bus.channel="{ch}"',
        "--set",
        "plant_sim.command.enabled=false",
        "--set",
        f'recorder.directory="{tmp_path}"',
    ]
    assert main([*args, "--no-record"]) == 0
    out = capsys.readouterr().out
    assert "plant: recording off" in out and "recording to" not in out
    assert main([*args, "--set", "recorder.enabled=false"]) == 0
    assert "plant: recording off" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []


def test_rig_plant_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from roller_rig.rig.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[[fault]]\nat = 1\nfault = "drop"\nduration = 1\n')
    assert main(["plant", "--faults", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "fault 'drop' needs 'frame'" in err
    assert main(["plant", "--duration", "-1"]) == 2
    assert "--duration must be > 0 s" in capsys.readouterr().err
    assert main(["plant", "--set", "plant_sim.roller.v_R=100"]) == 2
    assert "'v_R' = 100.0 m/s is out of range" in capsys.readouterr().err
    assert main(["plant", "--set", "recorder.bogus=1"]) == 2
    assert "[recorder] (with overrides): unknown key(s) 'bogus'" in capsys.readouterr().err
