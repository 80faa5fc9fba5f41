"""Controller-side and plant-side CAN interfaces over python-can's virtual bus."""

from __future__ import annotations

import errno
import math
import time
import uuid
from collections.abc import Iterator
from enum import IntEnum
from pathlib import Path
from typing import Any

import can
import pytest

from roller_rig.drivers.can_link import CAN_ERR_BUSOFF, error_frame
from roller_rig.drivers.can_plant import PlantCanInterface, PlantOutputs
from roller_rig.drivers.can_rig import (
    RX_FRAMES,
    TX_FRAMES,
    WHEELS,
    ConverterState,
    CtrlState,
    LaserState,
    PlantState,
    RigCanInterface,
    RollerState,
)
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.interface import LifecycleState, ReturnType
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.errors import OperationError
from roller_rig.rig.signals import LaserMeasurement, TorqueCommand

CODEC = Codec.from_file()
DT = 1e-3


def _outputs(y_f: float = 1.234e-3, psi_f: float = -2.0e-3, **kw: Any) -> PlantOutputs:
    base: dict[str, Any] = {
        "laser": LaserMeasurement(y_f, psi_f, -0.5e-3, 4.0e-4),
        "omega": (-21.7, -21.8, -21.6, -21.9),
        "tau_act": (1.5, -1.5, 0.25, -0.25),
        "conv_state": (2, 2, 2, 2),
        "v_R": 2.0,
        "roller_state": 2,
        "plant_state": 1,
        "overruns": 3,
        "fault_injection_active": False,
    }
    base.update(kw)
    return PlantOutputs(**base)


@pytest.fixture
def pair() -> Iterator[tuple[RigCanInterface, PlantCanInterface, BusConfig]]:
    cfg = BusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}")
    rig = RigCanInterface(cfg, CODEC)
    plant = PlantCanInterface(cfg.for_plant(), CODEC)
    rig.configure()
    plant.configure()
    rig.activate(0.0)
    plant.activate(0.0)
    try:
        yield rig, plant, cfg
    finally:
        rig.cleanup()
        plant.cleanup()


def _step(rig: RigCanInterface, plant: PlantCanInterface, k: int, **kw: Any) -> None:
    t = k * DT
    assert plant.write(t, DT, _outputs(**kw)) is ReturnType.OK
    rig.read(t, DT)


def test_measurements_reach_the_controller(pair: Any) -> None:
    rig, plant, _ = pair
    _step(rig, plant, 0)
    assert rig.laser is None  # first frame only synchronises the E2E counter
    _step(rig, plant, 1)
    assert rig.laser is not None
    got = (rig.laser.y_f, rig.laser.psi_f, rig.laser.y_r, rig.laser.psi_r)
    assert got == pytest.approx((1.234e-3, -2.0e-3, -0.5e-3, 4.0e-4), abs=1.01e-6)
    for k in range(2, 12):  # the 10 ms frames: sync at 0, valid at 10 ms
        _step(rig, plant, k)
    m = rig.motor_status()
    assert m.omega == pytest.approx((-21.7, -21.8, -21.6, -21.9), abs=0.005)
    assert m.tau_act == pytest.approx((1.5, -1.5, 0.25, -0.25), abs=0.005)
    assert m.conv_state == (2, 2, 2, 2)
    assert m.v_R == pytest.approx(2.0, abs=5e-4)
    h = rig.health(11 * DT)
    assert h.e2e_errors == 0 and not h.laser_stale and not h.bus_off
    assert h.laser_cycles_f == 0 and h.laser_cycles_r == 0
    assert h.plant_state == 1 and h.plant_overruns == 3
    assert h.plant_heartbeat_age == pytest.approx(1 * DT)  # valid copy at 10 ms
    assert h.converter_heartbeat_age == pytest.approx(1 * DT)
    assert h.converter_state == (2, 2, 2, 2)


def test_torque_command_right_plus_left_minus(pair: Any) -> None:
    rig, plant, _ = pair
    for k in range(3):
        assert rig.write(k * DT, DT, TorqueCommand(1.5, -2.25)) is ReturnType.OK
        plant.read(k * DT, DT)
    assert plant.tau == pytest.approx([1.5, -1.5, -2.25, 2.25])
    assert plant.torque_age(2 * DT) == 0.0
    assert plant.torque_frames == 2  # the first only synchronised


def test_heartbeat_every_10_ms_carries_state(pair: Any) -> None:
    rig, plant, _ = pair
    rig.set_heartbeat(CtrlState.RUNNING, 7)
    for k in range(25):
        rig.write(k * DT, DT, TorqueCommand(0.0, 0.0))
        plant.read(k * DT, DT)
    hb = plant.link.receivers[CODEC.frame("CTRL_HEARTBEAT").frame_id].counts()
    assert (hb.sync, hb.ok) == (1, 2)  # at 0, 10, 20 ms
    assert plant.ctrl_state == CtrlState.RUNNING and plant.ctrl_overruns == 7
    assert plant.heartbeat_age(24 * DT) == pytest.approx(4 * DT)


def test_out_of_range_torque_is_clamped_and_nan_gives_zero(pair: Any) -> None:
    rig, plant, _ = pair
    rig.write(0.0, DT, TorqueCommand(0.0, 0.0))
    plant.read(0.0, DT)
    assert rig.write(DT, DT, TorqueCommand(50.0, -math.inf)) is ReturnType.OK
    plant.read(DT, DT)
    assert plant.tau == [20.0, -20.0, -20.0, 20.0]
    assert rig.write(2 * DT, DT, TorqueCommand(math.nan, 3.0)) is ReturnType.ERROR
    plant.read(2 * DT, DT)
    assert plant.tau == [0.0, 0.0, 0.0, 0.0]
    h = rig.health(2 * DT)
    assert (h.cmd_clamped, h.cmd_invalid) == (1, 1)


def test_corrupt_crc_is_not_used(pair: Any) -> None:
    rig, plant, _ = pair
    _step(rig, plant, 0)
    _step(rig, plant, 1)
    plant.sender("LASER_F").corrupt_crc = True
    _step(rig, plant, 2, y_f=5e-3)
    assert rig.laser is not None and rig.laser.y_f == pytest.approx(1.234e-3)
    assert rig.laser_cycles_f == 1 and rig.laser_cycles_r == 0
    counts = dict(rig.health(2 * DT).e2e)
    assert counts["LASER_F"].crc == 1


def test_frozen_counter_goes_stale(pair: Any) -> None:
    rig, plant, _ = pair
    _step(rig, plant, 0)
    _step(rig, plant, 1)
    plant.sender("LASER_R").frozen = True
    for k in range(2, 10):
        _step(rig, plant, k)
    h = rig.health(9 * DT)
    assert h.laser_stale and h.laser_cycles_r == 8 and h.laser_cycles_f == 0
    c = dict(h.e2e)["LASER_R"]
    # frozen frames are repeats; after the timeout the counter is re-learned (sync),
    # and a frozen counter never gets accepted again
    assert c.ok == 1 and c.repeated >= 6 and c.repeated + c.sync == 9 and c.timeout == 1


def test_missing_frames_time_out(pair: Any) -> None:
    """Frames that never came are stale but no E2E failure (the missing-frame and
    heartbeat watchdogs own that); frames that stop coming count one timeout each."""
    rig, plant, _ = pair
    for k in range(7):
        assert rig.read(k * DT, DT) is ReturnType.OK
    h = rig.health(6 * DT)
    assert h.laser_stale and h.laser_cycles_f == 7
    assert h.plant_heartbeat_age == pytest.approx(6 * DT)
    assert h.converter_heartbeat_age == pytest.approx(6 * DT)
    assert dict(h.e2e)["LASER_F"].timeout == 0 and h.e2e_errors == 0
    for k in range(7, 10):  # the plant starts sending
        plant.send_laser("f", 0.001, 0.0)
        rig.read(k * DT, DT)
    assert dict(rig.health(9 * DT).e2e)["LASER_F"].ok >= 1
    for k in range(10, 17):  # ... and stops
        rig.read(k * DT, DT)
    h = rig.health(16 * DT)
    assert h.laser_stale and dict(h.e2e)["LASER_F"].timeout == 1


def test_error_frames_and_bus_off_are_detected(pair: Any) -> None:
    rig, _, cfg = pair
    with can.Bus(interface="virtual", channel=cfg.channel) as other:
        other.send(error_frame())
        assert rig.read(0.0, DT) is ReturnType.OK
        assert rig.health(0.0).error_frames == 1 and not rig.health(0.0).bus_off
        other.send(error_frame(bus_off=True))
        assert rig.read(DT, DT) is ReturnType.ERROR
        h = rig.health(DT)
        assert h.bus_off and h.error_frames == 2
        other.send(error_frame(restarted=True))
        assert rig.read(2 * DT, DT) is ReturnType.OK
        assert not rig.health(2 * DT).bus_off


def test_plant_injects_error_frames(pair: Any) -> None:
    rig, plant, _ = pair
    for _ in range(5):
        assert plant.send_error_frame()
    plant.send_error_frame(bus_off=True)
    rig.read(0.0, DT)
    h = rig.health(0.0)
    assert h.error_frames == 6 and h.bus_off


def test_unexpected_ids_are_ignored_and_counted(pair: Any) -> None:
    rig, plant, cfg = pair
    with can.Bus(interface="virtual", channel=cfg.channel) as other:
        other.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
        _step(rig, plant, 0)
        _step(rig, plant, 1)
    assert rig.link.unexpected == 1
    assert rig.laser is not None


class _FullQueueBus(can.BusABC):
    """A bus whose transmit queue is always full (socketcan raises ENOBUFS)."""

    def __init__(self, channel: Any = None, can_filters: Any = None, **kw: Any) -> None:
        self.sent = 0
        self.applied = can_filters
        super().__init__(channel=channel, can_filters=can_filters, **kw)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, True


class _BrokenBus(_FullQueueBus):
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("Failed to receive", errno.ENETDOWN)


def test_full_transmit_queue_is_counted_not_raised() -> None:
    buses: list[_FullQueueBus] = []

    def factory(filters: list[dict[str, Any]]) -> can.BusABC:
        buses.append(_FullQueueBus(channel="fake", can_filters=filters))
        return buses[-1]

    rig = RigCanInterface(BusConfig(interface="virtual"), CODEC, bus_factory=factory)
    rig.configure()
    rig.activate(0.0)
    try:
        assert rig.write(0.0, DT, TorqueCommand(1.0, 1.0)) is ReturnType.ERROR
        assert rig.write(DT, DT, TorqueCommand(1.0, 1.0)) is ReturnType.ERROR
        h = rig.health(DT)
        assert h.tx_drops == 3 and h.tx_errors == 0  # 2 torque frames + 1 heartbeat
        # kernel filters for exactly the consumed frames and the controller's own two
        # (watched for a second controller)
        ids = sorted(f["can_id"] for f in buses[0].applied or [])
        assert ids == sorted(CODEC.frame(n).frame_id for n in (*RX_FRAMES, *TX_FRAMES))
        assert all(f["can_mask"] == 0x7FF for f in buses[0].applied or [])
    finally:
        rig.cleanup()


def test_other_bus_failures_are_counted_not_raised() -> None:
    rig = RigCanInterface(
        BusConfig(interface="virtual"),
        CODEC,
        bus_factory=lambda f: _BrokenBus(channel="fake", can_filters=f),
    )
    rig.configure()
    rig.activate(0.0)
    try:
        assert rig.write(0.0, DT, TorqueCommand(0.0, 0.0)) is ReturnType.ERROR
        assert rig.read(0.0, DT) is ReturnType.ERROR
        h = rig.health(0.0)
        assert (h.tx_drops, h.tx_errors, h.rx_errors) == (0, 2, 1)
    finally:
        rig.cleanup()


def test_lifecycle_is_enforced() -> None:
    cfg = BusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}")
    rig = RigCanInterface(cfg, CODEC)
    assert rig.read(0.0, DT) is ReturnType.ERROR
    assert rig.write(0.0, DT, TorqueCommand(0.0, 0.0)) is ReturnType.ERROR
    with pytest.raises(OperationError, match="cannot activate"):
        rig.activate(0.0)
    rig.configure()
    with pytest.raises(OperationError, match="cannot configure"):
        rig.configure()
    rig.activate(0.0)
    assert rig.lifecycle is LifecycleState.ACTIVE
    rig.cleanup()
    assert rig.lifecycle is LifecycleState.UNCONFIGURED


def test_deactivate_sends_zero_torque(pair: Any) -> None:
    rig, plant, _ = pair
    for k in range(2):
        rig.write(k * DT, DT, TorqueCommand(3.0, 3.0))
        plant.read(k * DT, DT)
    assert plant.tau[0] == 3.0
    rig.deactivate(2 * DT)
    plant.read(2 * DT, DT)
    assert plant.tau == [0.0, 0.0, 0.0, 0.0]
    assert plant.ctrl_state == CtrlState.DISABLED


@pytest.mark.parametrize(
    ("frame", "signal", "enum"),
    [
        ("CTRL_HEARTBEAT", "ctrl_state", CtrlState),
        ("LASER_F", "laser_state_f", LaserState),
        ("LASER_R", "laser_state_r", LaserState),
        *(("MOTOR_" + w.upper(), "conv_state_" + w, ConverterState) for w in WHEELS),
        ("ROLLER", "roller_state", RollerState),
        ("PLANT_STATUS", "plant_state", PlantState),
    ],
)
def test_state_enums_match_the_dbc(frame: str, signal: str, enum: type[IntEnum]) -> None:
    f = CODEC.frame(frame)
    choices = dict(f.signals[f.index(signal)].choices)
    assert choices == {s.value: s.name for s in enum}


def test_bus_off_error_class_is_the_kernels() -> None:
    assert CAN_ERR_BUSOFF == 0x40  # linux/can/error.h


VCAN = Path("/sys/class/net/vcan0")


@pytest.mark.vcan
@pytest.mark.skipif(not VCAN.exists(), reason="needs vcan0 (tests/vm/run-vcan)")
def test_rig_and_plant_over_socketcan_vcan0() -> None:
    cfg = BusConfig(interface="socketcan", channel="vcan0")
    rig = RigCanInterface(cfg, CODEC)
    plant = PlantCanInterface(cfg.for_plant(), CODEC)
    rig.configure()
    plant.configure()
    try:
        rig.activate(0.0)
        plant.activate(0.0)
        with can.Bus(interface="socketcan", channel="vcan0") as other:
            for k in range(12):
                t = k * DT
                rig.write(t, DT, TorqueCommand(1.25, -0.5))
                plant.write(t, DT, _outputs())
                other.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
                time.sleep(0.002)
                plant.read(t, DT)
                rig.read(t, DT)
        assert plant.tau == pytest.approx([1.25, -1.25, -0.5, 0.5])
        assert rig.laser is not None and rig.laser.y_f == pytest.approx(1.234e-3, abs=1e-6)
        assert rig.link.unexpected == 0  # the kernel filter kept 0x7FF out
        assert rig.health(11 * DT).e2e_errors == 0
    finally:
        rig.cleanup()
        plant.cleanup()


def test_can_fd_configuration_carries_the_same_protocol() -> None:
    """With [bus] fd = true every frame goes out as CAN FD (with bit-rate switch) and the
    pair works unchanged: the DBC's classic payloads fit FD frames as they are."""
    cfg = BusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}", fd=True)
    spy = can.Bus(interface="virtual", channel=cfg.channel)
    rig = RigCanInterface(cfg, CODEC)
    plant = PlantCanInterface(cfg.for_plant(), CODEC)
    try:
        for itf in (rig, plant):
            itf.configure()
            itf.activate(0.0)
        for k in range(3):
            _step(rig, plant, k)
            assert rig.write(k * DT, DT, TorqueCommand(1.25, -0.5)) is ReturnType.OK
        plant.read(3 * DT, DT)
        assert plant.tau == pytest.approx((1.25, -1.25, -0.5, 0.5))
        assert rig.laser is not None
        assert rig.laser.y_f == pytest.approx(1.234e-3, abs=1.01e-6)
        seen = []
        while (msg := spy.recv(timeout=0)) is not None:
            seen.append(msg)
        assert seen and all(m.is_fd and m.bitrate_switch for m in seen)
        assert {m.arbitration_id for m in seen} >= {CODEC.frame("TORQUE_CMD").frame_id,
                                                     CODEC.frame("LASER_F").frame_id}
    finally:
        rig.cleanup()
        plant.cleanup()
        spy.shutdown()
