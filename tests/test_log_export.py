"""``rig log export --format candump|asc|blf``: each file read back with python-can's own
reader gives the recorded frames: ids, data, flags, direction, channel and log times (to
each format's resolution); old recordings (monotonic log time) and ambiguous files warn."""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from can.util import channel2int

from roller_rig.rig.cli import main
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import Recorder, RecorderConfig

OLD = Path(__file__).parent / "data" / "replay" / "reference.mcap"
"""A recording made before log times were Unix epoch: its log times are the monotonic clock."""
BUS = "can2"  # not python-can's default channel of any format


@dataclass(frozen=True)
class F:
    """A frame to record: its channel's direction, time after the start [ns], the frame."""

    direction: str
    dt_ns: int
    can_id: int
    data: bytes
    fd: bool = False
    ext: bool = False
    err: bool = False
    brs: bool = False
    esi: bool = False


FRAMES = [
    F("rx", 0, 0x123, bytes.fromhex("DEADBEEF")),
    F("tx", 1_000, 0x7FF, b""),
    F("rx", 2_000_400, 0x1ABCDEF0, bytes(range(8)), ext=True),  # sub-microsecond time
    F("tx", 3_000_000, 0x101, bytes(range(12)), fd=True, brs=True),
    F("rx", 4_999_999, 0x18DAF110, bytes(range(64)), fd=True, ext=True, brs=True, esi=True),
    F("rx", 5_000_000, 0x005, bytes(range(20, 28)), fd=True, esi=True),
    F("rx", 7_250_000, 0x004, bytes([0, 4, 0, 0, 0, 0, 0, 0]), err=True),  # CAN_ERR_CRTL
    F("tx", 1_000_000_000, 0x7E0, bytes([2, 1, 0x0D])),
]


def _record(path: Path, frames: list[F], bus: str = BUS, tx_bus: str = "") -> int:
    """Record ``frames`` (pushed on the monotonic clock, as the daemon stamps them);
    returns the Unix epoch log time [ns] of a frame with ``dt_ns = 0``."""
    t0 = time.monotonic_ns()
    rec = Recorder(RecorderConfig(chunk_size=2048))
    ch = {
        "rx": rec.register_frame_channel("/can/rx", bus=bus, direction="rx"),
        "tx": rec.register_frame_channel("/can/tx", bus=tx_bus or bus, direction="tx"),
    }
    rec.start(path)
    for f in frames:
        rec.push_frame(
            ch[f.direction], t0 + f.dt_ns, f.can_id, f.fd, f.ext, f.err, len(f.data), f.data,
            f.brs, f.esi,
        )
    assert rec.stop().state == "stopped"
    return t0 + logread.epoch_offset_ns(logread.read_info(path).metadata)


def _export(tmp_path: Path, log: Path, fmt: str, *extra: str) -> Path:
    out = tmp_path / f"frames.{fmt}"
    assert main(["log", "export", str(log), "--format", fmt, "-o", str(out), *extra]) == 0
    return out


def _read(fmt: str, path: Path, **kwargs: bool) -> list[can.Message]:
    reader = {"candump": can.CanutilsLogReader, "asc": can.ASCReader, "blf": can.BLFReader}
    with reader[fmt](str(path), **kwargs) as r:
        return list(r)


def _check_frames(fmt: str, msgs: list[can.Message], frames: list[F], bus: str) -> None:
    """What each python-can reader gives back of the recorded frames (times aside)."""
    assert len(msgs) == len(frames)
    for msg, f in zip(msgs, frames, strict=True):
        assert msg.is_error_frame == f.err
        if f.err:
            # candump keeps only the error flag (python-can writes CAN_ERR_BUSERROR),
            # ASC "ErrorFrame" and its channel, BLF its id and data too.
            if fmt == "blf":
                assert (msg.arbitration_id, bytes(msg.data)) == (f.can_id, f.data)
            if fmt != "candump":
                assert msg.channel == channel2int(bus)
            continue
        assert msg.arbitration_id == f.can_id
        assert bytes(msg.data) == f.data and msg.dlc == len(f.data)
        assert (msg.is_fd, msg.is_extended_id) == (f.fd, f.ext)
        assert (msg.bitrate_switch, msg.error_state_indicator) == (f.brs, f.esi)
        assert msg.is_rx == (f.direction == "rx")
        assert msg.channel == (bus if fmt == "candump" else channel2int(bus))


@pytest.mark.parametrize("fmt", ["candump", "asc", "blf"])
def test_export_reads_back_with_python_can(tmp_path: Path, fmt: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    t0 = _record(log, FRAMES)
    out = _export(tmp_path, log, fmt)
    assert capsys.readouterr().err == ""  # a Unix-time recording: no warning
    msgs = _read(fmt, out)
    _check_frames(fmt, msgs, FRAMES, BUS)
    got = [m.timestamp for m in msgs]
    want = [(t0 + f.dt_ns) * 1e-9 for f in FRAMES]
    assert abs(want[0] - time.time()) < 600.0  # today's date, not the monotonic clock
    if fmt == "asc":
        # ASC: times after the first frame in microseconds; the start (its trigger
        # block's date) in milliseconds, read back with relative_timestamp=False.
        first = t0 * 1e-9
        assert got == pytest.approx([w - first for w in want], abs=1e-6)
        # The start date has milliseconds, but python-can 4.6.1's ASCWriter writes them
        # without leading zeros (.81 for .081 s: docs/logging.md), so absolute times
        # read back up to 1 s off when the start's milliseconds are below 100.
        absolute = [m.timestamp for m in _read(fmt, out, relative_timestamp=False)]
        late = 0.9 if int(first * 1000) % 1000 < 100 else 0.0
        assert all(w - 1e-3 < a <= w + late + 1e-6
                   for a, w in zip(absolute, want, strict=True))
    else:
        # candump: microseconds; BLF: nanoseconds after a millisecond start, through
        # python-can's float seconds (about 0.2 us at today's Unix time)
        assert got == pytest.approx(want, abs=1e-6)


def test_candump_lines_are_candump_l(tmp_path: Path) -> None:
    log = tmp_path / "r.mcap"
    t0 = _record(log, FRAMES)
    lines = [line.split(" ", 1) for line in
             _export(tmp_path, log, "candump").read_text().splitlines()]
    for (stamp, _), f in zip(lines, FRAMES, strict=True):
        # "(seconds.microseconds)" of Unix time
        assert re.fullmatch(r"\(\d{10}\.\d{6}\)", stamp), stamp
        assert float(stamp[1:-1]) == pytest.approx((t0 + f.dt_ns) * 1e-9, abs=1e-6)
    assert lines[0][1] == "can2 123#DEADBEEF R"
    assert lines[2][1] == "can2 1ABCDEF0#0001020304050607 R"
    assert lines[3][1] == "can2 101##1000102030405060708090A0B T"
    assert lines[6][1] == "can2 20000080#0004000000000000"  # error frame


def test_asc_to_stdout_is_complete(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    log = tmp_path / "r.mcap"
    _record(log, FRAMES)
    assert main(["log", "export", str(log), "--format", "asc", "--topic", "/can/tx"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("date ") and out.endswith("End TriggerBlock\n")
    print("stdout still open")  # the writer's close left stdout usable
    assert capsys.readouterr().out == "stdout still open\n"
    text = tmp_path / "tx.asc"
    text.write_text(out)
    tx = [f for f in FRAMES if f.direction == "tx"]
    _check_frames("asc", _read("asc", text), tx, BUS)


@pytest.mark.parametrize("fmt", ["candump", "asc", "blf"])
def test_old_recording_warns_and_keeps_its_log_time(
    tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _export(tmp_path, OLD, fmt)
    err = capsys.readouterr().err
    assert err.startswith("warning: ") and "before 2000-01-01" in err
    assert "monotonic clock" in err and err.count("\n") == 1
    frames = list(logread.iter_frames(OLD))
    msgs = _read(fmt, out)
    assert [m.arbitration_id for m in msgs] == [f.can_id for f in frames]
    want = [f.t_ns * 1e-9 for f in frames]
    got = [m.timestamp for m in msgs]
    if fmt == "candump":
        assert got == pytest.approx(want, abs=1e-6)  # the monotonic clock as it was
    else:
        # ASC: after the first frame; BLF: after the first frame's millisecond, since
        # its header cannot hold a date before 1990
        t0 = frames[0].t_ns
        start = t0 * 1e-9 if fmt == "asc" else (t0 // 1_000_000) * 1e-3
        assert got == pytest.approx([w - start for w in want], abs=1e-6)


def test_blf_needs_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    _record(log, FRAMES)
    assert main(["log", "export", str(log), "--format", "blf"]) == 2
    assert "--format blf needs -o/--output FILE" in capsys.readouterr().err
    bad = tmp_path / "no-such-dir" / "x.blf"
    assert main(["log", "export", str(log), "--format", "blf", "-o", str(bad)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_two_buses_on_one_asc_channel_warn(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    _record(log, FRAMES, bus="can0", tx_bus="vcan0")
    _export(tmp_path, log, "asc")
    err = capsys.readouterr().err
    assert "buses 'can0' and 'vcan0' are the same channel (1) in the ASC file" in err
    assert err.count("\n") == 1  # once, not per frame
    _export(tmp_path, log, "candump")  # candump keeps bus names
    assert capsys.readouterr().err == ""


def test_frames_out_of_time_order_warn(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    frames = [F("rx", 5_000, 0x10, b"\x01"), F("tx", 2_000, 0x11, b"\x02"),
              F("rx", 6_000, 0x12, b"\x03")]
    t0 = _record(log, frames)
    out = _export(tmp_path, log, "blf")
    assert "1 frame(s) have a log time earlier" in capsys.readouterr().err
    got = [m.timestamp for m in _read("blf", out)]
    assert got == pytest.approx([(t0 + f.dt_ns) * 1e-9 for f in frames], abs=1e-6)
