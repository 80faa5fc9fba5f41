"""Bus load against hand-computed frame lengths."""

from __future__ import annotations

import pytest

from roller_rig.drivers.busload import (
    FrameSpec,
    bus_load,
    classic_frame_bits,
    fd_frame_bits,
    fd_length,
    specs_from_codec,
)
from roller_rig.drivers.codec import Codec
from roller_rig.rig.cli import main
from roller_rig.rig.errors import ConfigError


def test_classic_standard_frames() -> None:
    # g = 34: 34 + 8n + 13 + floor((34 + 8n - 1) / 4)
    assert classic_frame_bits(8) == 34 + 64 + 13 + 24  # 135
    assert classic_frame_bits(0) == 34 + 0 + 13 + 8  # 55
    assert classic_frame_bits(6) == 34 + 48 + 13 + 20  # 115
    assert classic_frame_bits(4) == 95


def test_classic_extended_frames() -> None:
    # g = 54
    assert classic_frame_bits(8, extended=True) == 54 + 64 + 13 + 29  # 160
    assert classic_frame_bits(0, extended=True) == 54 + 13 + 13  # 80


def test_classic_refuses_more_than_8_bytes() -> None:
    with pytest.raises(ConfigError, match=r"0\.\.8"):
        classic_frame_bits(9)


def test_fd_lengths_round_up() -> None:
    assert [fd_length(n) for n in (0, 8, 9, 13, 17, 33, 64)] == [0, 8, 12, 16, 20, 48, 64]
    with pytest.raises(ConfigError):
        fd_length(65)


def test_fd_frame_bits_by_phase() -> None:
    # 8 bytes, 11-bit id: nominal 17 + floor(16/4)=4 + 12 = 33;
    # data: 5 + 64 = 69, + ceil(69/4) = 18, + stuff count 4 + CRC-17 + 6 fixed + delim 1
    assert fd_frame_bits(8) == (33, 69 + 18 + 4 + 17 + 6 + 1)
    # 64 bytes: CRC-21 with 7 fixed stuff bits: 517 + 130 + 4 + 21 + 7 + 1
    assert fd_frame_bits(64) == (33, 517 + 130 + 4 + 21 + 7 + 1)
    # extended id: arbitration 36 bits + floor(35/4) = 8 stuff bits + 12
    assert fd_frame_bits(8, extended=True)[0] == 36 + 8 + 12


def test_load_of_known_set() -> None:
    frames = [
        FrameSpec("A", 0x100, 8, False, 1e-3),  # 135 us per ms
        FrameSpec("B", 0x101, 0, False, 10e-3),  # 55 us per 10 ms
        FrameSpec("E", 0x102, 8, False, None),  # event frame: not counted
    ]
    load = bus_load(frames, bitrate=1_000_000)
    assert load.total == pytest.approx(0.135 + 0.0055)
    assert load.event_frames == ("E",)
    half = bus_load(frames, bitrate=500_000)
    assert half.total == pytest.approx(2 * load.total)
    fd = bus_load(frames, bitrate=1_000_000, fd=True, data_bitrate=5_000_000)
    assert fd.frames[0].time == pytest.approx(33e-6 + 115 / 5e6)


def test_default_protocol_meets_the_50_percent_budget() -> None:
    load = bus_load(specs_from_codec(Codec.from_file().frames), bitrate=1_000_000)
    # 1 ms: torque (8 B, 135 bit) + 2 lasers (6 B, 115 bit) = 365 bit = 36.5 %;
    # 10 ms: 4 motors (115) + roller (95) + ctrl (8 B, 135) + plant (105) = 795 bit = 7.95 %
    assert load.total == pytest.approx(0.4445)
    assert load.total <= 0.5


def test_cli_prints_total_and_checks_limit(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload"]) == 0
    out = capsys.readouterr().out
    assert "total load: 44.45 %" in out
    assert main(["busload", "--bitrate", "500000"]) == 1
    assert main(["busload", "--fd", "--data-bitrate", "5000000"]) == 0
    assert "CAN FD" in capsys.readouterr().out


def test_cli_missing_dbc(capsys: pytest.CaptureFixture[str], tmp_path: object) -> None:
    assert main(["busload", "--dbc", "/nonexistent/x.dbc"]) == 2
    assert "DBC file not found" in capsys.readouterr().err
