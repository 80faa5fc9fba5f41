"""``rig log``: look into a recording (info) and convert it (export to csv or candump)."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from roller_rig.rig.errors import LogFormatError

NAME = "log"
HELP = "inspect and export MCAP recordings (info, export)"

_CAN_ERR_FLAG = 0x20000000
_CANFD_BRS = 0x01
_CANFD_ESI = 0x02


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    info = sub.add_parser(
        "info", help="channels, counts, duration, drops, faults and state transitions"
    )
    info.add_argument("log", type=Path, metavar="LOG.mcap")
    export = sub.add_parser(
        "export", help="write a topic as csv, or the CAN frames in candump's log format"
    )
    export.add_argument("log", type=Path, metavar="LOG.mcap")
    export.add_argument("--format", required=True, choices=("csv", "candump"))
    export.add_argument(
        "--topic",
        help="topic to export (csv: required; candump: one frame channel, default all)",
    )
    export.add_argument("-o", "--output", type=Path, help="output file (default: stdout)")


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
    from roller_rig.rig.recording.reader import iter_frames, iter_messages, read_info

    if args.format == "csv":
        if not args.topic:
            topics = ", ".join(c.topic for c in read_info(args.log).channels)
            raise LogFormatError(f"--format csv needs --topic; topics are {topics}")
        info = read_info(args.log)
        chan = next((c for c in info.channels if c.topic == args.topic), None)
        if chan is None:
            topics = ", ".join(c.topic for c in info.channels)
            raise LogFormatError(f"{args.log}: no topic {args.topic!r}; topics are {topics}")
        with _output(args.output) as out:
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(["t_ns", *chan.fields])
            for m in iter_messages(args.log, args.topic):
                writer.writerow([m.log_time_ns, *(_cell(m.data.get(f)) for f in chan.fields)])
        return 0
    with _output(args.output) as out:
        for fr in iter_frames(args.log, args.topic):
            out.write(
                candump_line(
                    fr.t_ns,
                    fr.bus,
                    fr.can_id,
                    fr.is_extended,
                    fr.is_error,
                    fr.is_fd,
                    fr.bitrate_switch,
                    fr.error_state_indicator,
                    fr.data,
                    fr.direction,
                )
            )
    return 0


def candump_line(
    t_ns: int,
    bus: str,
    can_id: int,
    is_extended: bool,
    is_error: bool,
    is_fd: bool,
    bitrate_switch: bool,
    error_state_indicator: bool,
    data: bytes,
    direction: str,
) -> str:
    """One line of candump's log format (``candump -L``), with python-can's R/T suffix.

    ``(1436509052.249713) vcan0 123#DEADBEEF R``; CAN FD frames ``123##<flags><data>``;
    29-bit ids as 8 hex digits; error frames with CAN_ERR_FLAG set in the id.
    """
    sec, rem = divmod(t_ns, 1_000_000_000)
    stamp = f"({sec}.{rem // 1000:06d})"
    if is_error:
        ident = f"{_CAN_ERR_FLAG | can_id:08X}"
    elif is_extended:
        ident = f"{can_id:08X}"
    else:
        ident = f"{can_id:03X}"
    if is_fd:
        flags = (_CANFD_BRS if bitrate_switch else 0) | (_CANFD_ESI if error_state_indicator else 0)
        payload = f"#{flags:X}{data.hex().upper()}"
    else:
        payload = data.hex().upper()
    suffix = "" if is_error else (" T" if direction == "tx" else " R")
    return f"{stamp} {bus} {ident}#{payload}{suffix}\n"
