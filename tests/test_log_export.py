"""``rig log export --format candump|asc|blf``: each file read back with python-can's own
reader gives the recorded frames: ids, data, flags, direction, channel and log times (to
each format's resolution); old recordings (monotonic log time) and ambiguous files warn."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from can.util import channel2int

from roller_rig.rig.cli import main
from roller_rig.rig.recording.recorder import Recorder, RecorderConfig

T0 = 1_765_000_000_123_456_000  # 2025-12-06 [ns]: a Unix-time recording
T0_OLD = 20_741_781_224_600  # an old recording's first log time: the monotonic clock [ns]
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


def _record(path: Path, t0: int, frames: list[F], bus: str = BUS, tx_bus: str = "") -> None:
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
    _record(log, T0, FRAMES)
    out = _export(tmp_path, log, fmt)
    assert capsys.readouterr().err == ""  # a Unix-time recording: no warning
    msgs = _read(fmt, out)
    _check_frames(fmt, msgs, FRAMES, BUS)
    got = [m.timestamp for m in msgs]
    want = [(T0 + f.dt_ns) * 1e-9 for f in FRAMES]
    if fmt == "asc":
        # ASC: times after the first frame in microseconds; the start (its trigger
        # block's date) in milliseconds, read back with relative_timestamp=False.
        first = T0 * 1e-9
        assert got == pytest.approx([w - first for w in want], abs=1e-6)
        absolute = [m.timestamp for m in _read(fmt, out, relative_timestamp=False)]
        assert all(w - 1e-3 < a <= w + 1e-6 for a, w in zip(absolute, want, strict=True))
    else:
        # candump: microseconds; BLF: nanoseconds after a millisecond start, through
        # python-can's float seconds (about 0.2 us at today's Unix time)
        assert got == pytest.approx(want, abs=1e-6)


def test_candump_lines_are_candump_l(tmp_path: Path) -> None:
    log = tmp_path / "r.mcap"
    _record(log, T0, FRAMES)
    lines = _export(tmp_path, log, "candump").read_text().splitlines()
    assert lines[0] == "(1765000000.123456) can2 123#DEADBEEF R"
    assert lines[2] == "(1765000000.125456) can2 1ABCDEF0#0001020304050607 R"
    assert lines[3] == "(1765000000.126456) can2 101##1000102030405060708090A0B T"
    assert lines[6] == "(1765000000.130706) can2 20000080#0004000000000000"  # error frame


def test_asc_to_stdout_is_complete(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    log = tmp_path / "r.mcap"
    _record(log, T0, FRAMES)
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
    log = tmp_path / "old.mcap"
    _record(log, T0_OLD, FRAMES)
    out = _export(tmp_path, log, fmt)
    err = capsys.readouterr().err
    assert err.startswith("warning: ") and "before 2000-01-01" in err
    assert "monotonic clock" in err and err.count("\n") == 1
    msgs = _read(fmt, out)
    _check_frames(fmt, msgs, FRAMES, BUS)
    want = [(T0_OLD + f.dt_ns) * 1e-9 for f in FRAMES]
    got = [m.timestamp for m in msgs]
    if fmt == "candump":
        assert got == pytest.approx(want, abs=1e-6)  # the monotonic clock as it was
    else:
        # ASC: after the first frame; BLF: after the first frame's millisecond, since
        # its header cannot hold a date before 1990
        start = T0_OLD * 1e-9 if fmt == "asc" else (T0_OLD // 1_000_000) * 1e-3
        assert got == pytest.approx([w - start for w in want], abs=1e-6)


def test_blf_needs_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    _record(log, T0, FRAMES)
    assert main(["log", "export", str(log), "--format", "blf"]) == 2
    assert "--format blf needs -o/--output FILE" in capsys.readouterr().err
    bad = tmp_path / "no-such-dir" / "x.blf"
    assert main(["log", "export", str(log), "--format", "blf", "-o", str(bad)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_two_buses_on_one_asc_channel_warn(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "r.mcap"
    _record(log, T0, FRAMES, bus="can0", tx_bus="vcan0")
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
    _record(log, T0, frames)
    out = _export(tmp_path, log, "blf")
    assert "1 frame(s) have a log time earlier" in capsys.readouterr().err
    got = [m.timestamp for m in _read("blf", out)]
    assert got == pytest.approx([(T0 + f.dt_ns) * 1e-9 for f in frames], abs=1e-6)
