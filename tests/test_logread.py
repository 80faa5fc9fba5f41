"""Reading recordings back, complete and cut off at any byte."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from roller_rig.rig.errors import LogFormatError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.catalogue import FaultChannel, TransitionChannel
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig
from roller_rig.rig.recording.schema import SUMMARY_METADATA

T0 = time.monotonic_ns()  # the producers' clock [ns]


class _Transitions(TransitionChannel):
    topic = "/rig/state/transitions"


class _Faults(FaultChannel):
    topic = "/rig/faults"


def _small_recording(path: Path, n: int = 400) -> list[tuple[int, float]]:
    rec = Recorder(RecorderConfig(chunk_size=1024))
    cid = rec.register_channel("/a", "t.A", [Field("i", "integer"), "x"])
    fid = rec.register_frame_channel("/can/rx")
    tid = _Transitions.register(rec)
    flt = _Faults.register(rec)
    rec.start(path)
    sent = []
    for i in range(n):
        rec.push(cid, T0 + i * 1_000_000, (i, i * 0.25))
        rec.push_frame(
            fid, T0 + i * 1_000_000, 0x100 + i % 8, False, False, False, 1, bytes([i % 256])
        )
        sent.append((T0 + i * 1_000_000, i * 0.25))
    rec.push(tid, T0 + 5, ("READY", "RUNNING", "enable"))
    rec.push(flt, T0 + 6, ("E2E", "counter jump"))
    rec.push(tid, T0 + 7, ("RUNNING", "FAULT", "E2E"))
    assert rec.stop().state == "stopped"
    off = logread.epoch_offset_ns(logread.read_info(path).metadata)
    return [(t + off, x) for t, x in sent]  # the log times: Unix epoch


def test_info_of_a_complete_recording(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    sent = _small_recording(path)
    info = logread.read_info(path)
    assert info.complete and info.truncated_reason == ""
    by_topic = {c.topic: c for c in info.channels}
    assert by_topic["/a"].count == 400 and by_topic["/can/rx"].count == 400
    assert by_topic["/a"].fields == ("i", "x")
    assert by_topic["/a"].first_ns == sent[0][0] and by_topic["/a"].last_ns == sent[-1][0]
    assert by_topic["/can/rx"].is_frame_channel
    assert by_topic["/can/rx"].metadata == {"bus": "can0", "direction": "rx"}
    assert info.duration_s == pytest.approx(0.399)
    assert info.drops == 0 and info.invalid == 0 and "summary" in info.drops_source
    assert [(m.data["from_state"], m.data["to_state"]) for m in info.transitions] == [
        ("READY", "RUNNING"),
        ("RUNNING", "FAULT"),
    ]
    assert [m.data["code"] for m in info.faults] == ["E2E"]


def test_every_cut_reads_a_prefix(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    sent = _small_recording(full)
    data = full.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    previous = -1
    cuts = sorted({*range(8, len(data), max(1, len(data) // 150)), len(data) - 1})
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        info = logread.read_info(cut_path)
        assert not info.complete and info.truncated_reason, cut
        try:
            arr = logread.load_topic(cut_path, "/a")
        except LogFormatError:
            assert previous <= 0, f"channel vanished at cut {cut}"
            continue
        got = len(arr["t_ns"])
        assert list(zip(arr["t_ns"].tolist(), arr["x"].tolist(), strict=True)) == sent[:got]
        assert got >= previous  # a longer file never holds fewer messages
        previous = got
    assert previous == len(sent)  # the last cut only loses the closing magic


def test_drops_of_a_recording_that_did_not_stop_cleanly(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig(queue_capacity=16, status_interval_s=0.01, flush_interval_s=0.02))
    cid = rec.register_channel("/a", "t.A", ["x"])
    path = tmp_path / "d.mcap"
    rec.start(path)
    for i in range(3000):
        rec.push(cid, T0 + i, (float(i),))
    # status messages with the final drop count land in closed chunks
    deadline = time.monotonic() + 30.0
    while rec.status().chunks < 4 and time.monotonic() < deadline:
        time.sleep(0.005)
    final = rec.stop()
    assert final.dropped > 0
    data = path.read_bytes()
    at = data.index(SUMMARY_METADATA.encode())
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: at - 13])  # before the summary record: as if killed there
    info = logread.read_info(cut)
    assert not info.complete
    assert info.drops == final.dropped  # every drop happened before the last status
    assert "status" in info.drops_source


def test_iter_messages_all_topics_in_file_order(tmp_path: Path) -> None:
    path = tmp_path / "o.mcap"
    _small_recording(path, n=3)
    topics = [m.topic for m in logread.iter_messages(path)]
    assert topics[:6] == ["/a", "/can/rx"] * 3


def test_errors_name_the_problem(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    _small_recording(path, n=2)
    with pytest.raises(LogFormatError, match=r"no topic '/nope'.*topics are"):
        list(logread.iter_messages(path, "/nope"))
    with pytest.raises(LogFormatError, match="no topic"):
        logread.load_topic(path, "/nope")
    with pytest.raises(LogFormatError, match="not a CAN frame channel"):
        list(logread.iter_frames(path, "/a"))
    with pytest.raises(LogFormatError, match="no attachment"):
        logread.read_attachment(path, "rig.dbc")
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello, not mcap")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        logread.read_info(bad)
    with pytest.raises(LogFormatError, match="cannot open"):
        logread.read_info(tmp_path / "missing.mcap")


def test_the_index_path_gives_what_the_library_reader_gives(tmp_path: Path) -> None:
    """rig.recording.fixed_read's contract: the log times and payloads of a fixed-layout
    topic, in file order, exactly as the library's iter_messages yields them; and
    scan_log through the indexes gives the columns, counts and attachments of the
    record-by-record walk."""
    import numpy as np
    from mcap.reader import make_reader

    from roller_rig.rig.recording.fixed_read import fixed_payloads

    rec = Recorder(RecorderConfig(chunk_size=2048), resolved_config={"k": 1})
    fields = [Field("a"), Field("n", "integer"), Field("ok", "boolean")]
    fix = rec.register_fixed_channel("/f", "rig/msg/F", fields)
    other = rec.register_channel("/j", "t.J", ["x", "y"])
    fid = rec.register_frame_channel("/can/rx")
    tid = _Transitions.register(rec)
    path = tmp_path / "mix.mcap"
    rec.start(path)
    for i in range(3000):
        t = T0 + i * 1_000_000
        rec.push(other, t, (i * 0.5, -i))
        if i % 7:  # not in every cycle: chunks without some messages of /f
            rec.push(fix, t + 1, (i * 0.25, i, i % 2 == 0))
        rec.push_frame(fid, t, 0x100, False, False, False, 2, b"\x01\x02")
    rec.push(tid, T0 + 5, ("READY", "RUNNING", "enable"))
    assert rec.stop().state == "stopped"
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        want = [
            (m.log_time, m.data) for _, _, m in reader.iter_messages(["/f"], log_time_order=False)
        ]
        cid = next(c.id for c in summary.channels.values() if c.topic == "/f")
        got = fixed_payloads(fh, summary, cid, len(want[0][1]))
    assert got is not None and len(summary.chunk_indexes) > 20
    times, joined = got
    assert times.tolist() == [t for t, _ in want]
    assert joined == b"".join(d for _, d in want)
    cols = {"/f": {"a": "float", "n": "float", "ok": "bool"}}
    fast = logread.scan_log(path, columns=cols)
    walk = logread.scan_log(path, ["/j"], columns=cols)  # asking for messages: the walk
    assert walk.messages["/j"] and not fast.messages
    for f in cols["/f"]:
        assert np.array_equal(fast.columns["/f"].values[f], walk.columns["/f"].values[f])
    assert np.array_equal(fast.columns["/f"].t_ns, walk.columns["/f"].t_ns)
    assert fast.attachments == walk.attachments and fast.info.drops == walk.info.drops == 0
    assert [(c.topic, c.count) for c in fast.info.channels] == [
        (c.topic, c.count) for c in walk.info.channels
    ]
    assert fast.info.transitions == walk.info.transitions and len(fast.info.transitions) == 1
    assert (fast.info.start_ns, fast.info.end_ns) == (walk.info.start_ns, walk.info.end_ns)
    # a killed writer's file (no footer) is walked, and says so
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    part = logread.scan_log(cut, columns=cols)
    assert not part.info.complete and part.info.truncated_reason
    n = part.columns["/f"].t_ns.size
    assert 0 < n < times.size and part.columns["/f"].t_ns.tolist() == times[:n].tolist()


def test_a_channel_without_messages_is_listed_and_reads_empty(tmp_path: Path) -> None:
    """The MCAP writer writes a channel's record with its first message; a registered
    channel that never got one (no fault, no operator command) is still in the file's
    channel list, with count 0, and reads as empty columns, in complete and cut files."""
    rec = Recorder(RecorderConfig())
    used = rec.register_channel("/a", "t.A", ["x"])
    rec.register_channel("/quiet", "t.Q", [Field("code", "integer"), Field("why", "string")])
    path = tmp_path / "q.mcap"
    rec.start(path)
    for i in range(20):
        rec.push(used, T0 + i, (float(i),))
    assert rec.stop().state == "stopped"
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 3 // 4])
    for p in (path, cut):
        info = logread.read_info(p)
        quiet = [c for c in info.channels if c.topic == "/quiet"]
        assert len(quiet) == 1 and quiet[0].count == 0, info.channels
        assert quiet[0].schema_name == "t.Q" and quiet[0].fields == ("code", "why")
        cols = logread.load_topic(p, "/quiet")
        assert set(cols) == {"t_ns", "code", "why"} and all(v.size == 0 for v in cols.values())
        assert list(logread.iter_messages(p, "/quiet")) == []
        with pytest.raises(LogFormatError, match="no topic '/nope'"):
            logread.load_topic(p, "/nope")
