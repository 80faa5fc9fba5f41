"""The kernel's CAN stack on vcan0, through python-can's socketcan interface.

Two sockets on vcan0 see each other's frames (the kernel loops every frame back to the other
sockets of the interface, not to the sender); receive filters are installed in the kernel; CAN FD
frames pass when vcan0's MTU is 72 and reach only the sockets that asked for them; a capture in
candump's log format reads back as the frames on the wire.
"""

from __future__ import annotations

import re
import socket
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

pytestmark = pytest.mark.vcan

CAN_EFF_FLAG = 0x80000000
CANFD_MTU = 72
FD_LENGTHS = (0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # every valid CAN FD payload size class

BusFactory = Callable[..., Any]


@pytest.fixture
def recv_timeout(vcan_seconds: Callable[[float], float]) -> float:
    """How long to wait for a frame that must come (only reached when it does not)."""
    return vcan_seconds(2.0)


@pytest.fixture
def quiet_time(vcan_seconds: Callable[[float], float]) -> float:
    """How long to listen to be sure that a frame does not come."""
    return vcan_seconds(0.1)


def recv_all(bus: Any, count: int, timeout: float) -> list[can.Message]:
    got: list[can.Message] = []
    for _ in range(count):
        msg = bus.recv(timeout=timeout)
        assert msg is not None, f"only {len(got)} of {count} frames received"
        got.append(msg)
    return got


def same_frame(sent: can.Message, got: can.Message) -> None:
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.is_remote_frame == sent.is_remote_frame
    assert got.is_fd == sent.is_fd
    assert got.bitrate_switch == sent.bitrate_switch
    assert got.dlc == sent.dlc
    if not sent.is_remote_frame:
        assert bytes(got.data) == bytes(sent.data)


def vcan0_mtu(channel: str) -> int:
    return int(Path(f"/sys/class/net/{channel}/mtu").read_text())


# --------------------------------------------------------------------------- round trip


def test_round_trip_between_two_buses(
    vcan_bus: BusFactory, recv_timeout: float, quiet_time: float, vcan_channel: str
) -> None:
    a = vcan_bus()
    b = vcan_bus()
    frames = [
        can.Message(arbitration_id=0x123, data=bytes(range(1, 9)), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE0F, data=b"\x00\xff", is_extended_id=True),
        can.Message(arbitration_id=0x456, is_remote_frame=True, dlc=4, is_extended_id=False),
    ]
    t_before = time.time()
    for msg in frames:
        a.send(msg)
    got = recv_all(b, len(frames), recv_timeout)
    for sent, rx in zip(frames, got, strict=True):
        same_frame(sent, rx)
        assert rx.channel == vcan_channel
        # Every frame on vcan is this host's own, looped back by the kernel (MSG_DONTROUTE),
        # which python-can reports as is_rx=False.
        assert not rx.is_rx
    # Kernel receive timestamps: in order, and taken now (wall clock, SO_TIMESTAMPNS).
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)
    assert t_before - 1.0 <= stamps[0] <= time.time() + 1.0

    # And back: b answers, a receives it; neither socket gets its own frames.
    reply = can.Message(arbitration_id=0x124, data=b"pong", is_extended_id=False)
    b.send(reply)
    back = a.recv(timeout=recv_timeout)
    assert back is not None
    same_frame(reply, back)
    assert a.recv(timeout=quiet_time) is None
    assert b.recv(timeout=quiet_time) is None


def test_burst_arrives_complete_and_in_order(vcan_bus: BusFactory, recv_timeout: float) -> None:
    tx = vcan_bus()
    rx = vcan_bus()
    count = 100  # well within the socket's default receive buffer
    for i in range(count):
        tx.send(
            can.Message(
                arbitration_id=0x300, data=struct.pack("<HI", i, i * 7919), is_extended_id=False
            )
        )
    got = recv_all(rx, count, recv_timeout)
    assert [struct.unpack("<HI", bytes(m.data)) for m in got] == [
        (i, i * 7919) for i in range(count)
    ]


def test_receive_own_messages_when_asked(vcan_bus: BusFactory, recv_timeout: float) -> None:
    bus = vcan_bus(receive_own_messages=True)
    msg = can.Message(arbitration_id=0x55, data=b"self", is_extended_id=False)
    bus.send(msg)
    echo = bus.recv(timeout=recv_timeout)
    assert echo is not None
    same_frame(msg, echo)


# --------------------------------------------------------------------------- filters


def test_kernel_receive_filters(
    vcan_bus: BusFactory, recv_timeout: float, quiet_time: float
) -> None:
    # Standard ids 0x100..0x10F only: "extended": False also matches on the EFF flag, so the
    # extended id 0x100 (same low bits) is filtered out as well.
    flt = [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}]
    filtered = vcan_bus(can_filters=flt)
    everything = vcan_bus()
    tx = vcan_bus()

    # The filter is the kernel's (CAN_RAW_FILTER on the socket), not python-can's own.
    raw = filtered.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64)
    assert struct.unpack("=2I", raw) == (0x100, 0x7F0 | CAN_EFF_FLAG)

    ids = [(0x200, False), (0x105, False), (0x100, True), (0x10F, False), (0x110, False)]
    for can_id, ext in ids:
        tx.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=b"\x01"))

    seen = recv_all(everything, len(ids), recv_timeout)
    assert [(m.arbitration_id, m.is_extended_id) for m in seen] == ids
    passed = recv_all(filtered, 2, recv_timeout)
    assert [(m.arbitration_id, m.is_extended_id) for m in passed] == [
        (0x105, False),
        (0x10F, False),
    ]
    assert filtered.recv(timeout=quiet_time) is None  # 0x200, ext 0x100 and 0x110 never come

    # Filters can be changed on an open bus: with none, everything passes again.
    filtered.set_filters(None)
    tx.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=b"\x02"))
    again = filtered.recv(timeout=recv_timeout)
    assert again is not None
    assert again.arbitration_id == 0x200


def test_extended_id_filter(vcan_bus: BusFactory, recv_timeout: float, quiet_time: float) -> None:
    flt = [{"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True}]
    rx = vcan_bus(can_filters=flt)
    tx = vcan_bus()
    tx.send(can.Message(arbitration_id=0x18FE0001, is_extended_id=True, data=b"no"))
    tx.send(can.Message(arbitration_id=0x18FF1234, is_extended_id=True, data=b"yes"))
    tx.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"no"))
    got = rx.recv(timeout=recv_timeout)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data)) == (0x18FF1234, b"yes")
    assert rx.recv(timeout=quiet_time) is None


# --------------------------------------------------------------------------- CAN FD


@pytest.fixture
def fd_capable(vcan_channel: str) -> None:
    mtu = vcan0_mtu(vcan_channel)
    if mtu < CANFD_MTU:
        pytest.skip(f"{vcan_channel} has MTU {mtu}, not CAN FD: ip link set {vcan_channel} mtu 72")


@pytest.mark.usefixtures("fd_capable")
def test_can_fd_frames(vcan_bus: BusFactory, recv_timeout: float, quiet_time: float) -> None:
    tx = vcan_bus(fd=True)
    rx = vcan_bus(fd=True)
    classic = vcan_bus(fd=False)

    frames = [
        can.Message(
            arbitration_id=0x321,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=n % 2 == 0,
            data=bytes((i * 13 + n) & 0xFF for i in range(n)),
        )
        for n in FD_LENGTHS
    ]
    frames.append(
        can.Message(
            arbitration_id=0x1F000321,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            data=b"\xa5" * 64,
        )
    )
    for msg in frames:
        tx.send(msg)
    sentinel = can.Message(arbitration_id=0x322, is_extended_id=False, data=b"classic")
    tx.send(sentinel)

    got = recv_all(rx, len(frames) + 1, recv_timeout)
    for sent, rx_msg in zip(frames, got[:-1], strict=True):
        same_frame(sent, rx_msg)
        assert len(rx_msg.data) == len(sent.data)
    # An FD socket also receives classic frames, as classic frames.
    same_frame(sentinel, got[-1])
    assert not got[-1].is_fd

    # A socket without CAN_RAW_FD_FRAMES is not given FD frames at all: the kernel drops them
    # for it, so the first (and only) frame it sees is the classic one.
    first = classic.recv(timeout=recv_timeout)
    assert first is not None
    same_frame(sentinel, first)
    assert classic.recv(timeout=quiet_time) is None


@pytest.mark.usefixtures("fd_capable")
def test_classic_socket_cannot_send_fd(vcan_bus: BusFactory) -> None:
    classic = vcan_bus(fd=False)
    with pytest.raises(can.CanError):
        classic.send(
            can.Message(arbitration_id=0x10, is_fd=True, is_extended_id=False, data=bytes(16))
        )


# --------------------------------------------------------------------------- candump log

CANDUMP_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d{6})\) (?P<ch>\w+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#"
    r"(?P<body>R|#[0-9A-F](?:[0-9A-F]{2})*|(?:[0-9A-F]{2})*)(?: [RT])?$"
)


@pytest.mark.usefixtures("fd_capable")
def test_candump_log_reads_back(
    vcan_bus: BusFactory, recv_timeout: float, tmp_path: Path, vcan_channel: str
) -> None:
    path = tmp_path / "capture.log"
    frames = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF")),
        can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x12345678, is_extended_id=True, data=bytes(range(8))),
        can.Message(arbitration_id=0x7E0, is_extended_id=False, is_remote_frame=True, dlc=0),
        can.Message(
            arbitration_id=0x3C0,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(64)),
        ),
        can.Message(
            arbitration_id=0x3C1,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=False,
            data=bytes(range(100, 112)),
        ),
    ]

    rx = vcan_bus(fd=True)
    tx = vcan_bus(fd=True)
    logger = can.Logger(path)
    assert isinstance(logger, can.CanutilsLogWriter)
    buffered = can.BufferedReader()
    notifier = can.Notifier(rx, [logger, buffered])
    try:
        for msg in frames:
            tx.send(msg)
        received: list[can.Message] = []
        for _ in frames:
            got = buffered.get_message(timeout=recv_timeout)
            assert got is not None, f"only {len(received)} of {len(frames)} frames received"
            received.append(got)
    finally:
        notifier.stop()
        logger.stop()

    lines = path.read_text().splitlines()
    assert len(lines) == len(frames)
    for line in lines:
        m = CANDUMP_LINE.match(line)
        assert m is not None, f"not candump -L format: {line!r}"
        assert m["ch"] == vcan_channel
    # " T": python-can marks frames looped back from this host as sent (is_rx=False).
    assert lines[0].endswith(f" {vcan_channel} 123#DEADBEEF T")
    assert lines[4].split()[2].startswith("3C0##1000102")  # FD, BRS flag 1, then the payload
    assert lines[5].split()[2].startswith("3C1##0646566")  # FD, no flags

    read_back = list(can.LogReader(path))
    assert len(read_back) == len(frames)
    for sent, rx_msg, logged in zip(frames, received, read_back, strict=True):
        same_frame(sent, rx_msg)
        assert logged.arbitration_id == rx_msg.arbitration_id
        assert logged.is_extended_id == rx_msg.is_extended_id
        assert logged.is_remote_frame == rx_msg.is_remote_frame
        assert logged.is_fd == rx_msg.is_fd
        assert logged.bitrate_switch == rx_msg.bitrate_switch
        assert logged.channel == vcan_channel
        if not sent.is_remote_frame:
            assert bytes(logged.data) == bytes(rx_msg.data)
        assert logged.timestamp == pytest.approx(rx_msg.timestamp, abs=1e-6)
