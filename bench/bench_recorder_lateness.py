"""Lateness of a 1 kHz RT loop that pushes the recorder's mix, per recorder mode (issue 6).

    .venv/bin/python bench/bench_recorder_lateness.py [--seconds 10] [--repeat 2]
        [--modes off,thread,process,process-rt] [--loop-cpu 1] [--recorder KEY=VALUE ...]

The loop is rig.loop.Loop with SCHED_FIFO 80 on ``--loop-cpu``, mlockall, 1 us timer
slack and a 100 us switch interval (what config/loop.toml and deploy/rig-daemon.service
give the daemon), about 20 us of pure-Python work a cycle, and bench_recorder's mix (4 CAN
frames and 5 records a cycle) pushed in update(). Modes:

- off: no recorder;
- thread: the writer thread, aligned to the loop (Recorder.align_to_loop);
- process: the writer process (the default), aligned, kept off the loop's CPU;
- process-rt: the same with the shipper thread SCHED_FIFO 70 on the loop's CPU, as the
  daemon runs it.

The modes alternate ``--repeat`` times; each line is one run's lateness p50/p99/max and
overruns (the machine's noise shows as the spread between repeats of one mode); the last
lines give each mode's median p99 over its runs and its growth over ``off`` (the
figure of the issue-6 target: at most 20 us). Needs
the RT privileges (root, or the limits of deploy/rig-daemon.service); without them the
loop runs unprivileged and says so.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))

from bench_recorder import Mix

from rig.config import from_table
from rig.errors import ConfigError
from rig.loop import Loop
from rig.recorder import Recorder, RecorderConfig
from rig.rt import LoopConfig


class _Cycle:
    def __init__(self, mix: Mix | None) -> None:
        self.mix = mix
        self.k = 0

    def read(self, t: float, dt: float) -> None:
        x = 0
        for i in range(300):  # about 20 us of work
            x += i

    def update(self, t: float, dt: float) -> None:
        if self.mix is not None:
            self.mix.cycle(self.k, time.monotonic_ns())
        self.k += 1

    def write(self, t: float, dt: float) -> None:
        pass


def run(
    mode: str,
    seconds: float,
    loop_cpu: int,
    use_end: bool = True,
    recorder: Mapping[str, Any] | None = None,
) -> tuple[str, float]:
    lc = LoopConfig(
        rate_hz=1000.0,
        sched_fifo_priority=80,
        cpu_affinity=(loop_cpu,),
        mlockall=True,
        timer_slack_s=1e-6,
        switch_interval_s=1e-4,
    )
    with tempfile.TemporaryDirectory() as d:
        rec: Recorder | None = None
        mix: Mix | None = None
        if mode != "off":
            table = {**(recorder or {}), "writer": "thread" if mode == "thread" else "process"}
            rec = Recorder(from_table(RecorderConfig, table, "--recorder"))
            mix = Mix(rec)
        loop = Loop(_Cycle(mix), lc, max_cycles=int(seconds * 1000))
        if rec is not None:
            rt = mode == "process-rt"
            rec.align_to_loop(
                lambda: loop.t0_ns if loop.running else 0,
                lc.period_ns,
                sched_fifo_priority=70 if rt else 0,
                cpu_affinity=(loop_cpu,),
                cycle_end_ns=lambda: loop.cycle_end_ns,
            )
            rec.start(Path(d) / "bench.mcap")
        r = loop.run()
        dropped = rec.stop().dropped if rec is not None else 0
    s = r.summary
    assert s is not None
    denied = [str(x) for x in r.rt_results if not x.ok]
    line = (
        f"{mode:10s} lateness p50 {s.lateness_p50_s * 1e6:4.0f} p99 "
        f"{s.lateness_p99_s * 1e6:5.0f} max {s.lateness_max_s * 1e6:6.0f} us, overruns "
        f"{r.overruns}, dropped {dropped}" + (f" (RT refused: {denied})" if denied else "")
    )
    return line, s.lateness_p99_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--modes", default="off,thread,process,process-rt")
    ap.add_argument("--loop-cpu", type=int, default=1)
    ap.add_argument(
        "--recorder",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [recorder] setting for the recorder modes (TOML value), e.g. "
        "loop_gap_before_s=4.5e-4, fsync=true, zstd_level=3; repeatable",
    )
    ap.add_argument(
        "--fixed-gap",
        action="store_true",
        help="align to the fixed gap only, not to the end of each cycle",
    )
    args = ap.parse_args()
    recorder: dict[str, Any] = {}
    for item in args.recorder:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--recorder {item!r}: expected KEY=VALUE")
        try:
            recorder[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as exc:
            ap.error(f"--recorder {item!r}: {value!r} is not a TOML value: {exc}")
    try:
        from_table(RecorderConfig, recorder, "--recorder")
    except ConfigError as exc:
        ap.error(str(exc))
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("off", "thread", "process", "process-rt"):
            ap.error(f"unknown mode {m!r}")
    p99: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(args.repeat):
        for m in modes:
            line, worst = run(m, args.seconds, args.loop_cpu, not args.fixed_gap, recorder)
            p99[m].append(worst)
            print(line, flush=True)
    base = statistics.median(p99["off"]) if "off" in p99 else None
    for m, v in p99.items():
        med = statistics.median(v)
        growth = f", growth over off {(med - base) * 1e6:+.0f} us" if base is not None else ""
        print(f"{m:10s} median p99 of {len(v)} runs {med * 1e6:5.1f} us{growth}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
