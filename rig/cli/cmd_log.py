"""``rig log``: look into a recording (info) and convert it (export to csv, or its CAN
frames to candump, ASC or BLF through python-can's log writers)."""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, TextIO, cast

from roller_rig.rig.errors import LogFormatError

if TYPE_CHECKING:
    import can

NAME = "log"
HELP = "inspect and export MCAP recordings (info, export)"

FRAME_FORMATS = ("candump", "asc", "blf")
"""The CAN-frame export formats: python-can's CanutilsLogWriter, ASCWriter, BLFWriter."""

PLAUSIBLE_EPOCH_NS = 946_684_800 * 1_000_000_000
"""2000-01-01 00:00 UTC [ns]: log times below it are not Unix time (an old recording
whose log time is the monotonic clock)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    info = sub.add_parser(
        "info", help="channels, counts, duration, drops, faults and state transitions"
    )
    info.add_argument("log", type=Path, metavar="LOG.mcap")
    export = sub.add_parser(
        "export",
        help="write a topic as csv, or the CAN frames as a candump log, ASC or BLF file",
    )
    export.add_argument("log", type=Path, metavar="LOG.mcap")
    export.add_argument("--format", required=True, choices=("csv", *FRAME_FORMATS))
    export.add_argument(
        "--topic",
        help="topic to export (csv: required; candump, asc, blf: one frame channel, "
        "default all)",
    )
    export.add_argument(
        "-o", "--output", type=Path, help="output file (default: stdout; blf needs a file)"
    )


def run(args: argparse.Namespace) -> int:
    try:
        if args.log_command == "info":
            return _info(args.log)
        return _export(args)
    except BrokenPipeError:
        # The reader (head, less) went away: stop quietly, as the Python docs advise.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def _fmt_time(t_ns: int) -> str:
    return f"{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def _info(path: Path) -> int:
    from roller_rig.rig.recording.reader import read_info

    info = read_info(path)
    print(f"file:      {info.path}")
    if info.complete:
        print("status:    complete (clean stop)")
    else:
        print(f"status:    TRUNCATED, read up to the last complete chunk: {info.truncated_reason}")
    print(f"messages:  {info.message_count}")
    if info.message_count:
        print(f"time:      {_fmt_time(info.start_ns)} .. {_fmt_time(info.end_ns)} s (log time)")
    print(f"duration:  {info.duration_s:.3f} s")
    if info.drops is None:
        print("drops:     unknown (no recorder summary or status in the file)")
    else:
        print(f"drops:     {info.drops} (from the {info.drops_source})")
        print(f"invalid:   {info.invalid}")
    if info.attachments:
        print(f"attached:  {', '.join(info.attachments)}")
    if info.metadata:
        print(f"metadata:  {', '.join(info.metadata)}")
    print("channels:")
    width = max((len(c.topic) for c in info.channels), default=5)
    print(f"  {'id':>3}  {'topic':<{width}}  {'schema':<22} {'count':>9} {'rate_Hz':>9}  fields")
    for c in info.channels:
        span = (c.last_ns - c.first_ns) * 1e-9
        rate = f"{(c.count - 1) / span:9.1f}" if c.count > 1 and span > 0 else f"{'-':>9}"
        extra = " ".join(f"{k}={v}" for k, v in c.metadata.items())
        fields = "CAN frames" if c.is_frame_channel else ",".join(c.fields)
        if extra:
            fields = f"{fields}  [{extra}]"
        print(f"  {c.id:>3}  {c.topic:<{width}}  {c.schema_name:<22} {c.count:>9} {rate}  {fields}")
    if info.transitions:
        print(f"state transitions ({len(info.transitions)}):")
        for m in info.transitions:
            d = m.data
            print(
                f"  {_fmt_time(m.log_time_ns)}  {d.get('from_state')} -> {d.get('to_state')}"
                f"  ({d.get('reason')})"
            )
    if info.faults:
        print(f"faults ({len(info.faults)}):")
        for m in info.faults:
            print(f"  {_fmt_time(m.log_time_ns)}  {m.data.get('code')}: {m.data.get('message')}")
    return 0


@contextlib.contextmanager
def _output(path: Path | None) -> Iterator[IO[str]]:
    if path is None:
        yield sys.stdout
        return
    try:
        fh = path.open("w", newline="")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot write: {exc}") from exc
    with fh:
        yield fh


def _cell(value: Any) -> Any:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, (dict, list)):
        return json.dumps(value, separators=(",", ":"))
    if value is None:
        return ""
    return value


def _export(args: argparse.Namespace) -> int:
    from roller_rig.rig.recording.reader import iter_messages, read_info

    if args.format in FRAME_FORMATS:
        return _export_frames(args)
    info = read_info(args.log)
    topics = ", ".join(c.topic for c in info.channels)
    if not args.topic:
        raise LogFormatError(f"--format csv needs --topic; topics are {topics}")
    chan = next((c for c in info.channels if c.topic == args.topic), None)
    if chan is None:
        raise LogFormatError(f"{args.log}: no topic {args.topic!r}; topics are {topics}")
    with _output(args.output) as out:
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["t_ns", *chan.fields])
        for m in iter_messages(args.log, args.topic):
            writer.writerow([m.log_time_ns, *(_cell(m.data.get(f)) for f in chan.fields)])
    return 0


class _KeepOpen(io.TextIOBase):
    """Standard output for a python-can writer, which closes its file when it stops:
    closing this one flushes standard output and leaves it open."""

    def writable(self) -> bool:
        return True

    def write(self, s: str) -> int:
        return sys.stdout.write(s)

    def flush(self) -> None:
        sys.stdout.flush()

    def close(self) -> None:
        self.flush()


def _frame_writer(fmt: str, output: Path | None) -> can.io.generic.MessageWriter:
    """python-can's writer of ``fmt`` on ``output`` (stdout when None)."""
    import can

    if fmt == "blf":
        if output is None:
            raise LogFormatError(
                "--format blf needs -o/--output FILE (binary, and its header is "
                "completed when the file is closed)"
            )
        try:
            fh = output.open("wb")
        except OSError as exc:
            raise LogFormatError(f"{output}: cannot write: {exc}") from exc
        if not fh.seekable():
            fh.close()
            raise LogFormatError(f"{output}: BLF needs a regular (seekable) file")
        return can.BLFWriter(fh)
    if output is None:
        text = cast(TextIO, _KeepOpen())
    else:
        try:
            text = output.open("w", newline="")
        except OSError as exc:
            raise LogFormatError(f"{output}: cannot write: {exc}") from exc
    if fmt == "asc":
        return can.ASCWriter(text)
    return can.CanutilsLogWriter(text)


def _export_frames(args: argparse.Namespace) -> int:
    """The CAN frames (of ``--topic``, or of every frame channel) in file order, as
    python-can messages (rig/tools/playback.py frame_message) through python-can's
    writer of ``--format``. Warns on stderr, without failing, about log times before
    2000 (an old recording), frames earlier than the one before them, and two buses
    that ASC and BLF would write as one channel."""
    from can.util import channel2int

    from roller_rig.rig.recording.reader import iter_frames
    from roller_rig.rig.tools.playback import frame_message

    fmt = args.format
    name = {"candump": "candump log", "asc": "ASC file", "blf": "BLF file"}[fmt]
    numbered = fmt in ("asc", "blf")
    buses: dict[str, int] = {}  # bus name -> python-can's channel number
    last_ns: int | None = None
    backwards = 0
    with _frame_writer(fmt, args.output) as writer:
        for fr in iter_frames(args.log, args.topic):
            if last_ns is None:
                if fr.t_ns < PLAUSIBLE_EPOCH_NS:
                    _warn(_old_time_base(args.log, fr.t_ns, fmt, name))
            elif fr.t_ns < last_ns:
                backwards += 1
            last_ns = fr.t_ns if last_ns is None else max(last_ns, fr.t_ns)
            if numbered and fr.bus not in buses:
                number = channel2int(fr.bus) or 0  # python-can writes no number as 0
                same = [b for b, n in buses.items() if n == number]
                buses[fr.bus] = number
                if same:
                    _warn(
                        f"buses {same[0]!r} and {fr.bus!r} are the same channel "
                        f"({number + 1}) in the {name}: python-can numbers a bus by the "
                        "digits its name ends with"
                    )
            writer.on_message_received(frame_message(fr))
    if backwards:
        kept = {
            "candump": "python-can's candump writer gives each the latest time before it",
            "asc": "the ASC file holds them out of order (python-can writes one earlier "
            "than the first frame with its absolute time)",
            "blf": "the BLF file holds them out of order (python-can gives one earlier "
            "than the first frame's millisecond that millisecond)",
        }[fmt]
        _warn(f"{args.log}: {backwards} frame(s) have a log time earlier than a frame "
              f"before them in the file; {kept}")
    return 0


def _old_time_base(path: Path, t_ns: int, fmt: str, name: str) -> str:
    text = (
        f"{path}: the frames' log times start at {_fmt_time(t_ns)} s, before 2000-01-01: "
        f"an old recording whose log time is the monotonic clock (time since boot), not "
        f"Unix time; the {name}'s time stamps are that clock"
    )
    if fmt == "blf":
        text += (
            ", relative to the first frame's millisecond (a BLF header holds no date "
            "before 1990)"
        )
    elif fmt == "asc":
        text += ", and its start date is 1970-01-01 plus that time"
    return text


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)
