"""rig.logread's fast reader on two CPUs: the second half of a long recording in a
forked child process.

:func:`scan_split` gives exactly what the one-process fast reader
(``rig.logread._scan_log_fast``) gives, or None, and then that reader runs. It is used
for the columns of a long recording (``rig replay``, ``rig frf --log``): the JSON
decoding and the chunk walk hold the GIL, so threads would not help.

How: a pass over the top-level record headers finds the chunk records. This process
reads the first chunk (the recorder writes every schema and channel there), then forks;
the child reads from the chunk nearest the middle of the file to the end, decodes its
share of the columns and sends them back through a pipe, while this process reads up
to that chunk. The child's part is taken only when it reads as the rest of the one
pass would:

* this process reached the middle chunk (no cut chunk or torn record before it);
* no schema or channel record came between the first chunk and the middle one (the
  child knows only those of the first chunk);
* the child finished within :data:`CHILD_TIMEOUT_S` and its part unpickles.

Otherwise this process reads the rest itself. A record the fast reader cannot read
(``_Irregular``) in the child's half is raised here, as the one pass would raise it
there (the library reader then reads the file).
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import pickle
import select
import signal
import time
from collections.abc import Collection
from pathlib import Path
from typing import Any, Final

import numpy as np

from roller_rig.rig.recording import reader as lr

SPLIT_MIN_BYTES: Final = 4 << 20
"""Smallest file read on two CPUs [B] (about 20 s of the daemon's recording): below it
the fork and the pipe cost about what the second CPU saves."""

CHILD_TIMEOUT_S: Final = 120.0
"""Longest wait for the child's part after this process finished its own [s]; then the
child is killed and this process reads the rest."""


def cpus_available() -> int:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def scan_split(
    path: str | Path, want: Collection[str], cols: dict[str, dict[str, str]]
) -> lr.LogScan | None:
    """The fast reader's result for the columns ``cols`` (no whole messages), read on
    two CPUs; None when the file is small, cannot be opened, or has too few chunks, and
    when this machine has no fork or one CPU (the caller then reads it in one pass)."""
    if not hasattr(os, "fork") or cpus_available() < 2:
        return None
    try:
        fh = Path(path).open("rb")  # noqa: SIM115 - the with below closes it
    except OSError:
        return None
    with fh:
        if fh.read(8) != lr._MAGIC or os.fstat(fh.fileno()).st_size < SPLIT_MIN_BYTES:
            return None
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            plan = _plan(data)
            if plan is None:
                return None
            return _read(lr._FastScan(path, want), data, plan, cols)


def _plan(data: mmap.mmap) -> tuple[int, int] | None:
    """(end of the first chunk record, start of the chunk record nearest the middle)
    from the record headers, or None (fewer than three chunks, or the middle one is the
    first)."""
    n = len(data)
    unpack = lr._HEAD.unpack_from
    chunks: list[tuple[int, int]] = []
    pos = 8
    while pos + 9 <= n:
        op, ln = unpack(data, pos)
        end = pos + 9 + ln
        if ln > lr._RECORD_SIZE_LIMIT or end > n or op == lr._OP_FOOTER:
            break
        if op == lr._OP_CHUNK:
            chunks.append((pos, end))
        pos = end
    if len(chunks) < 3:
        return None
    middle = min(chunks[1:], key=lambda c: abs(c[0] - n // 2))
    return chunks[0][1], middle[0]


def _read(
    scan: lr._FastScan, data: mmap.mmap, plan: tuple[int, int], cols: dict[str, dict[str, str]]
) -> lr.LogScan:
    first_end, middle = plan
    if scan._walk(data, 8, first_end) != first_end:
        scan._flush_pending()  # the file ends in its first chunk: as the one pass reads it
        return _decoded(scan, cols, None)
    scan._flush_pending()
    known = (dict(scan.schemas), dict(scan.channels))
    child = _fork(scan, data, middle, cols)
    own: dict[str, lr.TopicColumns] | None = None
    try:
        reached = scan._walk(data, first_end, middle) == middle
        scan._flush_pending()
        same = (scan.schemas, scan.channels) == known
        if reached and same and child is not None:
            # this half's columns while the child still works on its own
            encoding = _encodings(scan)
            own = {
                t: lr._topic_columns(scan, t, *scan.sinks[t], fields, encoding.get(t))
                for t, fields in cols.items()
            }
    except BaseException:
        if child is not None:
            _end_child(child, kill=True)
        raise
    part = _receive(child) if child is not None else None
    if not reached:  # a cut chunk or torn record before the middle: nothing after it counts
        return _decoded(scan, cols, None)
    if same and part is not None and part[0] == "irregular":
        raise lr._Irregular(str(part[1]))
    if not same or part is None or part[0] != "part":
        scan._walk(data, middle)
        scan._flush_pending()
        return _decoded(scan, cols, None)
    before = _encodings(scan)
    parts = _merge(scan, part[1])
    if _encodings(scan) != before:  # a topic's channel changed: decode this half again
        own = None
    return _decoded(scan, cols, parts, own)


def _encodings(scan: lr._FastScan) -> dict[str, str]:
    """Topic -> message encoding, as rig.logread._decode_fast takes it."""
    return {ch.topic: ch.message_encoding for ch in scan.channels.values()}


def _decoded(
    scan: lr._FastScan,
    cols: dict[str, dict[str, str]],
    parts: dict[str, Any] | None,
    own: dict[str, lr.TopicColumns] | None = None,
) -> lr.LogScan:
    return lr._decode_fast(scan, (), cols, parts, own)


def _fork(
    scan: lr._FastScan, data: mmap.mmap, middle: int, cols: dict[str, dict[str, str]]
) -> tuple[int, int] | None:
    """Start the child that reads from ``middle`` on; (pid, read end of its pipe)."""
    r, w = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        os.close(r)
        os.close(w)
        return None
    if pid:
        os.close(w)
        return pid, r
    # the child: read, send, leave without running any of the parent's cleanup
    os.close(r)
    code = 0
    try:
        gc.disable()  # a collection would touch (and copy) every inherited page
        try:
            msg: tuple[str, Any] = ("part", _child_part(scan, data, middle, cols))
        except lr._Irregular as exc:
            msg = ("irregular", str(exc))
        view = memoryview(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        while view:
            view = view[os.write(w, view) :]
    except BaseException:  # the parent reads this half itself
        code = 1
    finally:
        os._exit(code)


def _child_part(
    parent: lr._FastScan, data: mmap.mmap, middle: int, cols: dict[str, dict[str, str]]
) -> dict[str, Any]:
    """In the child: read from ``middle`` to the end, knowing the parent's schemas and
    channels; what :func:`_merge` adds to the parent's scan."""
    scan = lr._FastScan(parent.path, parent.want)
    scan.schemas = dict(parent.schemas)
    scan._parsed = dict(parent._parsed)
    for cid, ch in parent.channels.items():
        scan.channels[cid] = ch
        scan.specials.on_channel(scan.channel_info(ch))
        if ch.topic in scan.want:
            scan._sink_of[cid] = scan.sinks[ch.topic]
    scan._walk(data, middle)
    scan._flush_pending()
    encoding = {ch.topic: ch.message_encoding for ch in scan.channels.values()}
    columns: dict[str, Any] = {}
    for t, fields in cols.items():
        lts, datas = scan.sinks[t]
        got = lr._orjson_columns(datas, fields) if encoding.get(t) == "json" else None
        columns[t] = (
            (lts, datas) if got is None else lr.TopicColumns(np.asarray(lts, dtype=np.int64), got)
        )
    stats: dict[int, list[int]] = {
        cid: [len(tl), min(tl), max(tl)] for cid, tl in scan.times.items()
    }
    _add_stats(stats, scan.index_stats)
    return {
        "schemas": scan.schemas,
        "channels": scan.channels,
        "metadata": scan.metadata,
        "attachments": scan.attachments,
        "complete": scan.complete,
        "truncated_reason": scan.truncated_reason,
        "stats": stats,
        "special_msgs": scan.special_msgs,
        "columns": columns,
        "walked": scan.walked_chunks,
        "indexed": scan.indexed_chunks,
    }


def _add_stats(into: dict[int, list[int]], more: dict[int, list[int]]) -> None:
    """Per channel [count, first, last log time], summed."""
    for cid, (k, lo, hi) in more.items():
        lr.add_stat(into, cid, k, lo, hi)


def _merge(scan: lr._FastScan, part: dict[str, Any]) -> dict[str, Any]:
    """Add the child's part to the parent's scan as if the one pass had read on;
    returns the child's columns for :func:`rig.logread._decode_fast`."""
    for sid, schema in part["schemas"].items():
        old = scan.schemas.get(sid)
        if old is not None and old != schema:
            raise lr._Irregular("schema redefined")
        scan.schemas[sid] = schema
    for cid, ch in part["channels"].items():
        old_ch = scan.channels.get(cid)
        if old_ch is None:
            scan.channels[cid] = ch
            scan.specials.on_channel(scan.channel_info(ch))
        elif old_ch != ch:
            raise lr._Irregular("channel redefined")
    scan.metadata.update(part["metadata"])
    scan.attachments.update(part["attachments"])
    scan.complete = part["complete"]
    scan.truncated_reason = part["truncated_reason"]
    _add_stats(scan.index_stats, part["stats"])
    scan.special_msgs.extend(part["special_msgs"])
    scan.walked_chunks += part["walked"]
    scan.indexed_chunks += part["indexed"]
    columns: dict[str, Any] = part["columns"]
    return columns


def _receive(child: tuple[int, int]) -> tuple[str, Any] | None:
    """The child's message, or None (it failed, or sent nothing in time)."""
    data: bytes | None = None
    try:
        data = _read_all(child[1], CHILD_TIMEOUT_S)
    finally:
        _end_child(child, kill=data is None)
    if not data:
        return None
    try:
        msg = pickle.loads(data)
    except Exception:
        return None
    return msg if isinstance(msg, tuple) and len(msg) == 2 else None


def _end_child(child: tuple[int, int], kill: bool) -> None:
    """Close the pipe and reap the child (killed first with ``kill``)."""
    pid, fd = child
    os.close(fd)
    if kill:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, 0)


def _read_all(fd: int, timeout_s: float) -> bytes | None:
    """Everything written to the pipe until the child closes it; None on timeout."""
    parts: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        ready, _, _ = select.select([fd], [], [], left)
        if not ready:
            return None
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            return b"".join(parts)
        parts.append(chunk)
