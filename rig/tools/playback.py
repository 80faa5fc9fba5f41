"""A recording's CAN frames as python-can messages, and their timed playback onto a bus.

``rig replay LOG.mcap --to-bus`` (docs/logging.md "Replay"): :func:`recorded_frames`
reads the raw frames of the ``rig.CanFrame`` channels (rx, tx or both) in log-time
order, and :func:`play_frames` sends them onto a python-can bus with their recorded
relative timing divided by ``speed``, as can-utils' canplayer does. The timing is
python-can's :class:`can.MessageSync`: every frame is scheduled against the start of
the playback (errors do not accumulate) and waited for with ``time.sleep``; gaps are
played as recorded, however long.

:func:`frame_message` is the one conversion of a recorded frame into a
:class:`can.Message`; ``rig log export`` writes these messages with python-can's log
writers.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from roller_rig.rig.errors import ConfigError, LogFormatError, OperationError
from roller_rig.rig.recording.reader import CanFrameRecord, iter_frames

DIRECTIONS = ("rx", "tx", "both")
"""Which recorded frames: rx (received by the recording process), tx (sent by it), both."""


def frame_message(f: CanFrameRecord) -> can.Message:
    """The recorded frame as a python-can message.

    timestamp: the frame's log time [s] (``t_ns / 1e9``, the nearest float); channel:
    the recorded bus name; is_rx: the channel's direction is ``rx``; id, extended id,
    error frame, CAN FD, bit-rate switch, error-state indicator, dlc (in bytes) and data
    as recorded.
    """
    return can.Message(
        timestamp=f.t_ns / 1_000_000_000,
        arbitration_id=f.can_id,
        is_extended_id=f.is_extended,
        is_error_frame=f.is_error,
        is_fd=f.is_fd,
        bitrate_switch=f.bitrate_switch,
        error_state_indicator=f.error_state_indicator,
        is_rx=f.direction == "rx",
        channel=f.bus,
        dlc=f.dlc,
        data=f.data,
    )


def recorded_frames(path: str | Path, direction: str = "both") -> list[CanFrameRecord]:
    """The recording's CAN frames of ``direction`` (rx, tx or both), in log-time order
    (file order within one log time). Raises :class:`LogFormatError` when there is no
    such frame, :class:`ConfigError` for another ``direction``."""
    if direction not in DIRECTIONS:
        raise ConfigError(f"direction must be rx, tx or both, got {direction!r}")
    frames = [f for f in iter_frames(path) if direction == "both" or f.direction == direction]
    if not frames:
        which = "" if direction == "both" else f"{direction} "
        raise LogFormatError(f"{path}: no {which}CAN frames to play")
    frames.sort(key=lambda f: f.t_ns)  # stable: file order within one log time
    return frames


@dataclass(frozen=True)
class PlayResult:
    """What :func:`play_frames` sent.

    frames: how many; span_s: log time from the first to the last one sent [s];
    wall_s: wall time of the playback [s]; max_late_s: the largest delay of a send
    after its scheduled time [s] (0 when none was late).
    """

    frames: int
    span_s: float
    wall_s: float
    max_late_s: float


def check_speed(speed: float) -> None:
    """Raise :class:`ConfigError` unless ``speed`` is a finite number > 0."""
    if not 0.0 < speed < float("inf"):
        raise ConfigError(f"--speed must be a finite number > 0, got {speed}")


def play_frames(
    frames: Sequence[CanFrameRecord],
    bus: can.BusABC,
    speed: float = 1.0,
    *,
    should_stop: Callable[[], bool] = lambda: False,
) -> PlayResult:
    """Send ``frames`` (in the given order) on ``bus`` keeping their relative log-time
    spacing divided by ``speed`` (2.0 = twice as fast), through :class:`can.MessageSync`.

    Each message goes out stamped with the wall clock (``time.time()``) at its send, as
    a live sender's frames are. ``should_stop`` is polled before every send (SIGINT
    handling: a stop takes effect when the next frame is due). Raises
    :class:`ConfigError` for a ``speed`` that is not a finite number > 0 and
    :class:`OperationError` when the bus refuses a frame.
    """
    check_speed(speed)
    if not frames:
        return PlayResult(0, 0.0, 0.0, 0.0)
    t0_ns = frames[0].t_ns
    per_s = speed * 1e9  # log nanoseconds per second of playback

    def scheduled() -> Iterator[can.Message]:
        for f in frames:
            msg = frame_message(f)
            msg.timestamp = (f.t_ns - t0_ns) / per_s  # due time after the start [s]
            yield msg

    sent = 0
    last_ns = t0_ns
    max_late = 0.0
    # skip=0: play every gap as recorded (MessageSync shortens gaps over `skip` s).
    sync = can.MessageSync(scheduled(), timestamps=True, skip=0.0)
    start = time.perf_counter()  # MessageSync's own start is a few us later
    for f, msg in zip(frames, sync, strict=True):
        late = time.perf_counter() - start - msg.timestamp
        if should_stop():
            break
        if late > max_late:
            max_late = late
        msg.timestamp = time.time()
        try:
            bus.send(msg)
        except can.CanError as exc:
            raise OperationError(f"sending frame {sent} (id 0x{f.can_id:X}) failed: {exc}") from exc
        sent += 1
        last_ns = f.t_ns
    wall = time.perf_counter() - start
    return PlayResult(sent, (last_ns - t0_ns) * 1e-9, wall, max_late)
