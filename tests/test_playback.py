"""rig/tools/playback.py and `rig replay --to-bus`: the recorded frames go onto a
python-can virtual bus in log-time order, never ahead of their recorded gaps (a lower
bound, which holds on a busy machine), scaled by --speed; direction filter, stop,
errors."""

from __future__ import annotations

import itertools
import math
import time
import uuid
from pathlib import Path

import can
import pytest

from roller_rig.rig.cli import main
from roller_rig.rig.errors import ConfigError, LogFormatError, OperationError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import Recorder, RecorderConfig
from roller_rig.rig.tools.playback import play_frames, recorded_frames

REFERENCE = Path(__file__).parent / "data" / "replay" / "reference.mcap"
EARLY_S = 1e-4
"""can.MessageSync sends a frame without sleeping when at most this much is left [s]."""


def _frame_log(path: Path, gaps_ms: list[float], t0_ns: int = 1_765_000_000_000_000_000
               ) -> list[int]:
    """Frames 0x100 + i, alternately rx and tx, after the given gaps; their log times."""
    rec = Recorder(RecorderConfig())
    rx = rec.register_frame_channel("/can/rx", bus="t", direction="rx")
    tx = rec.register_frame_channel("/can/tx", bus="t", direction="tx")
    rec.start(path)
    t = t0_ns
    times = []
    for i, g in enumerate([0.0, *gaps_ms]):
        t += round(g * 1e6)
        times.append(t)
        rec.push_frame(rx if i % 2 == 0 else tx, t, 0x100 + i, False, False, False, 2,
                       bytes([i, 255 - i]))
    rec.stop()
    return times


@pytest.fixture
def channel() -> str:
    return f"play{uuid.uuid4().hex[:8]}"


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (m := bus.recv(0.0)) is not None:
        got.append(m)
    return got


def test_frames_keep_order_and_never_run_ahead(tmp_path: Path, channel: str) -> None:
    path = tmp_path / "frames.mcap"
    gaps = [20.0, 5.0, 40.0, 10.0, 30.0, 15.0, 25.0]
    times = _frame_log(path, gaps)
    frames = recorded_frames(path)
    off = logread.epoch_offset_ns(logread.read_info(path).metadata)  # log time: Unix epoch
    assert [f.t_ns - off for f in frames] == times
    with can.Bus(interface="virtual", channel=channel) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        before = time.time()
        res = play_frames(frames, tx, speed=1.0)
        got = _drain(rx)  # the virtual bus stamps each frame with time.time() at its send
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(len(times))]
    assert [bytes(m.data) for m in got] == [bytes([i, 255 - i]) for i in range(len(times))]
    sent = [m.timestamp - before for m in got]
    due = [(t - times[0]) * 1e-9 for t in times]
    # no frame went out before its recorded offset from the start
    assert all(s >= d - EARLY_S for s, d in zip(sent, due, strict=True)), (sent, due)
    assert res.frames == len(times) and res.span_s == pytest.approx(sum(gaps) * 1e-3)
    assert res.wall_s >= res.span_s - EARLY_S and res.max_late_s >= 0.0


class _FakeClock:
    """time.perf_counter, time.time and time.sleep of a clock that moves only by sleeps:
    the sends then happen exactly when can.MessageSync schedules them."""

    def __init__(self) -> None:
        self.now = 1000.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


def _fake_time(monkeypatch: pytest.MonkeyPatch) -> _FakeClock:
    """Install a fake clock (after the recording is written: the recorder keeps time)."""
    clock = _FakeClock()
    monkeypatch.setattr(time, "perf_counter", clock.clock)
    monkeypatch.setattr(time, "time", clock.clock)
    monkeypatch.setattr(time, "sleep", clock.sleep)
    return clock


@pytest.mark.parametrize("speed", [1.0, 2.0, 0.5])
def test_speed_divides_the_recorded_gaps(tmp_path: Path, channel: str, speed: float,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "frames.mcap"
    # 90 s: longer than MessageSync's default skip (60 s); played as recorded
    gaps = [20.0, 5.0, 90_000.0, 10.0]
    times = _frame_log(path, gaps)
    frames = recorded_frames(path)
    fake = _fake_time(monkeypatch)
    start = fake.now
    with can.Bus(interface="virtual", channel=channel) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        res = play_frames(frames, tx, speed=speed)
        got = _drain(rx)
    sent = [m.timestamp - start for m in got]
    assert sent == pytest.approx([(t - times[0]) * 1e-9 / speed for t in times], abs=1e-9)
    assert res.wall_s == pytest.approx(sum(gaps) * 1e-3 / speed)
    assert res.span_s == pytest.approx(sum(gaps) * 1e-3)
    assert res.max_late_s == pytest.approx(0.0, abs=1e-9)  # every send on time


def test_stop_ends_the_playback_before_the_next_frame(tmp_path: Path, channel: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "frames.mcap"
    _frame_log(path, [10.0] * 5)
    frames = recorded_frames(path)
    _fake_time(monkeypatch)
    with can.Bus(interface="virtual", channel=channel) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        n = itertools.count()
        res = play_frames(frames, tx, should_stop=lambda: next(n) >= 2)
        got = _drain(rx)
    assert res.frames == 2 and [m.arbitration_id for m in got] == [0x100, 0x101]
    assert res.span_s == pytest.approx(0.010)


def test_bad_speed_and_a_refusing_bus(tmp_path: Path, channel: str) -> None:
    path = tmp_path / "frames.mcap"
    _frame_log(path, [1.0])
    frames = recorded_frames(path)
    with can.Bus(interface="virtual", channel=channel) as tx:
        for bad in (0.0, -1.0, math.inf, math.nan):
            with pytest.raises(ConfigError, match="--speed must be a finite number > 0"):
                play_frames(frames, tx, speed=bad)
    with pytest.raises(OperationError, match=r"sending frame 0 \(id 0x100\) failed"):
        play_frames(frames, tx)  # shut down: python-can raises CanOperationError
    with pytest.raises(ConfigError, match="direction must be rx, tx or both"):
        recorded_frames(path, "up")


def test_cli_plays_one_direction_at_a_speed(tmp_path: Path, channel: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "frames.mcap"
    _frame_log(path, [40.0, 40.0, 40.0, 40.0])
    with can.Bus(interface="virtual", channel=channel) as rx:
        t0 = time.perf_counter()
        assert main(["replay", str(path), "--to-bus", "--interface", "virtual",
                     "--channel", channel, "--speed", "2", "--direction", "rx"]) == 0
        wall = time.perf_counter() - t0
        got = _drain(rx)
    assert [m.arbitration_id for m in got] == [0x100, 0x102, 0x104]  # the rx frames only
    assert wall >= 0.080 - EARLY_S  # 160 ms of log at speed 2
    out = capsys.readouterr().out
    assert "playing 3 rx frame(s)" in out and "at speed 2) onto virtual:" in out
    assert "sent 3 frame(s)" in out and "(log span 0.160 s)" in out
    assert main(["replay", str(path), "--to-bus", "--interface", "virtual",
                 "--channel", channel, "--speed", "0"]) == 2
    captured = capsys.readouterr()
    assert "--speed must be a finite number > 0" in captured.err
    assert captured.out == ""  # refused before the bus was opened


def test_no_frames_to_play(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/a", "t.A", ["x"])
    path = tmp_path / "noframes.mcap"
    rec.start(path)
    rec.push(cid, 1, (1.0,))
    rec.stop()
    with pytest.raises(LogFormatError, match="no CAN frame channel"):
        recorded_frames(path)
    assert main(["replay", str(path), "--to-bus", "--interface", "virtual"]) == 2
    assert "no CAN frame channel" in capsys.readouterr().err
    only_rx = tmp_path / "rx.mcap"
    _frame_log(only_rx, [])
    with pytest.raises(LogFormatError, match="no tx CAN frames to play"):
        recorded_frames(only_rx, "tx")


def test_frames_of_the_reference_log() -> None:
    rx = recorded_frames(REFERENCE, "rx")
    both = recorded_frames(REFERENCE, "both")
    assert 0 < len(rx) < len(both)
    assert all(a.t_ns <= b.t_ns for a, b in itertools.pairwise(both))
    assert {f.direction for f in both} == {"rx", "tx"}
    assert len(both) == sum(1 for _ in logread.iter_frames(REFERENCE))
