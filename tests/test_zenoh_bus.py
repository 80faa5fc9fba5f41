"""CAN frames over zenoh: the python-can plug-in, in one process and across two."""

from __future__ import annotations

import multiprocessing
import socket
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest

from roller_rig.drivers.can_plant import PlantCanInterface
from roller_rig.drivers.can_rig import RigCanInterface
from roller_rig.drivers.registry import BusConfig, load_bus_config, open_bus
from roller_rig.drivers.zenoh_can import (
    BATCH_HEADER,
    BATCH_ITEM,
    HEADER,
    ZenohBus,
    frame_key,
    pack_frame,
    unpack_batch,
    unpack_frame,
)
from roller_rig.drivers.zenoh_session import ZenohSessionConfig
from roller_rig.rig.config import from_table
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.signals import TorqueCommand


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _recv_id(bus: can.BusABC, arb: int, timeout: float) -> can.Message | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = bus.recv(timeout=0.05)
        if m is not None and m.arbitration_id == arb:
            return m
    return None


@pytest.fixture
def two_buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    port = _free_port()
    channel = f"t{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="zenoh", channel=channel, listen=[f"tls/127.0.0.1:{port}"])
    try:
        b = can.Bus(
            interface="zenoh",
            channel=channel,
            connect=[f"tls/127.0.0.1:{port}"],
            role="gateway",
            can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}],
        )
        try:
            # wait until the link is up: a's frames reach b
            probe = can.Message(arbitration_id=0x10F, data=b"", is_extended_id=False)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                a.send(probe)
                if _recv_id(b, 0x10F, 0.05) is not None:
                    break
            else:
                pytest.fail("zenoh link did not come up within 5 s")
            while b.recv(timeout=0.05) is not None:
                pass
            yield a, b
        finally:
            b.shutdown()
    finally:
        a.shutdown()


def test_plugin_is_found_by_python_can(two_buses: Any) -> None:
    a, b = two_buses
    assert isinstance(a, ZenohBus) and isinstance(b, ZenohBus)


def test_frames_carry_id_data_flags_and_timestamp(two_buses: Any) -> None:
    a, b = two_buses
    before = time.time()
    a.send(
        can.Message(
            arbitration_id=0x101,
            data=bytes(range(12)),
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
        )
    )
    m = _recv_id(b, 0x101, 2.0)
    assert m is not None
    assert bytes(m.data) == bytes(range(12)) and m.dlc == 12
    assert m.is_fd and m.bitrate_switch and not m.is_extended_id
    assert before <= m.timestamp <= time.time()


def test_own_frames_are_not_echoed(two_buses: Any) -> None:
    a, b = two_buses
    b.send(can.Message(arbitration_id=0x120, data=b"\x01", is_extended_id=False))
    assert _recv_id(a, 0x120, 2.0) is not None
    assert b.recv(timeout=0.3) is None


def test_filters_are_honoured(two_buses: Any) -> None:
    a, b = two_buses
    a.send(can.Message(arbitration_id=0x200, data=b"\x02", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, data=b"\x03", is_extended_id=True))
    a.send(can.Message(arbitration_id=0x105, data=b"\x04", is_extended_id=False))
    m = _recv_id(b, 0x105, 2.0)
    assert m is not None and bytes(m.data) == b"\x04"
    assert b.recv(timeout=0.3) is None  # 0x200 and the extended 0x100 were filtered


def test_error_frames_travel(two_buses: Any) -> None:
    a, b = two_buses
    a.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)))
    m = b.recv(timeout=2.0)
    assert m is not None and m.is_error_frame and m.arbitration_id == 0x40


def test_a_corked_batch_arrives_as_its_frames_in_order(two_buses: Any) -> None:
    """cork/uncork: one zenoh sample, the receiver sees every frame in order, filters
    apply to each, the sender sees none of its own; a frame sent singly still works."""
    a, b = two_buses
    a.cork()
    for i in range(6):
        a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i, 0xAA]), is_extended_id=False))
    a.send(can.Message(arbitration_id=0x300, data=b"\x09", is_extended_id=False))  # filtered
    a.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)))
    assert a.corked_frames == 8
    assert a.uncork() == 8 and a.corked_frames == 0
    a.send(can.Message(arbitration_id=0x10E, data=b"\x0e", is_extended_id=False))  # single
    got = []
    deadline = time.monotonic() + 3.0
    while len(got) < 8 and time.monotonic() < deadline:
        m = b.recv(timeout=0.05)
        if m is not None and m.arbitration_id != 0x10F:  # not the fixture's link probe
            got.append(m)
    assert [(m.arbitration_id, bytes(m.data)) for m in got[:6]] == [
        (0x100 + i, bytes([i, 0xAA])) for i in range(6)
    ]
    assert got[6].is_error_frame  # error frames pass any filter, as on SocketCAN
    assert got[7].arbitration_id == 0x10E
    assert a.recv(timeout=0.2) is None  # its own batch is not echoed
    assert a.uncork() == 0  # not corked: nothing to publish


def test_batch_payload_round_trip_and_malformed_batches() -> None:
    msgs = [
        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"xyz", timestamp=5.5),
        can.Message(arbitration_id=0x7, is_extended_id=False, data=b"", timestamp=6.0),
        can.Message(arbitration_id=0x8, is_extended_id=False, is_fd=True, data=bytes(12)),
    ]
    payload = BATCH_HEADER.pack(7, 3) + b"".join(
        BATCH_ITEM.pack(
            m.timestamp,
            m.arbitration_id,
            (1 if m.is_extended_id else 0) | (8 if m.is_fd else 0),
            m.dlc,
        )
        + bytes(m.data)
        for m in msgs
    )
    sender, back = unpack_batch(payload, "c")
    assert sender == 7 and [bytes(m.data) for m in back] == [b"xyz", b"", bytes(12)]
    assert back[0].is_extended_id and back[0].timestamp == 5.5 and back[2].is_fd
    for bad in (
        payload[:-1],
        payload + b"\x00",
        payload[:5],
        BATCH_HEADER.pack(7, 4) + payload[10:],
    ):
        with pytest.raises(ValueError):
            unpack_batch(bad, "c")


def test_payload_format_round_trip() -> None:
    msg = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"xyz", timestamp=5.5)
    payload = pack_frame(42, msg)
    assert len(payload) == HEADER.size + 3
    sender, back = unpack_frame(payload, "c")
    assert sender == 42 and back.arbitration_id == 0x1ABCDE and back.is_extended_id
    assert bytes(back.data) == b"xyz" and back.timestamp == 5.5
    assert frame_key("rig0", 0x100, False) == "rig/can/rig0/100"
    assert frame_key("rig0", 0x1ABCDE, True) == "rig/can/rig0/001ABCDE"
    with pytest.raises(ValueError):
        unpack_frame(payload[:-1], "c")


def test_bad_channel_and_endpoint_are_refused() -> None:
    with pytest.raises(can.CanInitializationError, match="channel"):
        ZenohBus(channel="a/b")
    with pytest.raises(can.CanInitializationError, match="endpoint"):
        ZenohBus(channel="x", listen=["127.0.0.1:7000"])


def _echo_child(endpoint: str, channel: str, ready: Any, done: Any) -> None:
    """Child process: echo frame 0x100 back as 0x101 until 0x7FF arrives."""
    bus = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], role="gateway")
    try:
        ready.set()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            m = bus.recv(timeout=0.1)
            if m is None:
                continue
            if m.arbitration_id == 0x7FF:
                break
            if m.arbitration_id == 0x100:
                bus.send(can.Message(arbitration_id=0x101, data=m.data, is_extended_id=False))
    finally:
        bus.shutdown()
        done.set()


def test_two_processes_exchange_frames() -> None:
    ctx = multiprocessing.get_context("spawn")
    port = _free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    channel = f"p{uuid.uuid4().hex[:8]}"
    ready, done = ctx.Event(), ctx.Event()
    bus = can.Bus(interface="zenoh", channel=channel, listen=[endpoint])
    proc = ctx.Process(target=_echo_child, args=(endpoint, channel, ready, done))
    proc.start()
    try:
        assert ready.wait(30.0), "child did not start"
        got = None
        deadline = time.monotonic() + 10.0
        k = 0
        while got is None and time.monotonic() < deadline:
            k += 1
            bus.send(can.Message(arbitration_id=0x100, data=bytes([k]), is_extended_id=False))
            got = _recv_id(bus, 0x101, 0.1)
        assert got is not None, "no echo from the child process"
        # now a burst: every frame comes back, in order
        for i in range(20):
            bus.send(can.Message(arbitration_id=0x100, data=bytes([200, i]), is_extended_id=False))
        echoes = []
        deadline = time.monotonic() + 5.0
        while len(echoes) < 20 and time.monotonic() < deadline:
            m = bus.recv(timeout=0.1)
            if m is not None and m.arbitration_id == 0x101 and m.data[0] == 200:
                echoes.append(m.data[1])
        assert echoes == list(range(20))
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        assert done.wait(10.0), "child did not shut down"
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        bus.shutdown()
    assert proc.exitcode == 0


def test_rig_and_plant_interfaces_over_zenoh() -> None:
    port = _free_port()
    table = {
        "interface": "zenoh",
        "channel": f"r{uuid.uuid4().hex[:8]}",
        "zenoh": {"listen": [f"tls/127.0.0.1:{port}"]},
    }
    cfg = from_table(BusConfig, table, "test [bus]")
    rig = RigCanInterface(cfg)
    plant = PlantCanInterface(cfg.for_plant())
    rig.configure()
    plant.configure()
    try:
        rig.activate(0.0)
        plant.activate(0.0)
        deadline = time.monotonic() + 5.0
        k = 0
        while plant.torque_frames < 3 and time.monotonic() < deadline:
            k += 1
            rig.write(k * 1e-3, 1e-3, TorqueCommand(2.5, -1.0))
            time.sleep(0.01)
            plant.read(k * 1e-3, 1e-3)
        assert plant.torque_frames >= 3
        assert plant.tau == pytest.approx([2.5, -2.5, -1.0, 1.0])
    finally:
        rig.cleanup()
        plant.cleanup()


def test_default_bus_config_and_registry() -> None:
    cfg = load_bus_config()
    assert cfg.interface == "zenoh" and cfg.zenoh.listen and not cfg.zenoh.multicast_scouting
    assert cfg.for_plant().zenoh.connect == cfg.zenoh.listen
    with pytest.raises(ConfigError, match=r"known interfaces.*socketcan.*virtual.*zenoh"):
        BusConfig(interface="carrier-pigeon")
    with pytest.raises(ConfigError, match=r"'interface'.*not one of"):
        from_table(BusConfig, {"interface": "nope"}, "x [bus]")
    with pytest.raises(ConfigError, match="unknown key"):
        from_table(BusConfig, {"speed": 1}, "x [bus]")
    with pytest.raises(ConfigError, match="endpoint"):
        ZenohSessionConfig(listen=("localhost",))
    bus = open_bus(BusConfig(interface="virtual", channel=f"v{uuid.uuid4().hex}"))
    try:
        assert bus.protocol == can.CanProtocol.CAN_20
    finally:
        bus.shutdown()


def test_session_config_sets_the_transmit_queue_and_the_drop_wait() -> None:
    import json

    from roller_rig.drivers.zenoh_session import make_config

    q = json.loads(
        make_config(ZenohSessionConfig(tx_queue_size=8, drop_wait_s=1e-4)).get_json(
            "transport/link/tx/queue"
        )
    )
    assert q["size"]["data_high"] == 8 and q["size"]["data"] == 8
    assert q["congestion_control"]["drop"]["wait_before_drop"] == 100
    mirrored = ZenohSessionConfig().mirrored("gateway")
    assert mirrored.tx_queue_size == ZenohSessionConfig().tx_queue_size
    assert mirrored.role == "gateway"
    with pytest.raises(ConfigError, match="tx_queue_size"):
        from_table(ZenohSessionConfig, {"tx_queue_size": 0}, "t")
