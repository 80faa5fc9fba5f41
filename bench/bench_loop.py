"""Benchmark of the fixed-rate loop: lateness, overruns and period at 1 kHz.

Runs :class:`rig.runtime.loop.Loop` for ``--duration`` seconds (default 60) with about
``--work-us`` microseconds (default 50) of dummy computation per cycle, split over
read, update and write, and reports lateness p50/p99/max, overruns, skipped deadlines,
period statistics and the phase times over the whole run, as a table and as JSON.
With ``--repeat N`` the run is repeated and the median of each figure is reported.

    .venv/bin/python bench/bench_loop.py --duration 10
    .venv/bin/python bench/bench_loop.py --duration 60 --sched-fifo 80 --affinity 1 --mlockall

The dummy work is a pure-Python computation calibrated once before the run (it does
not read the clock), so it behaves like real controller code under preemption.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from typing import Any

from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.runtime.rt import LoopConfig, load_loop_config


def _work(n: int) -> float:
    acc = 0.0
    for i in range(n):
        acc += (i & 7) * 0.5
    return acc


def calibrate(work_s: float) -> int:
    """Iterations of :func:`_work` that take about ``work_s`` seconds (median of 21)."""
    n = 1000
    samples = []
    for _ in range(21):
        t0 = time.perf_counter()
        _work(n)
        samples.append(time.perf_counter() - t0)
    per_iter = statistics.median(samples) / n
    return max(1, round(work_s / per_iter))


class DummyCycle:
    """read/update/write doing 20% / 60% / 20% of the calibrated work."""

    def __init__(self, iterations: int) -> None:
        self.n_read = max(1, iterations // 5)
        self.n_update = max(1, iterations - 2 * (iterations // 5))
        self.n_write = self.n_read
        self.sink = 0.0

    def read(self, t: float, dt: float) -> None:
        self.sink = _work(self.n_read)

    def update(self, t: float, dt: float) -> None:
        self.sink = _work(self.n_update)

    def write(self, t: float, dt: float) -> None:
        self.sink = _work(self.n_write)


def run_once(cfg: LoopConfig, duration_s: float, iterations: int) -> dict[str, Any]:
    cycles = max(1, round(duration_s * cfg.rate_hz))
    cfg = replace(cfg, stats_window=max(2, cycles), overrun_window=max(1, cycles))
    loop = Loop(DummyCycle(iterations), cfg, max_cycles=cycles)
    result = loop.run()
    assert result.summary is not None
    out: dict[str, Any] = dict(result.summary.as_dict())
    out["duration_s"] = result.duration_s
    out["rt"] = [str(r) for r in result.rt_results]
    return out


ROWS = [
    ("lateness p50", "lateness_p50_s", 1e6, "us"),
    ("lateness p99", "lateness_p99_s", 1e6, "us"),
    ("lateness max", "lateness_max_s", 1e6, "us"),
    ("period mean", "period_mean_s", 1e6, "us"),
    ("period std", "period_std_s", 1e6, "us"),
    ("period min", "period_min_s", 1e6, "us"),
    ("period max", "period_max_s", 1e6, "us"),
    ("read mean", "read_mean_s", 1e6, "us"),
    ("update mean", "update_mean_s", 1e6, "us"),
    ("write mean", "write_mean_s", 1e6, "us"),
    ("update max", "update_max_s", 1e6, "us"),
    ("cycles", "cycles", 1, ""),
    ("overruns", "overruns_total", 1, ""),
    ("skipped deadlines", "skipped_total", 1, ""),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="seconds per run (60)")
    p.add_argument("--repeat", type=int, default=1, help="runs; medians reported (1)")
    p.add_argument("--rate", type=float, default=None, help="loop rate [Hz] (config: 1000)")
    p.add_argument("--work-us", type=float, default=50.0, help="dummy work per cycle [us]")
    p.add_argument("--spin-us", type=float, default=None, help="spin window [us] (config)")
    p.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO", help="SCHED_FIFO prio")
    p.add_argument("--affinity", default="", help="CPUs to pin to, e.g. 1 or 0,1")
    p.add_argument("--mlockall", action="store_true", help="mlockall(MCL_CURRENT|MCL_FUTURE)")
    p.add_argument("--timer-slack-us", type=float, default=None, help="timer slack [us]")
    p.add_argument("--no-gc-freeze", action="store_true", help="leave the collector on")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON here")
    a = p.parse_args(argv)

    cfg = load_loop_config()
    cfg = replace(
        cfg,
        rate_hz=a.rate if a.rate is not None else cfg.rate_hz,
        spin_s=a.spin_us * 1e-6 if a.spin_us is not None else cfg.spin_s,
        sched_fifo_priority=a.sched_fifo,
        cpu_affinity=tuple(int(c) for c in a.affinity.split(",") if c.strip()),
        mlockall=a.mlockall,
        timer_slack_s=(
            a.timer_slack_us * 1e-6 if a.timer_slack_us is not None else cfg.timer_slack_s
        ),
        gc_freeze=not a.no_gc_freeze,
    )
    iterations = calibrate(a.work_us * 1e-6)
    runs = [run_once(cfg, a.duration, iterations) for _ in range(a.repeat)]
    median = {
        key: statistics.median(r[key] for r in runs)
        for key in runs[0]
        if isinstance(runs[0][key], (int, float))
    }
    report = {
        "config": {
            "rate_hz": cfg.rate_hz,
            "spin_s": cfg.spin_s,
            "work_s": a.work_us * 1e-6,
            "duration_s": a.duration,
            "repeat": a.repeat,
            "sched_fifo_priority": cfg.sched_fifo_priority,
            "cpu_affinity": list(cfg.cpu_affinity),
            "mlockall": cfg.mlockall,
            "timer_slack_s": cfg.timer_slack_s,
            "gc_freeze": cfg.gc_freeze,
        },
        "rt": runs[0]["rt"],
        "median": median,
        "runs": runs,
    }
    w = sys.stdout.write
    for line in runs[0]["rt"]:
        w(f"rt: {line}\n")
    w(
        f"loop {cfg.rate_hz:g} Hz, {a.work_us:g} us work, {a.duration:g} s x {a.repeat}"
        f"{' (medians)' if a.repeat > 1 else ''}\n"
    )
    for label, key, scale, unit in ROWS:
        v = median[key] * scale
        w(f"  {label:<18} {v:>10.1f} {unit}\n" if unit else f"  {label:<18} {v:>10.0f}\n")
    text = json.dumps(report, indent=2)
    w(text + "\n")
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
