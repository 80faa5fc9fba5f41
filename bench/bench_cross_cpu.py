"""Does CPU work in another process, on the other CPU, delay the RT loop?

    .venv/bin/python bench/bench_cross_cpu.py [--repeat 5] [--seconds 6] [--burn-us 300]
        [--every-ms 2] [--loop-cpu 1]

The loop of bench_recorder_lateness (rig.runtime.loop.Loop, SCHED_FIFO 80 on ``--loop-cpu``,
mlockall, about 20 us of work a cycle, nothing recorded) runs in three conditions,
alternating ``--repeat`` times:

- idle: nothing else runs;
- burn: a separate process pinned to another CPU busy-spins ``--burn-us`` every
  ``--every-ms`` at whatever phase of the loop it happens to be;
- burn-gap: the same process, but each burst starts only in the loop's gap (from 0.3 ms
  after a deadline, and only if it ends 0.3 ms before the next), as the recorder's
  writer process aligns its work (rig.recorder.wait_for_gap).

The two processes share no memory, no lock and no file. On the shared 2-vCPU VM of the
development machines the unaligned burner raises the loop's p99 several times over;
that is why the writer process works only in the loop's gap (docs/logging.md). Each
line is one run; the last lines give each condition's median p99.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bench_recorder_lateness import _Cycle, _loop_config

from roller_rig.rig.recording.recorder import wait_for_gap
from roller_rig.rig.runtime.loop import Loop

PERIOD_NS = 1_000_000
GAP_NS = 300_000
ALL_CPUS = frozenset(os.sched_getaffinity(0))
"""Taken before the first run: the loop pins the main thread to its CPU."""


def burner(cpu: int, every_s: float, burn_ns: int, t0_ns: int) -> None:
    """Spin ``burn_ns`` every ``every_s``; with ``t0_ns`` (the loop's deadline 0) only
    inside the loop's gap. Runs until killed."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # not the loop's FIFO
    clock = time.monotonic_ns
    while True:
        time.sleep(every_s)
        if t0_ns:
            wait_for_gap(t0_ns, PERIOD_NS, GAP_NS, GAP_NS + burn_ns)
        end = clock() + burn_ns
        while clock() < end:
            pass


def run(condition: str, seconds: float, loop_cpu: int, burn_us: float, every_ms: float) -> float:
    """One run; returns the loop's lateness p99 [s] and prints a line."""
    lc = _loop_config(loop_cpu)
    loop = Loop(_Cycle(None), lc, max_cycles=int(seconds * 1000))
    others = sorted(ALL_CPUS - {loop_cpu})
    proc = None
    if condition != "idle":
        if not others:
            raise SystemExit("bench_cross_cpu: needs a CPU besides the loop's")
        # the burner starts now and waits on its stdin for the loop's deadline 0
        # (0: unaligned), which a helper thread writes once the loop runs
        proc = subprocess.Popen(
            [sys.executable, __file__, "--as-burner", str(others[0]), str(every_ms), str(burn_us)],
            stdin=subprocess.PIPE,
            text=True,
        )
    try:
        if proc is not None and proc.stdin is not None:

            def tell_phase() -> None:
                while not loop.running:
                    time.sleep(0.001)
                assert proc is not None and proc.stdin is not None
                proc.stdin.write(f"{loop.t0_ns if condition == 'burn-gap' else 0}\n")
                proc.stdin.flush()

            threading.Thread(target=tell_phase, daemon=True).start()
        r = loop.run()
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
    s = r.summary
    assert s is not None
    denied = [str(x) for x in r.rt_results if not x.ok]
    print(
        f"{condition:9s} lateness p50 {s.lateness_p50_s * 1e6:4.0f} p99 "
        f"{s.lateness_p99_s * 1e6:5.0f} max {s.lateness_max_s * 1e6:6.0f} us, overruns "
        f"{r.overruns}" + (f" (RT refused: {denied})" if denied else ""),
        flush=True,
    )
    return s.lateness_p99_s


def main() -> int:
    if len(sys.argv) == 5 and sys.argv[1] == "--as-burner":
        cpu, every_ms, burn_us = int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
        t0 = int(sys.stdin.readline() or 0)
        burner(cpu, every_ms * 1e-3, int(burn_us * 1e3), t0)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--burn-us", type=float, default=300.0)
    ap.add_argument("--every-ms", type=float, default=2.0)
    ap.add_argument("--loop-cpu", type=int, default=1)
    args = ap.parse_args()
    if not 0 < args.burn_us < 1000 - 2 * GAP_NS / 1000:
        ap.error(f"--burn-us must be in (0, {1000 - 2 * GAP_NS // 1000}) to fit the gap")
    p99: dict[str, list[float]] = {c: [] for c in ("idle", "burn", "burn-gap")}
    for _ in range(args.repeat):
        for c in p99:
            p99[c].append(run(c, args.seconds, args.loop_cpu, args.burn_us, args.every_ms))
    for c, v in p99.items():
        print(
            f"{c:9s} median p99 of {len(v)} runs {statistics.median(v) * 1e6:5.0f} us "
            f"(runs {', '.join(f'{x * 1e6:.0f}' for x in v)})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
