"""Replay speed in multiples of real time (target >= 100 x on a one-minute recording).

    .venv/bin/python bench/bench_replay.py [--repeat 5] [--log LOG.mcap] [--long K]
                                           [--profile]

Three figures per log, each the median over ``--repeat`` runs:

* controller re-run: rig.tools.replay.replay over an already loaded log (the controller
  stepped cycle by cycle, the comparison with the logged commands);
* load: rig.tools.replay.load_replay_log. On a recording with the fixed-layout channel
  /ctrl/cycle it reads the library summary, then only that channel's messages through
  the chunk and message indexes (rig.recording.fixed_read), decoded in one numpy call;
  on an older recording (the committed reference) it walks every record with the mcap
  library's StreamReader and decodes the five controller channels' JSON messages;
* end to end: load plus re-run, in process.

Without ``--log`` two logs are measured: the committed reference (an older recording:
monotonic log times, no /ctrl/cycle, 2.15 s) and a long log in the recorder's current
format built from K copies of it (``--long``, default 28: about one minute), written
with foxglove-sdk's MCAP writer as the recorder writes (64 KiB zstd chunks, message indexes,
Unix epoch log times, metadata ``rig.recording`` with the epoch offset) under /tmp:
every message of the reference plus one /ctrl/cycle message per cycle with the same
values; a 2 ms step between copies makes replay re-seed the controller state from the
log, so the replay stays exact. ``--profile`` prints where the long log's load spends
its time (cProfile, the ten largest cumulative entries).

Speed = the log's duration / the wall time.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import tempfile
import time
from pathlib import Path

from roller_rig.rig.daemon.channels import Cycle, Torque
from roller_rig.rig.recording.schema import (
    RECORDING_METADATA,
    TIME_BASE_EPOCH,
    fixed_encoder,
    fixed_layout,
)
from roller_rig.rig.tools.replay import load_replay_log, replay

REFERENCE = Path(__file__).parents[1] / "tests" / "data" / "replay" / "reference.mcap"
ONE_MINUTE_COPIES = 28
"""Copies of the 2.15-s reference that make about a minute."""


def build_long_log(k: int, out: Path) -> Path:
    """K copies of the reference log in the recorder's current format (see the module
    docstring); returns ``out``."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    from mcap.reader import make_reader

    ref = load_replay_log(REFERENCE)  # the controller's values per cycle
    row_of = {int(t): i for i, t in enumerate(ref.t_ns)}
    with REFERENCE.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        messages = [(ch.id, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
        attachments = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    first = min(t for _, t, _ in messages)
    span = max(t for _, t, _ in messages) - first + 1_000_000
    offset = time.time_ns() - first  # the copies' log times: Unix epoch from now
    torque = next(c.id for c in summary.channels.values() if c.topic == Torque.topic)
    layout = fixed_layout(Cycle.schema, Cycle.fields)
    encode = fixed_encoder(layout)
    ctx = foxglove.Context()
    w = foxglove.open_mcap(
        out,
        allow_overwrite=True,
        context=ctx,
        writer_options=MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=65536, compression_threads=0
        ),
    )
    channels = {}
    for cid, c in summary.channels.items():
        s = summary.schemas.get(c.schema_id)
        schema = foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data) if s else None
        channels[cid] = foxglove.Channel(
            c.topic,
            schema=schema,
            message_encoding=c.message_encoding,
            context=ctx,
            metadata=dict(c.metadata),
        )
    cycle = foxglove.Channel(
        Cycle.topic,
        schema=foxglove.Schema(name=Cycle.schema, encoding="ros2msg", data=layout.ros2msg.encode()),
        message_encoding="cdr",
        context=ctx,
        metadata={"fields": ",".join(layout.fields)},
    )
    for name, meta in metadata:
        if name == RECORDING_METADATA:
            meta = {**meta, "time_base": TIME_BASE_EPOCH, "epoch_offset_ns": str(offset)}
        w.write_metadata(name, meta)
    for name, media, data in attachments:
        w.attach(
            log_time=offset + first,
            create_time=offset + first,
            name=name,
            media_type=media,
            data=data,
        )
    for i in range(k):
        shift = offset + i * (span + 1_000_000)
        for cid, t, data in messages:
            channels[cid].log(data, log_time=t + shift)
            j = row_of.get(t) if cid == torque else None
            if j is not None:
                row = (
                    ref.y_f[j], ref.psi_f[j], ref.y_r[j], ref.psi_r[j],
                    ref.y_ref_f[j], ref.y_ref_r[j], ref.tau_f[j], ref.tau_r[j],
                    ref.torque_limit[j], ref.integrator_f[j], ref.derivative_f[j],
                    ref.integrator_r[j], ref.derivative_r[j], t + shift - offset,
                    ref.enabled[j], ref.valid_f[j], ref.valid_r[j],
                )  # fmt: skip
                cycle.log(encode(t, row), log_time=t + shift)
    w.close()
    return out


def measure(path: Path, repeat: int) -> None:
    """Print the three figures for one log."""
    rerun: list[float] = []
    load: list[float] = []
    total: list[float] = []
    log = load_replay_log(path)
    for _ in range(repeat):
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
    print(f"log {path.name}: {log.cycles} cycles, {d:.3f} s, {path.stat().st_size / 1e3:.0f} kB")
    print(
        f"  controller re-run: {rr * 1e3:.1f} ms = {d / rr:.0f}x real time "
        f"({rr / log.cycles * 1e6:.1f} us per cycle), median of {repeat}"
    )
    print(
        f"  load (read + decode): {ld * 1e3:.1f} ms = {d / ld:.0f}x real time, median of {repeat}"
    )
    print(
        f"  end to end (load + re-run): {tt * 1e3:.1f} ms = {d / tt:.0f}x real time, "
        f"median of {repeat}"
    )


def profile(path: Path) -> None:
    """Print the ten largest cumulative entries of one load of ``path``."""
    prof = cProfile.Profile()
    prof.enable()
    load_replay_log(path)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(10)
    print(out.getvalue())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--log", type=Path, default=None, help="benchmark this log only")
    ap.add_argument(
        "--long",
        type=int,
        default=ONE_MINUTE_COPIES,
        metavar="K",
        help=f"copies of the reference in the long log (default {ONE_MINUTE_COPIES})",
    )
    ap.add_argument("--profile", action="store_true", help="profile the long log's load")
    args = ap.parse_args()
    if args.log is not None:
        paths = [args.log]
    else:
        long_log = Path(tempfile.gettempdir()) / f"rig-bench-replay-long-{args.long}.mcap"
        paths = [REFERENCE, build_long_log(args.long, long_log)]
    for path in paths:
        measure(path, args.repeat)
    if args.profile:
        profile(paths[-1])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
