"""rig/logread_split.py: a long recording's columns read on two CPUs are exactly what the
one-process fast reader and the mcap library read, on whole, cut and corrupted files;
when the child cannot help (it fails, a channel is defined after the first chunk) this
process reads the rest itself, with the same result."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.writer import CompressionType, IndexType, Writer
from test_logread_fast import SMALL_COLUMNS, T0, _assert_same
from test_logread_fast import _small as _small_recording
from test_logread_index import _bench, _records

from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording import reader_split as logread_split
from roller_rig.rig.tools.replay import COLUMNS, load_replay_log, replay

ROOT = Path(__file__).parents[1]
TOPICS = ("/a",)


@pytest.fixture()
def splits(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, int]]:
    """Split every file (however small) and count forks and merged child parts."""
    if logread_split.cpus_available() < 2:
        pytest.skip("one CPU: the reader does not split")
    seen = {"forks": 0, "merged": 0}
    fork, merge = logread_split._fork, logread_split._merge

    def counting_fork(*a: Any) -> Any:
        got = fork(*a)
        seen["forks"] += got is not None
        return got

    def counting_merge(*a: Any) -> Any:
        seen["merged"] += 1
        return merge(*a)

    monkeypatch.setattr(logread_split, "SPLIT_MIN_BYTES", 0)
    monkeypatch.setattr(logread_split, "_fork", counting_fork)
    monkeypatch.setattr(logread_split, "_merge", counting_merge)
    yield seen


@pytest.fixture(scope="module")
def long_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Eight copies of the reference log (16 s), without and with message indexes."""
    d = tmp_path_factory.mktemp("long")
    bench = _bench()
    return (
        bench.build_long_log(8, d / "plain.mcap", message_index=False),
        bench.build_long_log(8, d / "indexed.mcap", message_index=True),
    )


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    _small_recording(path, n=2000)
    return path


def _same(a: logread.LogScan, b: logread.LogScan) -> None:
    assert a.info == b.info
    assert a.attachments == b.attachments
    assert a.columns.keys() == b.columns.keys()
    for t, got in a.columns.items():
        assert got.t_ns.tobytes() == b.columns[t].t_ns.tobytes()
        assert got.values.keys() == b.columns[t].values.keys()
        for f, arr in got.values.items():
            want = b.columns[t].values[f]
            assert arr.dtype == want.dtype and arr.tobytes() == want.tobytes(), (t, f)


def _one_pass(path: Path, cols: dict[str, dict[str, str]], mp: pytest.MonkeyPatch) -> Any:
    with mp.context() as m:
        m.setattr(logread_split, "SPLIT_MIN_BYTES", 1 << 62)
        return logread._scan_log_fast(path, (), cols)


def test_long_logs_read_on_two_cpus_as_in_one_pass(
    long_pair: tuple[Path, Path], splits: dict[str, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    for path in long_pair:
        got = logread._scan_log_fast(path, (), COLUMNS)
        _same(got, _one_pass(path, COLUMNS, monkeypatch))
    assert splits == {"forks": 2, "merged": 2}
    # and replay on it is exact, as on the one-pass read
    result = replay(load_replay_log(long_pair[1]))
    assert result.exact


def test_split_reads_as_the_library_reads(small_log: Path, splits: dict[str, int]) -> None:
    _assert_same(small_log, (), SMALL_COLUMNS)
    assert splits["merged"] == 1


@pytest.mark.parametrize("where", [0.3, 0.5, 0.7, 0.99])
def test_a_cut_file_reads_the_same(
    tmp_path: Path, small_log: Path, splits: dict[str, int], where: float
) -> None:
    data = small_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * where)])
    _assert_same(cut, (), SMALL_COLUMNS)
    assert splits["forks"] == 1


@pytest.mark.parametrize("which", ["second", "middle", "last"])
def test_a_corrupted_chunk_reads_the_same(
    tmp_path: Path, small_log: Path, splits: dict[str, int], which: str
) -> None:
    """A chunk whose CRC fails ends the reading there, in either half."""
    data = bytearray(small_log.read_bytes())
    chunks = [r for r in _records(bytes(data)) if r[0] == 0x06]
    k = {"second": 1, "middle": len(chunks) // 2, "last": len(chunks) - 1}[which]
    _op, _s, e = chunks[k]
    data[e - 3] ^= 0xFF  # inside the compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    fast = _assert_same(bad, (), SMALL_COLUMNS)
    assert fast.info.truncated_reason.startswith("last chunk is incomplete")
    assert splits["forks"] == 1


def test_a_failing_child_leaves_the_rest_to_this_process(
    small_log: Path, splits: dict[str, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*a: Any) -> Any:
        raise RuntimeError("the child fails")

    monkeypatch.setattr(logread_split, "_child_part", broken)
    got = logread._scan_log_fast(small_log, (), SMALL_COLUMNS)
    assert splits == {"forks": 1, "merged": 0}
    _same(got, _one_pass(small_log, SMALL_COLUMNS, monkeypatch))


def test_a_child_that_hangs_is_killed(
    small_log: Path, splits: dict[str, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    import time

    def hang(*a: Any) -> Any:
        time.sleep(60)

    monkeypatch.setattr(logread_split, "_child_part", hang)
    monkeypatch.setattr(logread_split, "CHILD_TIMEOUT_S", 0.5)
    got = logread._scan_log_fast(small_log, (), SMALL_COLUMNS)
    assert splits == {"forks": 1, "merged": 0}
    _same(got, _one_pass(small_log, SMALL_COLUMNS, monkeypatch))


def _late_channel_log(path: Path) -> None:
    """Channel /b is defined in the middle of the file, after many chunks of /a."""
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=512, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start()
        sid = w.register_schema("t.A", "jsonschema", b"{}")
        a = w.register_channel("/a", "json", sid, {"fields": "i,x,ok"})
        for i in range(3000):
            if i == 1000:
                b = w.register_channel("/b", "json", sid, {"fields": "i,x,ok"})
            w.add_message(
                a, log_time=T0 + i, data=b'{"i":%d,"x":0.5,"ok":true}' % i, publish_time=0
            )
            if i >= 1000:
                w.add_message(
                    b, log_time=T0 + i, data=b'{"i":%d,"x":2,"ok":false}' % i, publish_time=0
                )
        w.finish()


def test_a_channel_defined_after_the_first_chunk_is_read_by_this_process(
    tmp_path: Path, splits: dict[str, int]
) -> None:
    path = tmp_path / "late.mcap"
    _late_channel_log(path)
    cols = {"/a": SMALL_COLUMNS["/a"], "/b": SMALL_COLUMNS["/a"]}
    fast = _assert_same(path, (), cols)
    assert len(fast.columns["/b"].t_ns) == 2000
    assert splits["forks"] == 1 and splits["merged"] == 0


def test_small_files_and_whole_messages_are_read_in_one_pass(
    small_log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[int] = []
    fork = logread_split._fork
    monkeypatch.setattr(logread_split, "_fork", lambda *a: calls.append(1) or fork(*a))
    assert small_log.stat().st_size < logread_split.SPLIT_MIN_BYTES
    logread._scan_log_fast(small_log, (), SMALL_COLUMNS)
    monkeypatch.setattr(logread_split, "SPLIT_MIN_BYTES", 0)
    logread._scan_log_fast(small_log, TOPICS, SMALL_COLUMNS)  # whole messages: one pass
    assert calls == []
