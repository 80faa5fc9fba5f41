"""Replay speed in multiples of real time on the reference log (issue 6, target >= 100x).

    .venv/bin/python bench/bench_replay.py [--repeat 5] [--log LOG.mcap]

Two figures, each the median over ``--repeat`` runs:

* controller re-run: rig.replay.replay over an already loaded log (the controller
  stepped cycle by cycle, the comparison with the logged commands);
* end to end: load_replay_log (reading and decoding the MCAP file: every message of
  the file is JSON-decoded, CAN frames included) plus the re-run.

Speed = the log's duration / the wall time.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from rig.replay import load_replay_log, replay

REFERENCE = Path(__file__).parents[1] / "tests" / "data" / "replay" / "reference.mcap"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--log", type=Path, default=REFERENCE)
    args = ap.parse_args()
    rerun: list[float] = []
    total: list[float] = []
    log = load_replay_log(args.log)
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        lg = load_replay_log(args.log)
        t1 = time.perf_counter()
        res = replay(lg)
        t2 = time.perf_counter()
        assert res.exact
        rerun.append(t2 - t1)
        total.append(t2 - t0)
    d = log.duration_s
    rr, tt = statistics.median(rerun), statistics.median(total)
    print(f"log {args.log.name}: {log.cycles} cycles, {d:.3f} s, "
          f"{args.log.stat().st_size / 1e3:.0f} kB")
    print(f"controller re-run: {rr * 1e3:.1f} ms = {d / rr:.0f}x real time "
          f"({rr / log.cycles * 1e6:.1f} us per cycle), median of {args.repeat}")
    print(f"end to end (read + decode + re-run): {tt * 1e3:.1f} ms = {d / tt:.0f}x real time, "
          f"median of {args.repeat}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
