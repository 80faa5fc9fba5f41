"""Replay speed in multiples of real time on the reference log (issue 6, target >= 100x).

    .venv/bin/python bench/bench_replay.py [--repeat 5] [--log LOG.mcap] [--long K]
                                           [--reader fast|mcap]

Three figures, each the median over ``--repeat`` runs:

* controller re-run: rig.replay.replay over an already loaded log (the controller
  stepped cycle by cycle, the comparison with the logged commands);
* load: rig.replay.load_replay_log (rig.logread's fast reader by default: it walks the
  MCAP records with struct, decompresses and CRC-checks each chunk, skips the messages
  of channels replay does not need, CAN frames included, without decoding them, and
  decodes the five controller channels' messages with orjson, then reads the needed
  fields column by column);
  ``--reader mcap`` loads through the mcap library's StreamReader and json instead;
* end to end: load plus re-run, in process.

``--long K`` benchmarks a longer log built from the reference: K copies one after the
other (written with the mcap library, 64 KiB zstd chunks as the recorder's default,
under /tmp, not in git); between copies one extra /meas/laser message makes a gap, so
each copy's controller state is re-seeded from the log and the replay stays exact.

Speed = the log's duration / the wall time.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import tempfile
import time
from pathlib import Path

from rig import logread
from rig import replay as replay_mod
from rig.replay import load_replay_log, replay

REFERENCE = Path(__file__).parents[1] / "tests" / "data" / "replay" / "reference.mcap"


def build_long_log(k: int, out: Path) -> Path:
    """K copies of the reference log, shifted in time, with a gap between copies."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    with REFERENCE.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        messages = [(ch.id, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
        attachments = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    first = min(t for _, t, _ in messages)
    span = max(t for _, t, _ in messages) - first + 1_000_000
    laser = next(c.id for c in summary.channels.values() if c.topic == "/meas/laser")
    laser_msg = next(d for cid, _, d in messages if cid == laser)
    with out.open("wb") as fh:
        w = Writer(
            fh, chunk_size=65536, compression=CompressionType.ZSTD, index_types=IndexType.CHUNK
        )
        w.start()
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
            for cid, c in summary.channels.items()
        }
        for i in range(k):
            shift = i * (span + 1_000_000)
            if i:  # a cycle in /meas/laser only: replay sees a gap and re-seeds the state
                t = shift + first - 1_000_000
                w.add_message(channel_ids[laser], log_time=t, data=laser_msg, publish_time=t)
            for cid, t, data in messages:
                w.add_message(
                    channel_ids[cid], log_time=t + shift, data=data, publish_time=t + shift
                )
        for name, media, data in attachments:
            w.add_attachment(
                log_time=first, create_time=first, name=name, media_type=media, data=data
            )
        for name, meta in metadata:
            w.add_metadata(name, meta)
        w.finish()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--log", type=Path, default=REFERENCE)
    ap.add_argument(
        "--long",
        type=int,
        default=0,
        metavar="K",
        help="benchmark K copies of the reference log instead",
    )
    ap.add_argument("--reader", choices=("fast", "mcap"), default="fast")
    args = ap.parse_args()
    path: Path = args.log
    if args.long:
        path = build_long_log(
            args.long, Path(tempfile.gettempdir()) / f"rig-bench-replay-long-{args.long}.mcap"
        )
    if args.reader != "fast":
        replay_mod.logread.scan_log = functools.partial(  # type: ignore[assignment]
            logread.scan_log, reader=args.reader
        )
    rerun: list[float] = []
    load: list[float] = []
    total: list[float] = []
    log = load_replay_log(path)
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        lg = load_replay_log(path)
        t1 = time.perf_counter()
        res = replay(lg)
        t2 = time.perf_counter()
        assert res.exact
        rerun.append(t2 - t1)
        load.append(t1 - t0)
        total.append(t2 - t0)
    d = log.duration_s
    rr, ld, tt = statistics.median(rerun), statistics.median(load), statistics.median(total)
    print(
        f"log {path.name}: {log.cycles} cycles, {d:.3f} s, "
        f"{path.stat().st_size / 1e3:.0f} kB; reader {args.reader}"
    )
    print(
        f"controller re-run: {rr * 1e3:.1f} ms = {d / rr:.0f}x real time "
        f"({rr / log.cycles * 1e6:.1f} us per cycle), median of {args.repeat}"
    )
    print(
        f"load (read + decode): {ld * 1e3:.1f} ms = {d / ld:.0f}x real time, "
        f"median of {args.repeat}"
    )
    print(
        f"end to end (load + re-run): {tt * 1e3:.1f} ms = {d / tt:.0f}x real time, "
        f"median of {args.repeat}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
