"""rig/logread.py's fast reader through MCAP message indexes: a recording with indexes
reads as the same recording without, and as the mcap library reads it; a chunk whose
indexes do not describe it (offsets out of range, at a wrong record, a channel's index
missing, a message before its channel record) is walked instead and reads the same; a
file cut between a chunk and its indexes reads that chunk in full."""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from benchmod import load_bench
from mcap.writer import CompressionType, IndexType, Writer
from test_logread_fast import SMALL_COLUMNS, T0, _assert_same

from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig
from roller_rig.rig.tools.replay import COLUMNS, REQUIRED, load_replay_log, replay

ROOT = Path(__file__).parents[1]
REFERENCE = ROOT / "tests" / "data" / "replay" / "reference.mcap"


@pytest.fixture(autouse=True)
def index_small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Read every indexed chunk through its indexes, however few messages it holds
    (the recordings here have small chunks, so that there are many)."""
    monkeypatch.setattr(logread, "INDEX_MIN_ENTRIES", 1)


def _bench() -> ModuleType:
    return load_bench("bench_replay")


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level record of an MCAP file, up to the footer."""
    out = []
    pos = 8
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        out.append((op, pos, pos + 9 + ln))
        if op == 0x02:
            break
        pos += 9 + ln
    return out


def _fast(path: Path, want: tuple[str, ...] = ("/a",)) -> logread._FastScan:
    scan = logread._FastScan(path, want)
    scan.run()
    return scan


def _same_scans(a: logread.LogScan, b: logread.LogScan) -> None:
    """Two recordings of the same messages read the same (their files' own metadata,
    the clocks and file names of each recording, aside)."""
    assert dataclasses.replace(a.info, path="", metadata={}) == dataclasses.replace(
        b.info, path="", metadata={}
    )
    assert a.messages == b.messages
    assert a.attachments == b.attachments
    assert a.columns.keys() == b.columns.keys()
    for t, got in a.columns.items():
        want = b.columns[t]
        assert got.t_ns.tobytes() == want.t_ns.tobytes()
        assert got.values.keys() == want.values.keys()
        for f, arr in got.values.items():
            assert arr.dtype == want.values[f].dtype
            assert arr.tobytes() == want.values[f].tobytes(), (t, f)


@pytest.fixture(scope="module")
def reference_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The reference log recorded again with and without message indexes, in 64 KiB
    chunks (many chunks, each with its indexes)."""
    d = tmp_path_factory.mktemp("rerecorded")
    bench = _bench()
    return (
        bench.rerecord(REFERENCE, d / "plain.mcap", message_index=False, chunk_size=65536),
        bench.rerecord(REFERENCE, d / "indexed.mcap", message_index=True, chunk_size=65536),
    )


def test_reference_recorded_with_and_without_indexes_reads_the_same(
    reference_pair: tuple[Path, Path],
) -> None:
    plain, indexed = reference_pair
    topics = (*REQUIRED, "/can/rx", "/rig/state/transitions")
    a = _fast(indexed, topics)
    assert a.indexed_chunks > 10 and a.walked_chunks == 0
    b = _fast(plain, topics)
    assert b.indexed_chunks == 0 and b.walked_chunks == a.indexed_chunks
    fast = _assert_same(indexed, topics, COLUMNS)  # as the mcap library reads it
    _same_scans(fast, _assert_same(plain, topics, COLUMNS))
    # and as the committed reference (one chunk, no indexes) for what replay reads
    ref = logread.scan_log(REFERENCE, topics, columns=COLUMNS)
    assert fast.messages == ref.messages
    for t, got in fast.columns.items():
        assert got.t_ns.tobytes() == ref.columns[t].t_ns.tobytes()
        for f, arr in got.values.items():
            assert arr.tobytes() == ref.columns[t].values[f].tobytes()
    counts = {c.topic: c.count for c in fast.info.channels}
    assert counts == {c.topic: c.count for c in ref.info.channels} | {
        "/rig/recorder/status": 1  # the re-recording's own
    }


def test_replay_of_an_indexed_recording_is_the_same(reference_pair: tuple[Path, Path]) -> None:
    plain, indexed = reference_pair
    logs = [load_replay_log(p) for p in (indexed, plain, REFERENCE)]
    for other in logs[1:]:
        for f in dataclasses.fields(other):
            if f.name == "path":
                continue
            a, b = getattr(logs[0], f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f.name
            else:
                assert a == b, f.name
    results = [replay(lg) for lg in logs]
    assert all(r.exact for r in results)
    for r in results[1:]:
        assert r.tau_f.tobytes() == results[0].tau_f.tobytes()
        assert r.tau_r.tobytes() == results[0].tau_r.tobytes()


def _small(path: Path, *, message_index: bool = True, n: int = 300) -> None:
    rec = Recorder(RecorderConfig(chunk_size=1024, message_index=message_index, writer="thread"))
    cid = rec.register_channel("/a", "t.A", [Field("i", "integer"), "x", Field("ok", "boolean")])
    fid = rec.register_frame_channel("/can/rx")
    tid = rec.register_transition_channel()
    rec.start(path)
    for i in range(n):
        x = float("nan") if i % 7 == 3 else i * 0.1 - 3.0
        rec.push(cid, T0 + i * 1_000_000, (i, x, i % 3 == 0))
        rec.push_frame(
            fid, T0 + i * 1_000_000, 0x100 + i % 8, False, False, False, 1, bytes([i % 256])
        )
        if i % 50 == 7:
            rec.push(tid, T0 + i * 1_000_000, ("READY", "RUNNING", f"step {i}"))
    assert rec.stop().state == "stopped"


@pytest.fixture(scope="module")
def small_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("small")
    _small(d / "plain.mcap", message_index=False)
    _small(d / "indexed.mcap", message_index=True)
    return d / "plain.mcap", d / "indexed.mcap"


TOPICS = ("/a", "/rig/state/transitions")


def test_small_recordings_with_and_without_indexes_read_the_same(
    small_pair: tuple[Path, Path],
) -> None:
    plain, indexed = small_pair
    scan = _fast(indexed, TOPICS)
    assert scan.indexed_chunks > 20 and scan.walked_chunks == 0
    _same_scans(
        _assert_same(indexed, TOPICS, SMALL_COLUMNS), _assert_same(plain, TOPICS, SMALL_COLUMNS)
    )


def _index_records(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the MessageIndex records of the first chunk followed by some."""
    recs = _records(data)
    for i, (op, _s, _e) in enumerate(recs):
        if op == 0x06 and i + 1 < len(recs) and recs[i + 1][0] == 0x07:
            out = []
            for op2, s2, e2 in recs[i + 1 :]:
                if op2 != 0x07:
                    return out
                out.append((s2, e2))
    raise AssertionError("no chunk with message indexes")


def _entries(data: bytearray, start: int) -> tuple[int, np.ndarray]:
    """The channel id and a writable view of the (log time, offset) entries of the
    MessageIndex record at ``start``."""
    cid, rl = struct.unpack_from("<HI", data, start + 9)
    view = np.frombuffer(memoryview(data)[start + 15 : start + 15 + rl], dtype="<u8")
    return cid, view.reshape(-1, 2)


def _corrupt_offset(how: str) -> Callable[[bytearray], bytearray]:
    def corrupt(data: bytearray) -> bytearray:
        idx = _index_records(bytes(data))
        by_cid = {_entries(data, s)[0]: s for s, _ in idx}
        assert len(by_cid) >= 2  # /a and /can/rx, in the first chunk (it holds the schemas)
        first = min(by_cid)  # /a
        _, ent = _entries(data, by_cid[first])
        _, other = _entries(data, by_cid[max(c for c in by_cid if c != first)])
        if how == "out of range":
            ent[1, 1] = 1 << 40
        elif how == "past the end":
            ent[-1, 1] += 10_000_000
        elif how == "another channel's message":
            ent[1, 1] = other[0, 1]
        elif how == "inside a message":
            ent[1, 1] += 3
        elif how == "at a schema record":
            ent[0, 1] = 0  # the first chunk starts with the schemas
        elif how == "twice the same message":
            ent[1, 1] = ent[0, 1]
        else:
            raise AssertionError(how)
        return data

    return corrupt


def _drop_an_index(data: bytearray) -> bytearray:
    """Without the MessageIndex record of one channel: its messages lie in the gaps."""
    s, e = _index_records(bytes(data))[0]
    return data[:s] + data[e:]


def _relabel_an_index(data: bytearray) -> bytearray:
    """One MessageIndex record says another channel than its messages'."""
    s, _e = _index_records(bytes(data))[0]
    cid = struct.unpack_from("<H", data, s + 9)[0]
    struct.pack_into("<H", data, s + 9, cid + 1)
    return data


@pytest.mark.parametrize(
    "corrupt",
    [
        *(
            pytest.param(_corrupt_offset(h), id=h)
            for h in (
                "out of range",
                "past the end",
                "another channel's message",
                "inside a message",
                "at a schema record",
                "twice the same message",
            )
        ),
        pytest.param(_drop_an_index, id="an index missing"),
        pytest.param(_relabel_an_index, id="an index of another channel"),
    ],
)
def test_a_corrupted_index_is_walked_and_reads_the_same(
    tmp_path: Path, small_pair: tuple[Path, Path], corrupt: Callable[[bytearray], bytearray]
) -> None:
    plain, indexed = small_pair
    good = _fast(indexed)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(corrupt(bytearray(indexed.read_bytes()))))
    scan = _fast(bad)
    assert scan.walked_chunks == 1  # that chunk only
    assert scan.indexed_chunks == good.indexed_chunks - 1
    fast = _assert_same(bad, TOPICS, SMALL_COLUMNS)
    _same_scans(fast, _assert_same(indexed, TOPICS, SMALL_COLUMNS))
    _same_scans(fast, _assert_same(plain, TOPICS, SMALL_COLUMNS))


def test_a_malformed_index_record_hands_the_file_to_the_library(
    tmp_path: Path, small_pair: tuple[Path, Path]
) -> None:
    _plain, indexed = small_pair
    data = bytearray(indexed.read_bytes())
    s, e = _index_records(bytes(data))[1]
    struct.pack_into("<I", data, s + 11, e - s)  # entries longer than the record
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(logread._Irregular):
        logread._scan_log_fast(bad, TOPICS, SMALL_COLUMNS)
    _assert_same(bad, TOPICS, SMALL_COLUMNS, whole_file_fast=False)


def test_a_file_cut_between_a_chunk_and_its_indexes_reads_that_chunk(
    tmp_path: Path, small_pair: tuple[Path, Path]
) -> None:
    _plain, indexed = small_pair
    data = indexed.read_bytes()
    recs = _records(data)
    chunks = [i for i, r in enumerate(recs) if r[0] == 0x06]
    k = chunks[len(chunks) // 2]
    chunk_end = recs[k][2]
    last = k
    while recs[last + 1][0] == 0x07:
        last += 1
    assert last - k >= 2  # several indexes after the chunk
    index_end = recs[last][2]
    full = _fast(indexed)
    whole = logread.scan_log(indexed, TOPICS, columns=SMALL_COLUMNS)
    cut = tmp_path / "cut.mcap"
    # the messages of the chunks up to and including chunk k
    upto = logread._FastScan(cut, ("/a",))
    cut.write_bytes(data[:chunk_end])
    upto.run()
    n_upto = len(upto.sinks["/a"][0])
    assert 0 < n_upto < len(full.sinks["/a"][0])
    assert upto.walked_chunks == 1 and upto.indexed_chunks == chunks.index(k)
    cuts = [chunk_end, chunk_end + 5, recs[k + 1][2], recs[k + 2][2] - 7, index_end]
    for at in cuts:
        cut.write_bytes(data[:at])
        scan = _fast(cut)
        assert scan.walked_chunks == 1, at  # the last chunk: its indexes may be incomplete
        fast = _assert_same(cut, TOPICS, SMALL_COLUMNS)
        assert not fast.info.complete
        assert len(fast.columns["/a"].t_ns) == n_upto, at
        got = fast.columns["/a"].values["i"]
        assert got.tobytes() == whole.columns["/a"].values["i"][:n_upto].tobytes()
    # one byte into the next record: the indexes are complete, the chunk read through them
    cut.write_bytes(data[: index_end + 1])
    scan = _fast(cut)
    assert scan.walked_chunks == 0 and scan.indexed_chunks == chunks.index(k) + 1
    _assert_same(cut, TOPICS, SMALL_COLUMNS)


def _late_channel(path: Path) -> None:
    """A chunk in which a message of channel 2 comes before channel 2's record."""
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, index_types=IndexType.ALL)
        w.start()
        sid = w.register_schema("t.A", "jsonschema", b"{}")
        a = w.register_channel("/a", "json", sid, {"fields": "i,x,ok"})
        w.add_message(a, log_time=T0, data=b'{"i":0,"x":0.5,"ok":true}', publish_time=T0)
        w.add_message(a + 1, log_time=T0 + 1, data=b'{"i":1,"x":1.5,"ok":true}', publish_time=T0)
        b = w.register_channel("/b", "json", sid, {"fields": "i,x,ok"})
        assert b == a + 1
        for i in range(2, 6):
            w.add_message(b, log_time=T0 + i, data=b'{"i":%d,"x":2,"ok":false}' % i, publish_time=0)
            w.add_message(a, log_time=T0 + i, data=b'{"i":%d,"x":3,"ok":true}' % i, publish_time=0)
        w.finish()


def test_a_message_before_its_channel_record_reads_as_the_library_reads_it(
    tmp_path: Path,
) -> None:
    path = tmp_path / "late.mcap"
    _late_channel(path)
    cols: dict[str, Any] = {"/a": SMALL_COLUMNS["/a"], "/b": SMALL_COLUMNS["/a"]}
    scan = _fast(path, ("/a", "/b"))
    assert scan.walked_chunks == 1 and scan.indexed_chunks == 0
    fast = _assert_same(path, ("/a", "/b"), cols)
    assert len(fast.messages["/b"]) == 4  # the one before the channel record is not /b's


def test_the_bench_rerecording_keeps_every_message(reference_pair: tuple[Path, Path]) -> None:
    """bench/bench_replay.py's re-recording checks its payloads itself; here: the
    channels came out the same too."""
    _plain, indexed = reference_pair
    a = logread.read_info(indexed)
    ref = logread.read_info(REFERENCE)

    def key(c: logread.ChannelInfo) -> tuple[Any, ...]:
        return (c.id, c.topic, c.schema_name, c.schema, c.fields, c.metadata)

    assert [key(c) for c in a.channels] == [key(c) for c in ref.channels]


def test_small_chunks_are_read_through_their_indexes_in_batches(
    tmp_path: Path, reference_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.undo()  # the default thresholds
    assert logread.INDEX_MIN_ENTRIES == 2048
    plain, indexed = reference_pair  # 64 KiB chunks: about 300 messages each
    scan = _fast(indexed, tuple(REQUIRED))
    # read together, but for the last chunk: it follows the closing metadata records
    # (the recorder's final status message), alone and small, and is walked
    assert scan.indexed_chunks > 10 and scan.walked_chunks == 1
    one = _bench().rerecord(REFERENCE, tmp_path / "one.mcap")  # one chunk, as the reference
    scan = _fast(one, tuple(REQUIRED))
    assert scan.indexed_chunks == 1 and scan.walked_chunks == 0
    ref = logread.scan_log(REFERENCE, columns=COLUMNS)
    for log in (one, indexed):
        got = _assert_same(log, (), COLUMNS)
        for t, cols in got.columns.items():
            for f, arr in cols.values.items():
                assert arr.tobytes() == ref.columns[t].values[f].tobytes()
    # several batches, each of a few chunks: the same again
    monkeypatch.setattr(logread, "INDEX_BATCH_ENTRIES", 1000)
    monkeypatch.setattr(logread, "INDEX_MIN_ENTRIES", 500)
    scan = _fast(indexed, tuple(REQUIRED))
    assert scan.indexed_chunks > 10 and scan.walked_chunks <= 1  # the last batch may be small
    _same_scans(_assert_same(indexed, (), COLUMNS), _assert_same(plain, (), COLUMNS))


def test_a_lone_small_indexed_chunk_is_walked(
    tmp_path: Path, small_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Below INDEX_MIN_ENTRIES in all, the chunks are walked (numpy's fixed cost)."""
    _plain, indexed = small_pair
    monkeypatch.setattr(logread, "INDEX_MIN_ENTRIES", 10_000)
    scan = _fast(indexed, TOPICS)
    assert scan.indexed_chunks == 0 and scan.walked_chunks > 20
    _assert_same(indexed, TOPICS, SMALL_COLUMNS)


@pytest.mark.parametrize("batch", [1, 7, 1 << 16])
def test_a_corrupted_index_in_a_batch_reads_the_same(
    tmp_path: Path,
    small_pair: tuple[Path, Path],
    monkeypatch: pytest.MonkeyPatch,
    batch: int,
) -> None:
    """One chunk's bad index fails its batch; the batch is then read chunk by chunk:
    the bad chunk walked, the others through their indexes."""
    plain, indexed = small_pair
    monkeypatch.setattr(logread, "INDEX_BATCH_ENTRIES", batch)
    good = _fast(indexed)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(_corrupt_offset("inside a message")(bytearray(indexed.read_bytes()))))
    scan = _fast(bad)
    assert scan.walked_chunks == 1 and scan.indexed_chunks == good.indexed_chunks - 1
    _same_scans(
        _assert_same(bad, TOPICS, SMALL_COLUMNS), _assert_same(plain, TOPICS, SMALL_COLUMNS)
    )


def test_split_at_cuts_gaps_at_chunk_starts() -> None:
    assert logread._split_at([(0, 10), (20, 30)], [5, 10, 20, 25, 40]) == [
        (0, 5),
        (5, 10),
        (20, 25),
        (25, 30),
    ]
    assert logread._split_at([(3, 4)], []) == [(3, 4)]
    assert logread._split_at([], [1, 2]) == []


def _chunk_index_records(data: bytes) -> list[tuple[int, int]]:
    return [(s, e) for op, s, e in _records(data) if op == 0x08]


@pytest.mark.parametrize(
    "how", ["offsets past the end", "name past the end", "name not UTF-8", "short"]
)
def test_a_malformed_chunk_index_hands_the_file_to_the_library(
    tmp_path: Path, small_pair: tuple[Path, Path], how: str
) -> None:
    """The fast reader skips ChunkIndex records without building them, but fails on
    exactly the ones the library's parser fails on."""
    _plain, indexed = small_pair
    data = bytearray(indexed.read_bytes())
    s, e = _chunk_index_records(bytes(data))[0]
    body = s + 9
    (olen,) = struct.unpack_from("<I", data, body + 32)
    name_at = body + 36 + olen + 8
    if how == "offsets past the end":
        struct.pack_into("<I", data, body + 32, e - body)
    elif how == "name past the end":
        struct.pack_into("<I", data, name_at, e - name_at)
    elif how == "name not UTF-8":
        (nlen,) = struct.unpack_from("<I", data, name_at)
        assert nlen == 4  # "zstd"
        data[name_at + 4] = 0xFF
    else:
        struct.pack_into("<Q", data, s + 1, 20)  # a 20-byte record, then garbage
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(logread._Irregular):
        logread._check_chunk_index(bytes(data), body, struct.unpack_from("<Q", data, s + 1)[0])
    with pytest.raises(Exception):  # noqa: B017 - what the library raises, whatever it is
        logread._parse(0x08, bytes(data[body : body + struct.unpack_from("<Q", data, s + 1)[0]]))
    _assert_same(bad, TOPICS, SMALL_COLUMNS, whole_file_fast=False)


def test_a_well_formed_chunk_index_passes_the_check(small_pair: tuple[Path, Path]) -> None:
    _plain, indexed = small_pair
    data = indexed.read_bytes()
    recs = _chunk_index_records(data)
    assert len(recs) > 20
    for s, e in recs:
        logread._check_chunk_index(data, s + 9, e - s - 9)
        logread._parse(0x08, data[s + 9 : e])
