"""The MCAP recorder: round trips, drop counting, crash safety, write errors, config."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from roller_rig.rig.config import CONFIG_DIR, from_table, load_toml
from roller_rig.rig.errors import ConfigError, InitializationError, OperationError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import (
    CAN_FRAME_SCHEMA,
    RECORDER_STATUS_TOPIC,
    Field,
    Recorder,
    RecorderConfig,
    load_recorder_config,
)
from roller_rig.rig.recording.schema import (
    CONFIG_ATTACHMENT,
    CONFIG_METADATA,
    DBC_ATTACHMENT,
    SUMMARY_METADATA,
)

T0 = time.monotonic_ns()  # the producers' clock [ns]


def _offset(path: Path) -> int:
    """The recording's epoch offset: log time = pushed monotonic time + offset."""
    return logread.epoch_offset_ns(logread.read_info(path).metadata)


def _wait(pred: object, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


def test_record_channel_round_trip(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig(chunk_size=2048))
    cid = rec.register_channel(
        "/control/laser",
        "rig.Laser",
        [
            Field("y_f", unit="m", description="front lateral displacement"),
            Field("n", "integer"),
            Field("sat", "boolean"),
            Field("mode", "string"),
        ],
    )
    path = tmp_path / "r.mcap"
    sent = []
    assert rec.start(path) == path
    for i in range(500):
        values = (i * 1e-4 - 0.01, i, i % 2 == 0, f"m{i % 3}")
        sent.append((T0 + i * 1_000_000, values))
        assert rec.push(cid, T0 + i * 1_000_000, values)
    status = rec.stop()
    assert status.state == "stopped" and status.error == ""
    assert status.written == 500 and status.dropped == 0 and status.durable == 500

    got = list(logread.iter_messages(path, "/control/laser"))
    off = _offset(path)
    assert [m.log_time_ns - off for m in got] == [t for t, _ in sent]
    assert [tuple(m.data[k] for k in ("y_f", "n", "sat", "mode")) for m in got] == [
        v for _, v in sent
    ]
    # the schema Foxglove sees: jsonschema + json, title = schema name, typed properties
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        ch = next(c for c in summary.channels.values() if c.topic == "/control/laser")
        schema = summary.schemas[ch.schema_id]
        assert (schema.name, schema.encoding, ch.message_encoding) == (
            "rig.Laser",
            "jsonschema",
            "json",
        )
        doc = json.loads(schema.data)
        assert doc["title"] == "rig.Laser"
        assert {k: v["type"] for k, v in doc["properties"].items()} == {
            "y_f": "number",
            "n": "integer",
            "sat": "boolean",
            "mode": "string",
        }
        assert doc["properties"]["y_f"]["description"] == "front lateral displacement [m]"
        # the mcap library's indexed reader (what viewers use) finds every message
        # through the chunk indexes, without message indexes
        seen = [m.log_time for _, _, m in reader.iter_messages(topics=["/control/laser"])]
        assert seen == [t + off for t, _ in sent]
    arrays = logread.load_topic(path, "/control/laser")
    assert arrays["t_ns"].dtype.kind == "i" and arrays["n"].dtype.kind == "i"
    assert arrays["sat"].dtype == bool and arrays["y_f"].dtype.kind == "f"
    assert arrays["y_f"][3] == pytest.approx(3e-4 - 0.01)


def test_non_finite_numbers_become_null_and_nan(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    path = tmp_path / "n.mcap"
    rec.start(path)
    rec.push(cid, T0, (math.nan, 1.0))
    rec.push(cid, T0 + 1, (math.inf, -math.inf))
    rec.stop()
    msgs = list(logread.iter_messages(path, "/x"))
    assert msgs[0].data == {"a": None, "b": 1.0}
    arr = logread.load_topic(path, "/x")
    assert math.isnan(arr["a"][0]) and math.isnan(arr["b"][1]) and arr["b"][0] == 1.0


def test_frame_channel_round_trip(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig())
    rx = rec.register_frame_channel("/can/rx", bus="vcan0", direction="rx")
    tx = rec.register_frame_channel("/can/tx", bus="vcan0", direction="tx")
    path = tmp_path / "f.mcap"
    rec.start(path)
    buf = bytearray(b"\x01\x02\x03\x04")
    assert rec.push_frame(rx, T0 + 5, 0x123, False, False, False, 4, buf)
    buf[0] = 0xFF  # the caller reuses its buffer: the queued frame must not change
    rec.push_frame(
        tx, T0 + 7, 0x1ABCDEF0, True, True, False, 12, bytes(range(12)), bitrate_switch=True
    )
    rec.push_frame(rx, T0 + 9, 0x4, False, False, True, 8, bytes(8))
    rec.stop()
    frames = list(logread.iter_frames(path))
    t0 = T0 + _offset(path)  # the log time of T0: Unix epoch
    assert [(f.topic, f.t_ns, f.can_id, f.data) for f in frames] == [
        ("/can/rx", t0 + 5, 0x123, b"\x01\x02\x03\x04"),
        ("/can/tx", t0 + 7, 0x1ABCDEF0, bytes(range(12))),
        ("/can/rx", t0 + 9, 0x4, bytes(8)),
    ]
    assert (frames[1].is_fd, frames[1].is_extended, frames[1].bitrate_switch) == (True,) * 3
    assert frames[1].direction == "tx" and frames[0].bus == "vcan0"
    assert frames[2].is_error and not frames[0].is_error
    raw = next(iter(logread.iter_messages(path, "/can/rx"))).data
    assert raw["timestamp"] == {"sec": (t0 + 5) // 10**9, "nsec": (t0 + 5) % 10**9}
    assert raw["data"] == "AQIDBA==" and raw["data_hex"] == "01020304"
    info = logread.read_info(path)
    assert [c.schema_name for c in info.channels][:2] == [CAN_FRAME_SCHEMA] * 2
    schema = info.channels[0].schema
    assert schema["title"] == CAN_FRAME_SCHEMA
    assert schema["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}
    assert schema["properties"]["timestamp"]["properties"]["nsec"]["type"] == "integer"
    assert info.channels[0].message_encoding == "json"


def test_dbc_and_config_travel_inside_the_file(tmp_path: Path) -> None:
    dbc = 'VERSION ""\n\nBO_ 256 Laser: 8 Sensor\n'
    config = {"controller": {"kp": 1.5, "modes": ["a", "b"]}, "rate_hz": 1000}
    rec = Recorder(RecorderConfig(), dbc_text=dbc, resolved_config=config)
    cid = rec.register_channel("/x", "t.X", ["a"])
    path = tmp_path / "a.mcap"
    rec.start(path, tag="bench")
    rec.push(cid, T0, (1.0,))
    rec.stop()
    assert logread.read_attachment(path, DBC_ATTACHMENT).decode() == dbc
    assert json.loads(logread.read_attachment(path, CONFIG_ATTACHMENT)) == config
    info = logread.read_info(path)
    assert info.metadata[CONFIG_METADATA]["controller.kp"] == "1.5"
    assert info.metadata["rig.recording"]["tag"] == "bench"
    assert info.complete and info.drops == 0


def test_full_queue_counts_every_drop(tmp_path: Path) -> None:
    # A 16-slot queue and a burst of pushes the writer cannot keep up with.
    rec = Recorder(RecorderConfig(queue_capacity=16, poll_interval_s=0.05))
    a = rec.register_channel("/a", "t.A", ["x", "y"])
    f = rec.register_frame_channel("/can/rx")
    path = tmp_path / "d.mcap"
    rec.start(path)
    pushed = accepted = 0
    for i in range(5000):
        ok = (
            rec.push(a, T0 + i, (float(i), 0.0))
            if i % 2
            else rec.push_frame(f, T0 + i, 0x10, False, False, False, 2, b"\x00\x01")
        )
        pushed += 1
        accepted += ok
    status = rec.stop()
    assert status.dropped > 0
    assert pushed == status.written + status.dropped + status.invalid
    assert status.invalid == 0 and status.written == accepted
    info = logread.read_info(path)
    user = sum(c.count for c in info.channels if c.topic != RECORDER_STATUS_TOPIC)
    assert user == status.written
    assert info.drops == status.dropped
    assert info.metadata[SUMMARY_METADATA]["dropped"] == str(status.dropped)


def test_invalid_messages_are_counted_not_fatal(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    path = tmp_path / "i.mcap"
    rec.start(path)
    assert rec.push(cid, T0, (1.0,))  # wrong arity: found by the writer, not the caller
    assert rec.push(99, T0, (1.0, 2.0))  # unknown channel
    assert rec.push(cid, T0 + 1, (object(), 2.0))  # not JSON serialisable
    assert rec.push(cid, -(2**62), (1.0, 2.0))  # a time stamp before 1970 in the log
    assert rec.push(cid, 1.5, (1.0, 2.0))  # type: ignore[arg-type]  # float time stamp
    assert rec.push(cid, T0 + 2, (1.0, 2.0))
    status = rec.stop()
    assert (status.written, status.invalid, status.state) == (1, 5, "stopped")
    assert "time stamp 1.5" in rec.last_invalid
    assert [m.data for m in logread.iter_messages(path, "/x")] == [{"a": 1.0, "b": 2.0}]


_CHILD = textwrap.dedent(
    """
    import sys, time
    from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig
    path, mode, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rec = Recorder(RecorderConfig(chunk_size=4096, flush_interval_s=60.0,
                                  status_interval_s=60.0))
    cid = rec.register_channel("/seq", "test.Seq", [Field("i", "integer"), "x"])
    rec.start(path)
    if mode == "idle":
        for i in range(n):
            assert rec.push(cid, (i + 1) * 1000, (i, i * 0.5))
        while rec.status().written < n:
            time.sleep(0.001)
        time.sleep(0.05)
        print("durable", rec.status().durable, flush=True)
        time.sleep(600)
    else:
        i = 0
        while True:
            if rec.push(cid, (i + 1) * 1000, (i, i * 0.5)):
                i += 1
            if i % 10 == 0:
                time.sleep(0.001)
            if i % 500 == 0:
                print("durable", rec.status().durable, flush=True)
    """
)


def _run_child_and_kill(path: Path, mode: str, n: int, min_durable: int, group: bool = True) -> int:
    """Run a recording child, SIGKILL it (``group``: with its writer process) once it
    reports ``min_durable`` messages durable; returns the last durable count it printed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), mode, str(n)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    durable = -1
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            durable = int(line.split()[1])
            if durable >= min_durable:
                break
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    return durable


def test_sigkill_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    """SIGKILL of the recording process and its writer (systemd's stop after its
    timeout, the OOM killer of the whole group): the file reads up to its last chunk."""
    path = tmp_path / "killed.mcap"
    n = 3000
    durable = _run_child_and_kill(path, "idle", n, 0)
    info = logread.read_info(path)
    assert not info.complete and info.truncated_reason
    arr = logread.load_topic(path, "/seq")
    got = len(arr["i"])
    # exactly the messages in closed chunks are there, in order, with their times
    assert got == durable > 0
    assert list(arr["i"]) == list(range(got))
    off = _offset(path)
    assert list(arr["t_ns"]) == [(i + 1) * 1000 + off for i in range(got)]
    # and what is lost fits in one chunk: 4096 B of records of at least 31 + 16 B
    assert 0 <= n - got <= 4096 // (31 + 16) + 1


def test_sigkill_while_pushing_leaves_a_readable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "busy.mcap"
    durable = _run_child_and_kill(path, "busy", 0, 2000)
    arr = logread.load_topic(path, "/seq")
    got = len(arr["i"])
    assert got >= durable >= 2000
    assert list(arr["i"]) == list(range(got))  # no hole, no torn message


def test_writer_process_finishes_the_file_of_a_killed_daemon(tmp_path: Path) -> None:
    """SIGKILL of the recording process alone: its writer process sees the socket
    close, writes everything it had received and the footer, and exits."""
    path = tmp_path / "orphan.mcap"
    n = 3000
    _run_child_and_kill(path, "idle", n, 0, group=False)
    _wait(lambda: logread.read_info(path).complete, timeout_s=10.0)
    info = logread.read_info(path)
    assert info.metadata[SUMMARY_METADATA]["written"] == str(n)
    assert list(logread.load_topic(path, "/seq")["i"]) == list(range(n))


def _push_until_failed(rec: Recorder, cid: int, timeout_s: float = 5.0) -> int:
    deadline = time.monotonic() + timeout_s
    i = 0
    while rec.status().state != "failed":
        if time.monotonic() > deadline:
            raise AssertionError(f"recorder did not fail: {rec.status()}")
        rec.push(cid, T0 + i, (float(i), 0.0))  # never raises, whatever the file does
        i += 1
        if i % 100 == 0:
            time.sleep(0.001)
    return i


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_at_start_fails_the_recording_not_the_caller() -> None:
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    rec.start("/dev/full")
    _push_until_failed(rec, cid)
    status = rec.stop()
    assert status.state == "failed"
    assert "No space left on device" in status.error and "/dev/full" in status.error
    assert rec.push(cid, T0, (1.0, 2.0)) is False  # refused quietly after the failure


def test_write_error_in_the_writer_process_mid_recording(tmp_path: Path) -> None:
    """The writer process hits a write error after some chunks (here: the file-size
    limit, EFBIG, standing in for a full disk): the recording fails with the error's
    text, pushes are refused quietly, and what reached the file is readable."""
    import resource

    rec = Recorder(RecorderConfig(chunk_size=1024))
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    path = tmp_path / "m.mcap"
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (16_384, hard))  # inherited by the writer
    try:
        rec.start(path)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    n = _push_until_failed(rec, cid)
    status = rec.stop()
    assert status.state == "failed" and "File too large" in status.error
    assert str(path) in status.error
    assert 0 < status.durable < n
    assert rec.push(cid, T0, (1.0, 2.0)) is False
    got = logread.load_topic(path, "/x")["a"]
    assert len(got) >= status.durable and list(got) == [float(i) for i in range(len(got))]


def test_start_stop_and_state_rules(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig(directory=str(tmp_path / "rec")))
    assert rec.status().state == "idle"
    cid = rec.register_channel("/x", "t.X", ["a"])
    assert rec.push(cid, T0, (1.0,)) is False  # not recording: refused, not counted
    p1 = rec.start(tag="one")
    assert p1.parent == tmp_path / "rec" and p1.name.endswith("-one.mcap")
    with pytest.raises(OperationError, match="already recording"):
        rec.start()
    with pytest.raises(InitializationError, match="before start"):
        rec.register_channel("/y", "t.Y", ["a"])
    rec.push(cid, T0, (1.0,))
    assert rec.stop().state == "stopped"
    assert rec.stop().state == "stopped"  # stopping twice is harmless
    p2 = rec.start(tag="two")
    rec.push(cid, T0 + 1, (2.0,))
    rec.stop()
    assert p1 != p2 and p1.exists() and p2.exists()
    assert [m.data["a"] for m in logread.iter_messages(p2, "/x")] == [2.0]
    assert rec.status().dropped == 0


def test_start_refuses_an_uncreatable_path(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig())
    rec.register_channel("/x", "t.X", ["a"])
    (tmp_path / "file").write_text("not a directory")
    with pytest.raises(InitializationError, match="cannot create"):
        rec.start(tmp_path / "file" / "r.mcap")
    assert rec.status().state == "failed"


def test_naming_scheme(tmp_path: Path) -> None:
    rec = Recorder(RecorderConfig(directory=str(tmp_path)))
    when = datetime(2026, 12, 13, 17, 45, 0)
    p = rec.make_path("step", now=when)
    assert p == tmp_path / "20261213-174500-step.mcap"
    p.write_bytes(b"")
    assert rec.make_path("step", now=when) == tmp_path / "20261213-174500-step-1.mcap"
    assert rec.make_path(None, now=when).name == "20261213-174500-run.mcap"
    with pytest.raises(OperationError, match="tag"):
        rec.make_path("../evil", now=when)


def test_registration_errors() -> None:
    rec = Recorder()
    rec.register_channel("/x", "t.X", ["a"])
    with pytest.raises(InitializationError, match="twice"):
        rec.register_channel("/x", "t.X", ["a"])
    with pytest.raises(InitializationError, match="type"):
        rec.register_channel("/y", "t.Y", [Field("a", "float")])  # type: ignore[arg-type]
    with pytest.raises(InitializationError, match="duplicate"):
        rec.register_channel("/z", "t.Z", ["a", "a"])
    with pytest.raises(InitializationError, match="field name"):
        rec.register_channel("/w", "t.W", ["a b"])
    with pytest.raises(InitializationError, match="no channel"):
        Recorder().start("/tmp/never-created.mcap")


def test_config_file_and_bounds() -> None:
    cfg = load_recorder_config()
    assert cfg.enabled and cfg.compression in ("zstd", "lz4", "none")
    doc = load_toml(CONFIG_DIR / "recorder.toml")
    assert from_table(RecorderConfig, doc["recorder"], "recorder.toml") == cfg
    with pytest.raises(ConfigError, match="compression"):
        from_table(RecorderConfig, {"compression": "gzip"}, "t")
    with pytest.raises(ConfigError, match="queue_capacity"):
        from_table(RecorderConfig, {"queue_capacity": 1}, "t")
    with pytest.raises(ConfigError, match=r"\.mcap"):
        from_table(RecorderConfig, {"file_name": "x.log"}, "t")
    with pytest.raises(ConfigError, match="unknown"):
        from_table(RecorderConfig, {"chunk": 1}, "t")
    with pytest.raises(ConfigError, match="unknown"):
        from_table(RecorderConfig, {"zstd_level": 1}, "t")  # no public writer option gives it


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_compression_round_trips(tmp_path: Path, compression: str) -> None:
    rec = Recorder(RecorderConfig(compression=compression, chunk_size=1024))
    cid = rec.register_channel("/x", "t.X", ["a"])
    path = tmp_path / f"{compression}.mcap"
    rec.start(path)
    for i in range(300):
        rec.push(cid, T0 + i, (float(i),))
    rec.stop()
    assert list(logread.load_topic(path, "/x")["a"]) == [float(i) for i in range(300)]


def test_writer_aligned_to_the_loop_works_only_between_cycles(tmp_path: Path) -> None:
    """With align_to_loop the shipper thread pickles and sends only in the gap between
    two control cycles (loop_gap_after_s after a deadline until loop_gap_before_s
    before the next), and still everything is written."""
    cfg = RecorderConfig(chunk_size=4096, loop_gap_after_s=3e-4, loop_gap_before_s=3e-4)
    rec = Recorder(cfg)
    cid = rec.register_channel("/x", "rig.X", [Field("v")])
    period = 1_000_000
    t0 = time.monotonic_ns()
    rec.align_to_loop(lambda: t0, period)
    stamps: list[int] = []
    original = Recorder._gap_wait

    def spy(self: object) -> None:
        original(self)  # type: ignore[arg-type]
        stamps.append(time.monotonic_ns())

    Recorder._gap_wait = spy  # type: ignore[method-assign]
    try:
        rec.start(tmp_path / "a.mcap")
        for i in range(600):
            assert rec.push(cid, T0 + i, (float(i),))
            if i % 20 == 0:
                time.sleep(0.003)
        status = rec.stop()
    finally:
        Recorder._gap_wait = original  # type: ignore[method-assign]
    assert status.state == "stopped" and status.written == 600
    # the shipper waits before every batch (the pushes come in 30 bursts of 20, 3 ms apart)
    assert len(stamps) >= 20
    phases = [(s - t0) % period for s in stamps]
    inside = sum(1 for x in phases if 300_000 <= x <= 700_000)
    # time.sleep wakes late by up to the timer slack and scheduling delay: allow a few
    assert inside >= 0.9 * len(phases), sorted(phases)[:5]


def test_wait_for_gap_returns_inside_the_gap_on_the_shared_clock() -> None:
    """The writer process aligns itself with this function on the system-wide monotonic
    clock: it returns inside [after, period - before] of the loop's phase, at once when
    there is no loop yet or no gap."""
    from roller_rig.rig.recording.recorder import wait_for_gap

    period, after, before = 1_000_000, 300_000, 300_000
    t0 = time.monotonic_ns()
    phases = []
    for _ in range(200):
        wait_for_gap(t0, period, after, before)
        phases.append((time.monotonic_ns() - t0) % period)
        time.sleep(0.0007 * random.random())
    inside = sum(1 for x in phases if after <= x <= period - before + 50_000)
    assert inside >= 0.9 * len(phases), sorted(phases)[:5]
    start = time.monotonic_ns()
    wait_for_gap(0, period, after, before)  # no loop yet
    wait_for_gap(t0, period, 600_000, 400_000)  # no gap
    assert time.monotonic_ns() - start < 5_000_000


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs two CPUs",
)
def test_writer_process_is_kept_off_the_loop_cpus(tmp_path: Path) -> None:
    loop_cpu = max(os.sched_getaffinity(0))
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "t.X", ["a"])
    rec.align_to_loop(lambda: 0, 1_000_000, cpu_affinity=(loop_cpu,))
    rec.start(tmp_path / "a.mcap")
    try:
        assert rec.writer_pid > 0
        assert loop_cpu not in os.sched_getaffinity(rec.writer_pid)
        rec.push(cid, T0, (1.0,))
        _wait(lambda: bool(rec.ship_rt_results))
        assert any("writer process pinned" in r.message for r in rec.ship_rt_results)
    finally:
        rec.stop()
    assert [m.data["a"] for m in logread.iter_messages(tmp_path / "a.mcap", "/x")] == [1.0]


def test_wait_for_gap_waits_for_the_end_of_a_long_cycle() -> None:
    """With the loop's cycle end known, the gap starts when the cycle has ended, not a
    fixed time after its deadline: a cycle still running 0.5 ms after its deadline
    keeps the waiter out although the fixed gap (0.3 ms) would have let it in."""
    from roller_rig.rig.recording.recorder import wait_for_gap

    period = 2_000_000
    t0 = time.monotonic_ns() - period  # deadline 1 is now
    deadline = t0 + period
    ends = {"t": 0}

    def cycle_end() -> int:  # the cycle of every deadline ends 0.9 ms after it
        now = time.monotonic_ns()
        d = now - (now - t0) % period
        return d + 900_000 if now >= d + 900_000 else d - period + 900_000

    got = []
    for _ in range(20):
        wait_for_gap(t0, period, 300_000, 300_000, cycle_end)
        got.append((time.monotonic_ns() - t0) % period)
        time.sleep(0.0015 * random.random())
    assert all(900_000 <= x <= 1_700_000 + 100_000 for x in got), got
    # a loop that never ends its cycle does not stall the waiter beyond two periods
    start = time.monotonic_ns()
    wait_for_gap(deadline, period, 300_000, 300_000, lambda: ends["t"])
    assert time.monotonic_ns() - start < 3 * period + 2_000_000


def test_a_writer_process_that_dies_fails_the_recording(tmp_path: Path) -> None:
    """SIGKILL of the writer process: the recording fails with the exit status in its
    error, pushes are refused quietly, and the chunks written before stay readable."""
    rec = Recorder(RecorderConfig(chunk_size=1024))
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    path = tmp_path / "w.mcap"
    rec.start(path)
    for i in range(300):
        rec.push(cid, T0 + i, (float(i), 0.0))
    _wait(lambda: rec.status().durable >= 100)
    os.kill(rec.writer_pid, signal.SIGKILL)
    _push_until_failed(rec, cid)
    status = rec.stop()
    assert status.state == "failed" and "lost" in status.error and "-9" in status.error
    assert rec.push(cid, T0, (1.0, 2.0)) is False
    assert len(logread.load_topic(path, "/x")["a"]) >= 100


def test_record_encoding_reads_back_as_json_would_write_it() -> None:
    """orjson writes the record messages; every value reads back (json.loads) as the
    message json writes does, and what orjson refuses is written by json."""
    import numpy as np

    from roller_rig.rig.recording.schema import JSON_ENCODER, record_encoder, sanitize

    enc = record_encoder(("a", "b"))
    cases: list[tuple[Any, Any]] = [
        (1.5, -0.0),
        (2.8272102704404358e-05, 1e300),
        (math.nan, math.inf),
        (-math.inf, None),
        (True, 7),
        (2**63 - 1, -(2**63)),
        (2**64 + 3, 10**30),  # beyond orjson's 64 bits: json writes them
        ("RUNNING", "é\u2028"),
        ("\ud800", "x"),  # a lone surrogate: json escapes it
        (np.float64(0.1), np.int64(-3)),
        (np.bool_(True), np.float32(0.5)),
        (b"\x00\xff", bytearray(b"ab")),
    ]
    for values in cases:
        got = enc(1, values)
        want = JSON_ENCODER.encode(dict(zip(("a", "b"), sanitize(values), strict=True)))
        assert json.loads(got) == json.loads(want), values
        for v, back in zip(values, json.loads(got).values(), strict=True):
            if isinstance(v, float) and math.isfinite(v):
                assert back == v and math.copysign(1, back) == math.copysign(1, v)
    assert enc(1, (2**64 + 3, 1)) == b'{"a":18446744073709551619,"b":1}'
    with pytest.raises(TypeError):
        enc(1, (object(), 1))
    with pytest.raises(TypeError):  # a dataclass is refused, as json refuses it
        enc(1, (RecorderConfig(), 1))


def test_fixed_layout_channel_is_cdr_that_foxglove_and_numpy_read(tmp_path: Path) -> None:
    """A fixed-layout channel: schema encoding ros2msg, message encoding cdr, every
    payload the same length, fields aligned to their size after the 4-byte CDR header;
    the topic decodes in one np.frombuffer, NaN and int64 extremes included."""
    import struct

    import numpy as np

    rec = Recorder(RecorderConfig(chunk_size=2048))
    fields = [
        Field("ok", "boolean"),
        Field("x", unit="m", description="a length"),
        Field("n", "integer"),
        Field("flag", "boolean"),
    ]
    cid = rec.register_fixed_channel("/fixed", "rig/msg/Sample", fields)
    path = tmp_path / "fixed.mcap"
    rec.start(path)
    sent = [
        (i % 2 == 0, math.nan if i == 3 else i * 0.5, -(2**63) + i, i % 3 == 0) for i in range(700)
    ]
    for i, values in enumerate(sent):
        assert rec.push(cid, T0 + i * 1000, values)
    assert rec.push(cid, T0, (1.0,))  # wrong arity: invalid, not fatal
    status = rec.stop()
    assert (status.state, status.written, status.invalid) == ("stopped", 700, 1)
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        ch = next(c for c in summary.channels.values() if c.topic == "/fixed")
        schema = summary.schemas[ch.schema_id]
        assert (schema.name, schema.encoding, ch.message_encoding) == (
            "rig/msg/Sample",
            "ros2msg",
            "cdr",
        )
        assert schema.data.decode().splitlines() == [
            "bool ok",
            "float64 x  # a length [m]",
            "int64 n",
            "bool flag",
        ]
        payloads = [m.data for _, _, m in reader.iter_messages(topics=["/fixed"])]
    # CDR: header 00 01 00 00, bool at 0, float64 at 8, int64 at 16, bool at 24 (after the header)
    assert {len(p) for p in payloads} == {4 + 25}
    assert payloads[1] == b"\x00\x01\x00\x00" + struct.pack("<?7xdq?", *sent[1])
    scan = logread.scan_log(path, columns={"/fixed": {"x": "float", "ok": "bool"}})
    col = scan.columns["/fixed"]
    assert np.array_equal(col.values["x"], [v[1] for v in sent], equal_nan=True)
    assert col.values["ok"].tolist() == [v[0] for v in sent]
    assert (col.t_ns - _offset(path)).tolist() == [T0 + i * 1000 for i in range(700)]
    msgs = list(logread.iter_messages(path, "/fixed"))
    assert msgs[5].data == {"ok": False, "x": 2.5, "n": -(2**63) + 5, "flag": False}
    with pytest.raises(InitializationError, match="fixed-layout channel takes"):
        Recorder().register_fixed_channel("/s", "rig/msg/S", [Field("name", "string")])
    with pytest.raises(InitializationError, match="pkg/msg/Type"):
        Recorder().register_fixed_channel("/s", "rig.S", [Field("a")])


def test_log_times_are_unix_epoch_advanced_by_the_monotonic_clock(tmp_path: Path) -> None:
    """The producers stamp on the monotonic clock; the file holds Unix epoch log times
    (the first within a minute of time.time()), the offset in metadata rig.recording,
    and the spacing of the pushed stamps exactly."""
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "rig.X", ["a"])
    path = tmp_path / "epoch.mcap"
    rec.start(path)
    t = time.monotonic_ns()
    for i in range(5):
        assert rec.push(cid, t + i * 123_456, (float(i),))
    rec.stop()
    info = logread.read_info(path)
    meta = info.metadata["rig.recording"]
    assert meta["time_base"] == "unix_epoch"
    off = int(meta["epoch_offset_ns"])
    got = [m.log_time_ns for m in logread.iter_messages(path, "/x")]
    assert abs(got[0] * 1e-9 - time.time()) < 60.0
    assert got == [t + i * 123_456 + off for i in range(5)]
    with path.open("rb") as fh:
        msgs = [m for _, _, m in make_reader(fh).iter_messages(topics=["/x"])]
    assert [m.publish_time for m in msgs] == got


def test_recorder_thread_stack_setting_is_restored(tmp_path: Path) -> None:
    """The recorder starts its thread with a small stack (a locked 8 MiB stack costs the
    daemon milliseconds under mlockall) and leaves the process-wide setting as it was."""
    import threading

    before = threading.stack_size()
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "rig.X", ["a"])
    rec.start(tmp_path / "a.mcap")
    assert rec.push(cid, 1, (1.0,))
    assert threading.stack_size() == before
    assert rec.stop().written == 1


def _process_gone(pid: int) -> bool:
    """The process has exited (reaped, or a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_one_writer_process_serves_consecutive_recordings(tmp_path: Path) -> None:
    """After a clean stop the writer process waits for the next recording: a second
    start forks nothing (the same pid) and both files are complete; close() ends it."""
    rec = Recorder(RecorderConfig(chunk_size=1024))
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    pids = []
    for name in ("a.mcap", "b.mcap", "c.mcap"):
        rec.start(tmp_path / name)
        pids.append(rec.writer_pid)
        for i in range(50):
            assert rec.push(cid, T0 + i, (float(i), 1.0))
        st = rec.stop()
        assert st.state == "stopped" and st.written == 50 and st.dropped == 0
        assert not _process_gone(rec.writer_pid)  # idle, not exited
    assert pids[0] == pids[1] == pids[2]
    for name in ("a.mcap", "b.mcap", "c.mcap"):
        info = logread.read_info(tmp_path / name)
        assert info.complete and logread.load_topic(tmp_path / name, "/x")["a"].size == 50
    assert rec.close().state == "stopped"
    _wait(lambda: _process_gone(pids[0]))
    # and the recorder starts again after close(), with a new process
    rec.start(tmp_path / "d.mcap")
    assert rec.writer_pid != pids[0]
    rec.push(cid, T0, (1.0, 2.0))
    assert rec.close().written == 1
    assert logread.read_info(tmp_path / "d.mcap").complete


def test_a_dead_idle_writer_is_replaced_at_the_next_start(tmp_path: Path) -> None:
    """The idle writer process killed between two recordings: the next start spawns a
    new one and records as usual; a recorder dropped without close() lets its idle
    writer exit (end of file on the socket)."""
    rec = Recorder(RecorderConfig())
    cid = rec.register_channel("/x", "t.X", ["a", "b"])
    rec.start(tmp_path / "a.mcap")
    rec.stop()
    first = rec.writer_pid
    os.kill(first, signal.SIGKILL)
    _wait(lambda: _process_gone(first))
    rec.start(tmp_path / "b.mcap")
    assert rec.writer_pid != first
    assert rec.push(cid, T0, (1.0, 2.0))
    st = rec.stop()
    assert st.state == "stopped" and st.written == 1
    second = rec.writer_pid
    del rec
    import gc

    gc.collect()
    _wait(lambda: _process_gone(second))


def test_writer_process_drops_an_inherited_realtime_policy(tmp_path: Path) -> None:
    """A recording started from a SCHED_FIFO thread (a child inherits its parent
    thread's policy) still gets a SCHED_OTHER writer process."""
    import threading

    rec = Recorder(RecorderConfig())
    rec.register_channel("/x", "t.X", ["a"])
    out: dict[str, Any] = {}

    def start_as_fifo() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        except PermissionError:
            out["skip"] = True
            return
        rec.start(tmp_path / "a.mcap")

    t = threading.Thread(target=start_as_fifo)
    t.start()
    t.join()
    if out.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    try:
        _wait(lambda: os.sched_getscheduler(rec.writer_pid) == os.SCHED_OTHER)
    finally:
        rec.close()
