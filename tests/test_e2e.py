"""End-to-end checks: corrupt, repeated, out-of-order, lost and stale frames."""

from __future__ import annotations

import pytest

from roller_rig.drivers.codec import Codec, FrameCodec
from roller_rig.drivers.e2e import E2EReceiver, E2ESender, E2EStatus, crc8_autosar
from roller_rig.rig.errors import ConfigError

CODEC = Codec.from_file()
DT = 1e-3


@pytest.fixture
def laser() -> FrameCodec:
    return CODEC.frame("LASER_F")


def _frames(frame: FrameCodec, n: int, start: int = 0) -> list[bytes]:
    tx = E2ESender(frame, start_counter=start)
    out = []
    for k in range(n):
        buf = bytearray(frame.length)
        tx.encode_into(buf, [0.0, 1e-5 * k, -2e-5 * k])
        out.append(bytes(buf))
    return out


def _synced(frame: FrameCodec) -> tuple[E2EReceiver, list[bytes]]:
    rx = E2EReceiver(frame, timeout=5 * DT)
    frames = _frames(frame, 40)
    assert rx.check(frames[0], 0.0) is E2EStatus.SYNC
    assert rx.check(frames[1], DT) is E2EStatus.OK
    return rx, frames


def test_crc8_autosar_check_value() -> None:
    # CRC-8/AUTOSAR catalogue check value
    assert crc8_autosar(b"123456789") == 0xDF


def test_in_sequence_frames_are_ok_across_counter_wrap(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    for k in range(2, 40):
        assert rx.check(frames[k], k * DT) is E2EStatus.OK
    c = rx.counts()
    assert (c.ok, c.sync, c.errors, c.lost) == (39, 1, 0, 0)


@pytest.mark.parametrize("byte", [0, 1, 2, 5])
def test_corrupt_frame_is_rejected(laser: FrameCodec, byte: int) -> None:
    rx, frames = _synced(laser)
    bad = bytearray(frames[2])
    bad[byte] ^= 0x10
    assert rx.check(bytes(bad), 2 * DT) is E2EStatus.CRC
    assert rx.counts().crc == 1
    assert rx.check(frames[2], 2 * DT) is E2EStatus.OK


def test_frame_of_another_id_fails_its_crc(laser: FrameCodec) -> None:
    # same layout, different DataIDList: a frame reaching the wrong id is rejected
    other = CODEC.frame("LASER_R")
    rx = E2EReceiver(laser, timeout=5 * DT)
    wrong = _frames(other, 2)
    assert rx.check(wrong[0], 0.0) is E2EStatus.CRC
    assert rx.check(wrong[1], DT) is E2EStatus.CRC


def test_wrong_length_is_rejected(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    assert rx.check(frames[2][:5], 2 * DT) is E2EStatus.LENGTH
    assert rx.counts().length == 1


def test_repeated_counter_is_rejected(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    assert rx.check(frames[1], 2 * DT) is E2EStatus.REPEATED
    assert rx.counts().repeated == 1
    assert rx.check(frames[2], 3 * DT) is E2EStatus.OK


def test_frozen_sender_is_never_accepted_even_after_timeout(laser: FrameCodec) -> None:
    rx, _ = _synced(laser)
    tx = E2ESender(laser, start_counter=7)
    tx.frozen = True
    buf = bytearray(laser.length)
    statuses = []
    for k in range(2, 30):
        tx.encode_into(buf, [0.0, 0.0, 0.0])
        statuses.append(rx.check(bytes(buf), k * DT))
        rx.stale(k * DT)
    assert E2EStatus.OK not in statuses
    assert rx.stale(30 * DT)


def test_out_of_order_frame_is_rejected(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    assert rx.check(frames[3], 2 * DT) is E2EStatus.OK  # one lost: tolerated, counted
    assert rx.counts().lost == 1
    assert rx.check(frames[2], 3 * DT) is E2EStatus.SEQUENCE  # older one arrives late
    assert rx.counts().sequence == 1
    # re-synchronisation needs two consecutive frames
    assert rx.check(frames[4], 4 * DT) is E2EStatus.SYNC
    assert rx.check(frames[5], 5 * DT) is E2EStatus.OK


def test_counter_jump_is_rejected(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    assert rx.check(frames[6], 2 * DT) is E2EStatus.SEQUENCE  # delta 5 > max_delta 2
    assert rx.check(frames[7], 3 * DT) is E2EStatus.OK


def test_max_delta_one_rejects_any_loss(laser: FrameCodec) -> None:
    rx = E2EReceiver(laser, timeout=5 * DT, max_delta=1)
    frames = _frames(laser, 5)
    rx.check(frames[0], 0.0)
    assert rx.check(frames[1], DT) is E2EStatus.OK
    assert rx.check(frames[3], 2 * DT) is E2EStatus.SEQUENCE


def test_stale_after_timeout_counts_one_episode(laser: FrameCodec) -> None:
    rx, frames = _synced(laser)
    assert not rx.stale(DT + 5 * DT)  # exactly the timeout: still fresh
    assert rx.stale(DT + 5.5 * DT)
    assert rx.stale(DT + 9 * DT)
    assert rx.counts().timeout == 1
    # after a timeout the counter is re-learned: no spurious sequence error
    assert rx.check(frames[20], 20 * DT) is E2EStatus.SYNC
    assert rx.check(frames[21], 21 * DT) is E2EStatus.OK
    assert not rx.stale(21 * DT)
    assert rx.counts().sequence == 0


def test_never_received_becomes_stale(laser: FrameCodec) -> None:
    rx = E2EReceiver(laser, timeout=5 * DT, t0=10.0)
    assert not rx.stale(10.004)
    assert rx.stale(10.006)


def test_corrupt_crc_injection(laser: FrameCodec) -> None:
    rx, _ = _synced(laser)
    tx = E2ESender(laser, start_counter=1)
    tx.corrupt_crc = True
    buf = bytearray(laser.length)
    tx.encode_into(buf, [0.0, 0.0, 0.0])
    assert rx.check(bytes(buf), 2 * DT) is E2EStatus.CRC


def test_bad_parameters_are_refused(laser: FrameCodec) -> None:
    with pytest.raises(ConfigError, match="timeout"):
        E2EReceiver(laser, timeout=0.0)
    with pytest.raises(ConfigError, match="max_delta"):
        E2EReceiver(laser, timeout=1.0, max_delta=0)
