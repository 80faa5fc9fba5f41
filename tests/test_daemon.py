"""The daemon's cycle against a scripted fake plant on python-can's virtual bus.

The cycles are driven by hand (``cycle.read/update/write`` with exact ``t``), with the
fake plant stepped at the start of every read, so every count here is exact and the
tests do not depend on the machine's timing.
"""

from __future__ import annotations

import json
import math
import random
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from roller_rig.drivers.can_plant import PlantCanInterface, PlantOutputs
from roller_rig.drivers.can_rig import WHEELS
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.daemon.channels import (
    BusHealth,
    CanRx,
    CanTx,
    Cascade,
    Faults,
    Laser,
    Reference,
    Safety,
    Timing,
    Torque,
    Transitions,
)
from roller_rig.rig.daemon.config import RigConfig, load_rig_config
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.signals import LaserMeasurement

CODEC = Codec.from_file()


class FakePlant:
    """A trivial first-order plant behind the plant-side CAN interface.

    Per bridge i: the yaw angle lags ``gain_psi * tau_i`` with time constant ``tau_s``
    and the lateral displacement lags ``gain_y * psi_i`` with the same constant; every
    frame of the DBC is sent when due. ``lasers = False`` stops the laser frames only.
    The lasers read with noise like the real ones (1 um and 10 urad rms, seeded), so
    the stuck-sensor watchdog sees live sensors.
    Called as ``plant(t, dt)`` at the start of the daemon's read.
    """

    def __init__(self, cfg: BusConfig, gain_psi: float = 1e-4, gain_y: float = 1.0,
                 tau_s: float = 0.05) -> None:
        self.iface = PlantCanInterface(cfg.for_plant(), CODEC)
        self.iface.configure()
        self.iface.activate(0.0)
        self.gain_psi = gain_psi
        self.gain_y = gain_y
        self.tau_s = tau_s
        self.psi = [0.0, 0.0]
        self.y = [0.0, 0.0]
        self.lasers = True
        self.torques: list[tuple[float, float]] = []
        self.rng = random.Random(7)
        self.stuck = False  # a stuck sensor: valid frames, the values held

    def __call__(self, t: float, dt: float) -> None:
        p = self.iface
        p.read(t, dt)
        tau = (p.tau[0], p.tau[2])
        self.torques.append(tau)
        a = min(1.0, dt / self.tau_s)
        for i in (0, 1):
            self.psi[i] += a * (self.gain_psi * tau[i] - self.psi[i])
            self.y[i] += a * (self.gain_y * self.psi[i] - self.y[i])
        if self.lasers:
            g = self.rng.gauss
            if not self.stuck:
                self.reading = LaserMeasurement(
                    self.y[0] + g(0.0, 1e-6), self.psi[0] + g(0.0, 1e-5),
                    self.y[1] + g(0.0, 1e-6), self.psi[1] + g(0.0, 1e-5))
            p.write(t, dt, PlantOutputs(
                laser=self.reading,
                omega=(-21.7,) * 4, tau_act=(0.0,) * 4, conv_state=(2, 2, 2, 2),
                v_R=2.0, roller_state=2, plant_state=1, overruns=0,
                fault_injection_active=False,
            ))
            return
        for k, w in enumerate(WHEELS):
            if p.due(f"MOTOR_{w.upper()}", t, dt):
                p.send_motor(k, -21.7, 0.0, 2)
        if p.due("ROLLER", t, dt):
            p.send_roller(2.0, 2)
        if p.due("PLANT_STATUS", t, dt):
            p.send_status(1, 0, False)

    def close(self) -> None:
        self.iface.cleanup()


def make_config(tmp_path: Path, *extra: str, record: bool = False) -> RigConfig:
    """The default configuration on a fresh virtual bus, recording into tmp_path."""
    channel = f"t{uuid.uuid4().hex[:12]}"
    return load_rig_config(
        overrides=(
            "bus.interface=\"virtual\"",
            f"bus.channel=\"{channel}\"",
            f"recorder.enabled={'true' if record else 'false'}",
            f"recorder.directory=\"{tmp_path / 'rec'}\"",
            *extra,
        )
    )


class Rig:
    """A daemon and its fake plant, stepped by hand."""

    def __init__(self, cfg: RigConfig) -> None:
        self.cfg = cfg
        self.plant = FakePlant(cfg.bus)
        self.daemon = Daemon(cfg, sim=self.plant, apply_rt=False)
        self.daemon.start(run_loop=False)
        self.k = 0
        self.period = cfg.loop.period_s

    def step(self, n: int = 1) -> None:
        c = self.daemon.cycle
        for _ in range(n):
            t = self.k * self.period
            c.read(t, self.period)
            c.update(t, self.period)
            c.write(t, self.period)
            self.k += 1

    @property
    def out(self) -> Any:
        return self.daemon.cycle.safety_out

    def request(self, req: Request) -> Any:
        cmd = self.daemon.submit(req)
        self.step()
        assert cmd.result is not None
        return cmd

    def close(self) -> None:
        self.daemon.stop()
        self.plant.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(make_config(tmp_path))
    try:
        yield r
    finally:
        r.close()


def _ready(r: Rig) -> None:
    for _ in range(50):
        r.step()
        if r.out.state is State.READY:
            return
    raise AssertionError(f"not READY after {r.k} cycles: {r.out}")


def test_enable_runs_with_a_ramped_torque_limit(rig: Rig) -> None:
    _ready(rig)
    cmd = rig.request(Request.ENABLE)
    assert cmd.result.accepted, cmd.result
    assert cmd.state is State.RUNNING
    tau_max = rig.cfg.controller.tau_max  # from config/control.toml, never hard-coded
    n_up = rig.daemon.safety.ramp_up_cycles
    assert rig.out.torque_limit_Nm == 0.0
    rig.step(100)
    assert rig.out.torque_limit_Nm == pytest.approx(tau_max * 100 / n_up)
    rig.step(n_up)
    assert rig.out.torque_limit_Nm == pytest.approx(tau_max)
    assert rig.out.state is State.RUNNING and rig.out.controller_active


def test_the_torque_follows_the_controller_only_when_running(rig: Rig) -> None:
    _ready(rig)
    rig.daemon.set_reference(0.002, 0.002)
    rig.step(200)
    assert rig.daemon.cycle.command.tau_f == 0.0  # READY: no torque whatever the error
    rig.request(Request.ENABLE)
    rig.step(300)
    c = rig.daemon.cycle
    assert c.ctrl_out is not None
    assert c.command == c.ctrl_out.command
    assert c.command.tau_f > 0.0  # positive error, positive torque (control/cascade.py)
    # the plant receives it: right wheel +tau_f, left wheel -tau_f
    assert rig.plant.iface.tau[0] == pytest.approx(c.command.tau_f, abs=0.011)
    assert rig.plant.iface.tau[1] == pytest.approx(-c.command.tau_f, abs=0.011)


def test_reference_is_slew_limited_in_the_loop(rig: Rig) -> None:
    step = rig.cfg.operator.y_ref_rate_m_s * rig.period
    rig.daemon.set_reference(0.002, -0.001)
    rig.step(10)
    ref = rig.daemon.cycle.reference
    assert ref.y_ref_f == pytest.approx(10 * step)
    assert ref.y_ref_r == pytest.approx(-10 * step)
    rig.step(math.ceil(0.002 / step))
    ref = rig.daemon.cycle.reference
    assert (ref.y_ref_f, ref.y_ref_r) == (0.002, -0.001)  # reaches the target exactly


def test_laser_loss_faults_within_the_bound_with_zero_torque(rig: Rig) -> None:
    _ready(rig)
    rig.daemon.set_reference(0.002, 0.002)
    rig.request(Request.ENABLE)
    rig.step(600)
    assert rig.daemon.cycle.command.tau_f != 0.0
    n = rig.cfg.safety.laser_timeout_cycles
    rig.plant.lasers = False  # the last valid laser frame was read in the cycle before
    for k in range(1, n):
        rig.step()
        assert rig.out.state is State.RUNNING, f"faulted early, cycle {k}"
    rig.step()  # cycle n after the last valid frame: FAULT (docs/safety.md)
    assert rig.out.state is State.FAULT
    assert "laser" in rig.out.fault
    assert rig.daemon.cycle.command.tau_f == 0.0 and rig.daemon.cycle.command.tau_r == 0.0
    rig.step()
    assert rig.plant.torques[-1] == (0.0, 0.0)  # the plant got zero torque at once
    # reset is refused while the cause persists, accepted once the lasers are back
    cmd = rig.request(Request.RESET)
    assert not cmd.result.accepted
    assert cmd.result.reason.startswith("fault persists: no valid laser frame")
    rig.step(20)
    assert rig.out.state is State.FAULT and rig.daemon.cycle.command.tau_f == 0.0
    rig.plant.lasers = True
    rig.step(3)
    cmd = rig.request(Request.RESET)
    assert cmd.result.accepted, cmd.result
    rig.step()
    assert rig.out.state is State.READY  # never re-enables by itself


def test_stuck_laser_faults_after_the_stated_number_of_repeated_frames(rig: Rig) -> None:
    """A stuck sensor keeps sending valid frames with the same values: FAULT when
    laser_frozen_cycles fresh frames in a row have repeated the previous one (docs/safety.md),
    with zero torque; only while the controller acts."""
    n = rig.cfg.safety.laser_frozen_cycles
    assert n > 0
    _ready(rig)
    rig.plant.stuck = True  # at rest before enable the same values are no fault
    rig.step(3 * n)
    assert rig.out.state is State.READY
    rig.plant.stuck = False
    rig.daemon.set_reference(0.002, 0.002)
    rig.request(Request.ENABLE)
    rig.step(300)
    assert rig.out.state is State.RUNNING
    rig.plant.stuck = True  # from the next frame on, every frame repeats the last one
    for k in range(1, n):
        rig.step()
        assert rig.out.state is State.RUNNING, f"faulted early, frame {k}"
    rig.step()  # the n-th repeated frame
    assert rig.out.state is State.FAULT
    assert "stuck sensor" in rig.out.fault and "front" in rig.out.fault
    assert rig.daemon.cycle.command.tau_f == 0.0 and rig.daemon.cycle.command.tau_r == 0.0


def test_transitions_are_handed_to_the_telemetry_side(rig: Rig) -> None:
    _ready(rig)
    rig.request(Request.ENABLE)
    rig.request(Request.DISABLE)
    got = [(tr.from_state, tr.to_state) for _, tr in rig.daemon.transitions]
    assert got == [
        (State.DISABLED, State.READY),
        (State.READY, State.RUNNING),
        (State.RUNNING, State.READY),
    ]


def test_stop_sends_zero_torque(tmp_path: Path) -> None:
    r = Rig(make_config(tmp_path))
    _ready(r)
    r.daemon.set_reference(0.002, 0.002)
    r.request(Request.ENABLE)
    r.step(600)
    assert r.daemon.cycle.command.tau_f != 0.0
    r.daemon.stop()
    r.plant(r.k * r.period, r.period)  # the plant reads what the stop sent
    assert r.plant.torques[-1] == (0.0, 0.0)
    assert r.plant.iface.ctrl_state == int(State.DISABLED)
    r.plant.close()


def test_the_recording_holds_every_channel(tmp_path: Path) -> None:
    r = Rig(make_config(tmp_path, record=True))
    try:
        path = Path(r.daemon.recorder.status().path)
        _ready(r)
        r.daemon.set_reference(0.001, 0.001)
        r.request(Request.ENABLE)
        r.step(300)
        r.plant.lasers = False
        r.step(r.cfg.safety.laser_timeout_cycles + 2)
    finally:
        r.close()
    info = logread.read_info(path)
    counts = {c.topic: c.count for c in info.channels}
    cycles = r.k
    for topic in (Laser.topic, Reference.topic, Cascade.topic, Torque.topic, Safety.topic,
                  Timing.topic):
        assert counts[topic] == cycles, topic
    assert counts[CanTx.topic] >= cycles  # a torque frame every cycle, heartbeats too
    assert counts[CanRx.topic] >= 2 * (cycles - 20)  # two laser frames a cycle
    assert counts[BusHealth.topic] == math.ceil(cycles / r.cfg.daemon.health_decimation)
    assert counts[Faults.topic] == 1
    assert counts[Transitions.topic] == 3
    names = [(m.data["from_state"], m.data["to_state"]) for m in info.transitions]
    assert names == [("DISABLED", "READY"), ("READY", "RUNNING"), ("RUNNING", "FAULT")]
    torque = logread.load_topic(path, Torque.topic)
    assert torque["torque_limit"].max() > 0.0
    cascade = logread.load_topic(path, Cascade.topic)
    assert set(cascade) >= {"e_y_f", "psi_ref_f", "e_psi_r", "integrator_r", "saturated_f"}
    tx = [f for f in logread.iter_frames(path) if f.can_id == 0x100]
    assert len(tx) == counts[CanTx.topic] - sum(
        1 for f in logread.iter_frames(path) if f.can_id == 0x090
    )
    assert "BA_DEF_" in logread.read_attachment(path, "rig.dbc").decode()
    config = json.loads(logread.read_attachment(path, "config.json"))
    assert config["controller"]["tau_max"] == r.cfg.controller.tau_max
    assert set(config) >= {"rig", "loop", "safety", "controller", "bus", "recorder"}


def test_a_recorder_failure_does_not_stop_the_cycle(rig: Rig) -> None:
    _ready(rig)
    rig.daemon.recorder.start(path="/dev/full")
    rig.request(Request.ENABLE)
    rig.step(2000)  # enough messages to fill and flush a chunk onto the full "disk"
    deadline = time.monotonic() + 10.0  # the writer process reports its failure
    while rig.daemon.recorder.status().state != "failed" and time.monotonic() < deadline:
        time.sleep(0.01)
    st = rig.daemon.recorder.status()
    assert st.state == "failed" and "No space left" in st.error
    before = rig.daemon.cycle.cycles
    rig.step(10)
    assert rig.daemon.cycle.cycles == before + 10
    assert rig.out.state is State.RUNNING
    assert rig.daemon.status()["recorder"]["state"] == "failed"


def test_config_overrides_and_errors(tmp_path: Path) -> None:
    cfg = make_config(tmp_path, "loop.rate_hz=500.0", "controller.f_s=500.0",
                      "operator.y_ref_limit_m=0.002")
    assert cfg.loop.rate_hz == 500.0 and cfg.controller.f_s == 500.0
    assert cfg.operator.y_ref_limit_m == 0.002
    with pytest.raises(ConfigError, match=r"controller\.f_s"):
        make_config(tmp_path, "loop.rate_hz=500.0")
    with pytest.raises(ConfigError, match="unknown section 'plant'"):
        make_config(tmp_path, "plant.x=1")
    with pytest.raises(ConfigError, match="y_ref_limit_m"):
        make_config(tmp_path, "operator.y_ref_limit_m=-1.0")
    with pytest.raises(ConfigError, match="unknown key"):
        make_config(tmp_path, "safety.nonsense=1")
