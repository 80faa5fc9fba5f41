"""rig/logread.py's fast reader returns what the mcap-library reader returns: on the
reference log, on copies cut at many bytes, on copies with a corrupted chunk, and on
messages the column decoder does not take (it hands them to json)."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from roller_rig.rig.errors import LogFormatError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig
from roller_rig.rig.tools import replay as replay_mod
from roller_rig.rig.tools.replay import COLUMNS, REQUIRED, load_replay_log

REFERENCE = Path(__file__).parent / "data" / "replay" / "reference.mcap"
T0 = 1_700_000_000_000_000_000
SMALL_COLUMNS = {"/a": {"i": "float", "x": "float", "ok": "bool"}}


def _info_key(info: logread.LogInfo) -> logread.LogInfo:
    """The info with the detail of a torn record's reason cut off: the readers describe
    the failing read differently ("EndOfFile" vs the record that does not fit), the
    rest of the reason (what happened, at which byte) is the same."""
    reason = info.truncated_reason
    if reason.startswith("file ends inside a record"):
        reason = reason.split(" (")[0]
    return dataclasses.replace(info, truncated_reason=reason)


def _assert_same(
    path: Path,
    topics: tuple[str, ...],
    columns: dict[str, dict[str, str]],
    whole_file_fast: bool = True,
) -> logread.LogScan:
    """Both readers agree; with whole_file_fast the fast reader did not hand the file
    over to the library reader (it raises logread._Irregular instead)."""
    slow = logread.scan_log(path, topics, columns=columns, reader="mcap")
    fast = (
        logread._scan_log_fast(path, topics, columns)
        if whole_file_fast
        else logread.scan_log(path, topics, columns=columns, reader="fast")
    )
    assert _info_key(fast.info) == _info_key(slow.info)
    if not slow.info.truncated_reason.startswith("file ends inside a record"):
        assert fast.info.truncated_reason == slow.info.truncated_reason
    assert fast.messages == slow.messages  # same messages, order and values
    assert fast.attachments == slow.attachments
    assert fast.columns.keys() == slow.columns.keys()
    for t, got in fast.columns.items():
        want = slow.columns[t]
        assert got.t_ns.dtype == want.t_ns.dtype and np.array_equal(got.t_ns, want.t_ns)
        assert got.values.keys() == want.values.keys()
        for f, arr in got.values.items():
            ref = want.values[f]
            assert arr.dtype == ref.dtype and arr.shape == ref.shape, (t, f)
            assert arr.tobytes() == ref.tobytes(), (t, f)  # bit for bit: NaN, -0.0
    return fast


def _small(
    path: Path, n: int = 300, compression: str = "zstd", message_index: bool = False
) -> None:
    rec = Recorder(
        RecorderConfig(chunk_size=1024, compression=compression, message_index=message_index)
    )
    cid = rec.register_channel("/a", "t.A", [Field("i", "integer"), "x", Field("ok", "boolean")])
    fid = rec.register_frame_channel("/can/rx")
    tid = rec.register_transition_channel()
    rec.start(path)
    for i in range(n):
        x = float("nan") if i % 7 == 3 else (-0.0 if i % 11 == 5 else i * 0.1 - 3.0)
        rec.push(cid, T0 + i * 1_000_000, (i, x, i % 3 == 0))
        rec.push_frame(
            fid, T0 + i * 1_000_000, 0x100 + i % 8, False, False, False, 1, bytes([i % 256])
        )
    rec.push(tid, T0 + 5, ("READY", "RUNNING", "enable"))
    assert rec.stop().state == "stopped"


def test_reference_log_reads_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_json_columns(*args: Any) -> None:
        raise AssertionError("the orjson column decoder was not used")

    with monkeypatch.context() as m:
        m.setattr(logread, "_columns_of", no_json_columns)
        logread.scan_log(REFERENCE, columns=COLUMNS)
    fast = _assert_same(REFERENCE, (*REQUIRED, "/can/rx"), COLUMNS)
    assert fast.info.complete
    cycles = len(json.loads((REFERENCE.parent / "expected.json").read_text())["t_ns"])
    assert all(len(c.t_ns) == cycles for c in fast.columns.values())
    assert len(fast.messages["/can/rx"]) > 1000  # the frame channel was decoded too


def test_replay_log_is_the_same_with_either_reader(monkeypatch: pytest.MonkeyPatch) -> None:
    fast = load_replay_log(REFERENCE)
    monkeypatch.setattr(
        replay_mod.logread, "scan_log", functools.partial(logread.scan_log, reader="mcap")
    )
    slow = load_replay_log(REFERENCE)
    for f in dataclasses.fields(slow):
        a, b = getattr(fast, f.name), getattr(slow, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f.name
        else:
            assert a == b, f.name


def test_cut_reference_copies_read_the_same(tmp_path: Path) -> None:
    data = REFERENCE.read_bytes()
    cut = tmp_path / "cut.mcap"
    # inside the (single) chunk, then through the summary section after it
    for at in (9, 40, 200, 50_000, len(data) // 2, *range(len(data) - 3000, len(data), 97)):
        cut.write_bytes(data[:at])
        fast = _assert_same(cut, ("/rig/state",), COLUMNS)
        assert not fast.info.complete and fast.info.truncated_reason


@pytest.mark.parametrize("message_index", [False, True])
def test_every_cut_of_a_many_chunk_recording_reads_the_same(
    tmp_path: Path, message_index: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(logread, "INDEX_MIN_ENTRIES", 1)  # small chunks through the indexes
    full = tmp_path / "full.mcap"
    _small(full, message_index=message_index)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for at in sorted({*range(8, len(data), max(1, len(data) // 120)), len(data) - 1}):
        cut.write_bytes(data[:at])
        fast = _assert_same(cut, ("/a",), SMALL_COLUMNS)
        counts.append(len(fast.columns["/a"].t_ns))
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == 300
    assert len(set(counts)) > 10  # the cuts fell inside many different chunks


def _chunk_data_offsets(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each chunk's compressed data in an MCAP file."""
    import struct

    out = []
    pos = 8
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            clen = struct.unpack_from("<I", data, pos + 9 + 28)[0]
            d_at = pos + 9 + 32 + clen + 8
            out.append((d_at, pos + 9 + ln))
        if op == 0x02:
            break
        pos += 9 + ln
    return out


@pytest.mark.parametrize("message_index", [False, True])
@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_corrupted_chunk_ends_the_reading_the_same_way(
    tmp_path: Path, compression: str, message_index: bool
) -> None:
    full = tmp_path / "full.mcap"
    _small(full, compression=compression, message_index=message_index)
    data = bytearray(full.read_bytes())
    chunks = _chunk_data_offsets(bytes(data))
    assert len(chunks) > 10
    start, end = chunks[len(chunks) // 2]
    data[(start + end) // 2] ^= 0x55
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    fast = _assert_same(bad, ("/a",), SMALL_COLUMNS)
    assert fast.info.truncated_reason.startswith("last chunk is incomplete")
    if compression == "none":
        assert "CRCValidationError" in fast.info.truncated_reason
    assert 0 < len(fast.columns["/a"].t_ns) < 300


def _foreign(path: Path, payloads: list[bytes], fields: str = "i,x,ok") -> None:
    """A file written by the mcap library with the given message payloads on /a."""
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("t.A", "jsonschema", b"{}")
        cid = w.register_channel("/a", "json", sid, {"fields": fields})
        for i, p in enumerate(payloads):
            w.add_message(cid, log_time=T0 + i, data=p, publish_time=T0 + i)
        w.finish()


@pytest.mark.parametrize(
    "payloads",
    [
        [b'{"i": 1, "x": 2.5, "ok": true}', b'{"i":2,"x":null,"ok":false}'],  # white space
        [b'{"x":2.5,"i":1,"ok":true}'],  # other key order
        [b'{"i":1,"x":"3.25","ok":1}'],  # a string and a number where json has them
        [b'{"i":-0,"x":-0.0,"ok":null}', b'{"i":1e400,"x":-1E-400,"ok":false}'],  # -0, inf
        [b'{"i":1,"x":NaN,"ok":true}', b'{"i":1,"x":Infinity,"ok":true}'],  # Python json only
        [b'{"i":1,"x":2}\n', b'{"i":1,"ok":true}'],  # newline; a field missing
        [b'{"i":1,"x":{"a":1},"ok":[]}'],  # an object where a number goes: not a number
    ],
)
def test_messages_off_the_compact_layout_decode_the_same(
    tmp_path: Path, payloads: list[bytes]
) -> None:
    path = tmp_path / "f.mcap"
    _foreign(path, payloads)
    try:
        slow: Any = logread.scan_log(path, ("/a",), columns=SMALL_COLUMNS, reader="mcap")
    except LogFormatError as exc:
        with pytest.raises(LogFormatError) as got:
            logread.scan_log(path, ("/a",), columns=SMALL_COLUMNS)
        assert str(got.value) == str(exc)
        return
    assert slow.info.complete
    _assert_same(path, ("/a",), SMALL_COLUMNS, whole_file_fast=False)


def test_compact_numbers_convert_bit_for_bit(tmp_path: Path) -> None:
    values = [
        0.1,
        -0.0,
        0.0,
        5e-324,
        1.7976931348623157e308,
        123456789012345678901234567890,
        -7,
        2**53 + 1,
        2**63,  # orjson's int range ends at 2**64: numpy converts them as float() does
        2**63 + 2**10 + 1,
        2**64 - 1,
        -(2**63),
        1e22,
        None,
        1 / 3,
    ]
    payloads = [
        json.dumps({"i": v, "x": v, "ok": True}, separators=(",", ":")).encode() for v in values
    ]
    path = tmp_path / "n.mcap"
    _foreign(path, payloads)
    fast = _assert_same(path, (), SMALL_COLUMNS)
    assert fast.columns["/a"].values["x"][1].tobytes() == np.float64(-0.0).tobytes()


def test_a_non_json_message_raises_the_library_readers_error(tmp_path: Path) -> None:
    path = tmp_path / "j.mcap"
    _foreign(path, [b'{"i":1,"x":2.0,"ok":true}', b"not json"])
    with pytest.raises(LogFormatError, match="a message of '/a' is not JSON"):
        logread.scan_log(path, columns=SMALL_COLUMNS)
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        (tmp_path / "x.mcap").write_bytes(b"hello, not mcap")
        logread.scan_log(tmp_path / "x.mcap", columns=SMALL_COLUMNS)
    with pytest.raises(LogFormatError, match=r"missing\.mcap: cannot open"):
        logread.scan_log(tmp_path / "missing.mcap")
