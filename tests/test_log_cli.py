"""``rig log info`` and ``rig log export`` (csv, candump through stdout and a topic,
errors); the frame formats read back by python-can: tests/test_log_export.py."""

from __future__ import annotations

import csv
import re
import time
from pathlib import Path

import can
import pytest

from roller_rig.rig.cli import main
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.catalogue import TransitionChannel
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig

T0 = 1_436_509_052_249_713_000  # the candump example's time [ns]

class _Transitions(TransitionChannel):
    topic = "/rig/state/transitions"


FRAMES = [
    # (channel, dt_ns, id, fd, ext, brs, esi, data)
    ("rx", 0, 0x123, False, False, False, False, bytes.fromhex("DEADBEEF")),
    ("tx", 1_000, 0x7FF, False, False, False, False, b""),
    ("rx", 2_000, 0x1ABCDEF0, False, True, False, False, bytes(range(8))),
    ("tx", 3_000, 0x101, True, False, True, False, bytes(range(12))),
    ("rx", 4_000, 0x18DAF110, True, True, True, True, bytes(range(64))),
    ("rx", 5_000, 0x005, True, False, False, True, bytes(range(20, 28))),
]


def _seconds(stamp: str) -> float:
    """The time of a candump -L stamp "(1436509052.249713)" [s]; checks its format."""
    assert re.fullmatch(r"\(\d+\.\d{6}\)", stamp), stamp
    return float(stamp[1:-1])


def _record(path: Path) -> int:
    """Record FRAMES and /laser; returns the log time (Unix epoch [ns]) of the first."""
    m0 = time.monotonic_ns()  # the recorder's producers stamp on the monotonic clock
    rec = Recorder(RecorderConfig(chunk_size=2048))
    rx = rec.register_frame_channel("/can/rx", bus="vcan0", direction="rx")
    tx = rec.register_frame_channel("/can/tx", bus="vcan0", direction="tx")
    lz = rec.register_channel(
        "/laser",
        "rig.Laser",
        [Field("y_f", unit="m"), Field("ok", "boolean"), Field("n", "integer")],
    )
    tr = _Transitions.register(rec)
    rec.start(path)
    for ch, dt, can_id, fd, ext, brs, esi, data in FRAMES:
        rec.push_frame(
            rx if ch == "rx" else tx, m0 + dt, can_id, fd, ext, False, len(data), data, brs, esi
        )
    for i in range(50):
        rec.push(lz, m0 + i * 1_000_000, (0.001 * i, i % 3 == 0, i))
    rec.push(tr, m0 + 10, ("DISABLED", "READY", "operator enable"))
    assert rec.stop().state == "stopped"
    return m0 + logread.epoch_offset_ns(logread.read_info(path).metadata)


def test_info_lists_channels_counts_drops_transitions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "r.mcap"
    _record(path)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "complete (clean stop)" in out
    assert "drops:     0" in out
    lines = {line.split()[1]: line.split() for line in out.splitlines() if line.startswith("    ")}
    assert lines["/can/rx"][2:4] == ["rig.CanFrame", "4"]
    assert lines["/can/tx"][3] == "2" and lines["/laser"][3] == "50"
    assert "DISABLED -> READY  (operator enable)" in out
    assert "duration:  0.049 s" in out


def test_info_on_a_cut_file_says_truncated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "r.mcap"
    _record(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    assert main(["log", "info", str(path)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


def test_export_csv_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    t0 = _record(path)
    out = tmp_path / "laser.csv"
    assert (
        main(["log", "export", str(path), "--format", "csv", "--topic", "/laser", "-o", str(out)])
        == 0
    )
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["t_ns", "y_f", "ok", "n"]
    assert len(rows) == 50
    assert [int(r["t_ns"]) for r in rows] == [t0 + i * 1_000_000 for i in range(50)]
    assert [float(r["y_f"]) for r in rows] == [0.001 * i for i in range(50)]
    assert [r["ok"] for r in rows[:4]] == ["1", "0", "0", "1"]
    assert [int(r["n"]) for r in rows] == list(range(50))


def test_export_candump_is_read_by_python_can(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    t0 = _record(path)
    out = tmp_path / "frames.log"
    assert main(["log", "export", str(path), "--format", "candump", "-o", str(out)]) == 0
    first = out.read_text().splitlines()[0]
    stamp, rest = first.split(" ", 1)
    assert rest == "vcan0 123#DEADBEEF R"
    assert _seconds(stamp) == pytest.approx(t0 * 1e-9, abs=1e-6)
    msgs = list(can.LogReader(str(out)))  # chosen by the .log suffix: candump -L
    assert len(msgs) == len(FRAMES)
    for msg, (ch, dt, can_id, fd, ext, brs, esi, data) in zip(msgs, FRAMES, strict=True):
        assert msg.arbitration_id == can_id
        assert bytes(msg.data) == data and msg.dlc == len(data)
        assert (msg.is_fd, msg.is_extended_id) == (fd, ext)
        assert (msg.bitrate_switch, msg.error_state_indicator) == (brs, esi)
        assert msg.is_rx == (ch == "rx") and msg.channel == "vcan0"
        assert msg.timestamp == pytest.approx((t0 + dt) * 1e-9, abs=1e-6)


def test_export_candump_of_one_topic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.mcap"
    t0 = _record(path)
    assert main(["log", "export", str(path), "--format", "candump", "--topic", "/can/tx"]) == 0
    lines = [line.split(" ", 1) for line in capsys.readouterr().out.splitlines()]
    assert [rest for _, rest in lines] == [
        "vcan0 7FF# T",
        "vcan0 101##1000102030405060708090A0B T",
    ]
    for (stamp, _), dt in zip(lines, (1_000, 3_000), strict=True):
        assert _seconds(stamp) == pytest.approx((t0 + dt) * 1e-9, abs=1e-6)


def test_export_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.mcap"
    _record(path)
    assert main(["log", "export", str(path), "--format", "csv"]) == 2
    assert "needs --topic" in capsys.readouterr().err
    assert main(["log", "export", str(path), "--format", "csv", "--topic", "/x"]) == 2
    assert "no topic '/x'" in capsys.readouterr().err
    assert main(["log", "info", str(tmp_path / "none.mcap")]) == 2
    assert "cannot open" in capsys.readouterr().err
    only = tmp_path / "noframes.mcap"
    rec = Recorder()
    cid = rec.register_channel("/a", "t.A", ["x"])
    rec.start(only)
    rec.push(cid, T0, (1.0,))
    rec.stop()
    for fmt in ("candump", "asc"):
        assert main(["log", "export", str(only), "--format", fmt]) == 2
        assert "no CAN frame channel" in capsys.readouterr().err
    assert main(["log", "export", str(path), "--format", "blf", "-o", str(tmp_path / "x.blf"),
                 "--topic", "/laser"]) == 2
    assert "'/laser' is not a CAN frame channel" in capsys.readouterr().err
