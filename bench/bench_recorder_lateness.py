"""Lateness of a 1 kHz RT loop with and without recording (the p99 may grow by at most
20 us).

    .venv/bin/python bench/bench_recorder_lateness.py [--seconds 120] [--segment 2]
        [--guard 0.5] [--repeat 3] [--control] [--loop-cpu 1] [--recorder KEY=VALUE ...]
    .venv/bin/python bench/bench_recorder_lateness.py --method runs [--seconds 10]
        [--repeat 2] [--modes off,process,process-rt] [...]

The loop is rig.loop.Loop with SCHED_FIFO 80 on ``--loop-cpu``, mlockall, 1 us timer
slack and a 100 us switch interval (what config/loop.toml and deploy/rig-daemon.service
give the daemon), about 20 us of pure-Python work a cycle; when recording it pushes
bench_recorder's mix (4 CAN frames and 5 records a cycle) in update().

``--method interleaved`` (the default, the figure of the target): one long loop run in
segments of ``--segment`` seconds, recording in every other one. A helper thread starts
the recorder (writer process, aligned to the loop, shipper SCHED_FIFO 70 on the loop's
CPU, as the daemon runs it) at the start of an "on" segment and stops it at its end, so
an "off" segment has no recorder at all: no writer process, no shipper thread. The
first ``--guard`` seconds of every segment are left out (the writer process's start and
the footer's write). Each cycle's lateness is measured in read(). The script prints the
p50/p99/max of the "off" and "on" cycles pooled, the p99 growth, the median over
consecutive off/on segment pairs of their p99 difference, and cycles with a skipped
deadline per condition. Why interleaved: on the shared 2-vCPU VM the hypervisor takes
the loop's vCPU away in bursts of seconds (the p99 of one second of a loop with nothing
else running ranged 4-622 us), so separate runs differ by 20-250 us in p99 whatever
they do; segments of 2 s sample both conditions under the same bursts.
``--control``: the same run with the recorder never started (both conditions "off"):
what the estimator gives when there is no difference.

``--method runs``: separate runs per mode, alternating ``--repeat`` times; each line is
one run's lateness p50/p99/max and overruns, the last lines each mode's median p99 and
its growth over ``off``. Modes:

- off: no recorder;
- process: the writer process, aligned to the loop (Recorder.align_to_loop), kept off
  the loop's CPU;
- process-rt: the same with the shipper thread SCHED_FIFO 70 on the loop's CPU, as the
  daemon runs it.

Both need the RT privileges (root, or the limits of deploy/rig-daemon.service); without
them the loop runs unprivileged and says so.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from bench_recorder import Mix

from roller_rig.rig.config import from_table
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.recording.recorder import Recorder, RecorderConfig, RecorderStatus
from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.runtime.rt import LoopConfig

ALL_CPUS = frozenset(os.sched_getaffinity(0))
"""Taken at import, before a run: the loop pins the main thread to its CPU."""


def _loop_config(loop_cpu: int) -> LoopConfig:
    return LoopConfig(
        rate_hz=1000.0,
        sched_fifo_priority=80,
        cpu_affinity=(loop_cpu,),
        mlockall=True,
        timer_slack_s=1e-6,
        switch_interval_s=1e-4,
    )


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


def _align(rec: Recorder, loop: Loop, loop_cpu: int, rt: bool, use_end: bool) -> None:
    """Align ``rec`` to ``loop`` as the daemon does (the shipper SCHED_FIFO 70 on the
    loop's CPU when ``rt``; the gap from each cycle's end when ``use_end``)."""
    rec.align_to_loop(
        lambda: loop.t0_ns if loop.running else 0,
        loop.config.period_ns,
        sched_fifo_priority=70 if rt else 0,
        cpu_affinity=(loop_cpu,),
        cycle_end_ns=(lambda: loop.cycle_end_ns) if use_end else None,
    )


def run(
    mode: str,
    seconds: float,
    loop_cpu: int,
    use_end: bool = True,
    recorder: Mapping[str, Any] | None = None,
) -> tuple[str, float]:
    lc = _loop_config(loop_cpu)
    with tempfile.TemporaryDirectory() as d:
        rec: Recorder | None = None
        mix: Mix | None = None
        if mode != "off":
            rec = Recorder(from_table(RecorderConfig, dict(recorder or {}), "--recorder"))
            mix = Mix(rec)
        loop = Loop(_Cycle(mix), lc, max_cycles=int(seconds * 1000))
        if rec is not None:
            _align(rec, loop, loop_cpu, mode == "process-rt", use_end)
            rec.start(Path(d) / "bench.mcap")
        r = loop.run()
        dropped = rec.close().dropped if rec is not None else 0
    s = r.summary
    assert s is not None
    denied = [str(x) for x in r.rt_results if not x.ok]
    line = (
        f"{mode:10s} lateness p50 {s.lateness_p50_s * 1e6:4.0f} p99 "
        f"{s.lateness_p99_s * 1e6:5.0f} max {s.lateness_max_s * 1e6:6.0f} us, overruns "
        f"{r.overruns}, dropped {dropped}" + (f" (RT refused: {denied})" if denied else "")
    )
    return line, s.lateness_p99_s


class _Segmented(_Cycle):
    """The interleaved run's cycle: each deadline's lateness [ns] (-1: the deadline was
    skipped); the mix is pushed while the toggling thread has set ``mix`` to
    ``recording_mix`` (None: not recording)."""

    def __init__(self, mix: Mix, deadlines: int) -> None:
        super().__init__(None)
        self.recording_mix = mix
        self.loop: Loop | None = None
        self.t0_ns = 0
        self.late = np.full(deadlines, -1, dtype=np.int64)

    def read(self, t: float, dt: float) -> None:
        now = time.monotonic_ns()
        if not self.t0_ns and self.loop is not None:
            self.t0_ns = self.loop.t0_ns  # set by the loop before its first cycle
        i = round(t * 1000.0)  # deadline index (1 kHz)
        if i < len(self.late):
            self.late[i] = now - self.t0_ns - i * 1_000_000
        super().read(t, dt)


def _toggle(
    loop: Loop,
    rec: Recorder,
    cyc: _Segmented,
    segment_ns: int,
    directory: Path,
    control: bool,
    loop_cpu: int,
    statuses: list[RecorderStatus],
    done: threading.Event,
) -> None:
    """Start the recorder at the start of every odd segment, stop it at its end (never
    with ``control``), each recording's final status into ``statuses``. Runs off the
    loop's CPU; sleeps between the segment boundaries; ``done`` is set when the loop
    has returned (also when it never ran)."""
    others = ALL_CPUS - {loop_cpu}
    if others:
        os.sched_setaffinity(0, others)
    # a thread inherits its creator's policy: after a first run the main thread is the
    # loop's SCHED_FIFO thread, and this one must not be
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    while not loop.running:
        if done.wait(0.001):
            return
    t0 = loop.t0_ns
    j = 0
    while loop.running:
        j += 1
        left = t0 + j * segment_ns - time.monotonic_ns()
        while left > 0 and loop.running:
            time.sleep(min(left * 1e-9, 0.1))
            left = t0 + j * segment_ns - time.monotonic_ns()
        if not loop.running:
            break
        if control:
            continue
        if j % 2 == 1:
            rec.start(directory / f"segment-{j:04d}.mcap")
            cyc.mix = cyc.recording_mix
        else:
            cyc.mix = None
            statuses.append(rec.stop())
    if cyc.mix is not None:
        cyc.mix = None
        statuses.append(rec.stop())


class Interleaved:
    """Lateness [us] of interleaved off/on segment pairs, after each segment's guard.

    ``pairs``: per complete pair (an "off" segment and the "on" segment after it), the
    lateness of the cycles that ran in each; ``skipped``/``deadlines``: deadlines skipped
    and deadlines in all per condition; ``transients``: the lateness of the guarded
    starts of the segments ("start": the recorder starting, "stop": stopping).
    """

    def __init__(
        self,
        pairs: list[tuple[np.ndarray, np.ndarray]],
        skipped: dict[str, int],
        deadlines: dict[str, int],
        transients: dict[str, np.ndarray],
    ) -> None:
        self.pairs = pairs
        self.skipped = skipped
        self.deadlines = deadlines
        self.transients = transients

    @classmethod
    def from_run(cls, late_ns: np.ndarray, segment: int, guard: int) -> Interleaved:
        """Split one run's lateness per deadline [ns] (-1: skipped) into segments of
        ``segment`` deadlines, even ones off, odd ones on; the first ``guard`` deadlines
        of each are the transients. Deadlines after the last complete pair are left out."""
        n_pairs = len(late_ns) // (2 * segment)
        pairs: list[tuple[np.ndarray, np.ndarray]] = []
        skipped = {"off": 0, "on": 0}
        deadlines = {"off": 0, "on": 0}
        trans: dict[str, list[np.ndarray]] = {"start": [], "stop": []}
        for i in range(n_pairs):
            halves = []
            for name, s in (("off", 2 * i), ("on", 2 * i + 1)):
                seg = late_ns[s * segment : (s + 1) * segment]
                kept = seg[guard:]
                skipped[name] += int((kept < 0).sum())
                deadlines[name] += len(kept)
                halves.append(kept[kept >= 0] / 1000.0)
                head = seg[:guard]
                if s > 0:  # segment 0's head is the loop's own start
                    trans["start" if name == "on" else "stop"].append(head[head >= 0] / 1000.0)
            pairs.append((halves[0], halves[1]))
        transients = {k: np.concatenate(v) if v else np.zeros(0) for k, v in trans.items()}
        return cls(pairs, skipped, deadlines, transients)

    @classmethod
    def merge(cls, runs: Sequence[Interleaved]) -> Interleaved:
        """All runs' pairs as one result."""
        return cls(
            [p for r in runs for p in r.pairs],
            {k: sum(r.skipped[k] for r in runs) for k in ("off", "on")},
            {k: sum(r.deadlines[k] for r in runs) for k in ("off", "on")},
            {k: np.concatenate([r.transients[k] for r in runs]) for k in ("start", "stop")},
        )

    def cycles(self, name: str, idx: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """The pooled lateness [us] of condition ``name`` ("off"/"on") over the pairs
        ``idx`` (all by default)."""
        j = 0 if name == "off" else 1
        sel = range(len(self.pairs)) if idx is None else idx
        return np.concatenate([self.pairs[int(i)][j] for i in sel])

    def p(self, name: str, q: float) -> float:
        return float(np.percentile(self.cycles(name), q))

    @property
    def growth(self) -> float:
        """p99 of the pooled "on" cycles minus p99 of the pooled "off" cycles [us]."""
        return self.p("on", 99) - self.p("off", 99)

    @property
    def paired(self) -> float:
        """The median over the pairs of their p99 difference [us]."""
        return statistics.median(
            float(np.percentile(on, 99) - np.percentile(off, 99)) for off, on in self.pairs
        )

    def growth_ci(self, level: float = 0.9, resamples: int = 400) -> tuple[float, float]:
        """Bootstrap interval of :attr:`growth` [us], resampling whole segment pairs
        (neighbouring cycles share the machine's bursts; pairs are far less dependent)."""
        rng = np.random.default_rng(0)
        n = len(self.pairs)
        d = []
        for _ in range(resamples):
            idx = rng.integers(0, n, n)
            d.append(
                float(
                    np.percentile(self.cycles("on", idx), 99)
                    - np.percentile(self.cycles("off", idx), 99)
                )
            )
        lo, hi = np.percentile(d, [50 * (1 - level), 50 * (1 + level)])
        return float(lo), float(hi)

    def line(self) -> str:
        parts = []
        for name in ("off", "on"):
            c = self.cycles(name)
            per10k = 1e4 * self.skipped[name] / max(1, self.deadlines[name])
            parts.append(
                f"{name} {len(c)} cycles p50 {np.percentile(c, 50):3.0f} p99 "
                f"{np.percentile(c, 99):4.0f} max {c.max():6.0f} us, skipped {per10k:4.1f}/10k"
            )
        return (
            " | ".join(parts) + f" | p99 growth {self.growth:+4.0f} us, pair median "
            f"{self.paired:+4.0f} us ({len(self.pairs)} pairs)"
        )

    def transient_line(self) -> str:
        out = []
        for k in ("start", "stop"):
            c = self.transients[k]
            if len(c):
                out.append(f"{k} p99 {np.percentile(c, 99):4.0f} max {c.max():6.0f} us")
        return "; ".join(out)


def interleaved(
    seconds: float,
    segment_s: float,
    guard_s: float,
    loop_cpu: int,
    recorder: Mapping[str, Any],
    control: bool = False,
) -> tuple[Interleaved, str]:
    """One interleaved run (see the module docstring); returns its result and a line on
    what the recorder and the RT set-up did."""
    lc = _loop_config(loop_cpu)
    segment = round(segment_s * 1000)
    guard = round(guard_s * 1000)
    if segment < 2 or not (0 <= guard < segment):
        raise ValueError(f"need 0 <= guard < segment, got {guard_s} s and {segment_s} s")
    deadlines = round(seconds * 1000)
    rec = Recorder(from_table(RecorderConfig, dict(recorder), "--recorder"))
    cyc = _Segmented(Mix(rec), deadlines)
    loop = Loop(cyc, lc, max_cycles=deadlines)
    cyc.loop = loop
    _align(rec, loop, loop_cpu, True, True)
    statuses: list[RecorderStatus] = []
    errors: list[BaseException] = []
    done = threading.Event()

    def toggle() -> None:
        try:
            _toggle(loop, rec, cyc, segment * 1_000_000, Path(d), control, loop_cpu, statuses, done)
        except BaseException as exc:  # reported below; the loop is stopped
            errors.append(exc)
            loop.request_stop()

    with tempfile.TemporaryDirectory() as d:
        toggler = threading.Thread(target=toggle, name="bench-toggle")
        toggler.start()
        try:
            r = loop.run()
        finally:
            done.set()
            toggler.join()
            rec.close()
    if errors:
        raise RuntimeError(f"the recorder toggling failed: {errors[0]!r}") from errors[0]
    failed = [s.error for s in statuses if s.state == "failed"]
    denied = [str(x) for x in r.rt_results if not x.ok]
    note = (
        f"recordings {len(statuses)}, written {sum(s.written for s in statuses)}, "
        f"dropped {sum(s.dropped for s in statuses)}"
        + (f", FAILED: {failed}" if failed else "")
        + (f" (RT refused: {denied})" if denied else "")
    )
    return Interleaved.from_run(cyc.late, segment, guard), note


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--method", choices=("interleaved", "runs"), default="interleaved")
    ap.add_argument(
        "--seconds", type=float, default=None, help="per run (default 120 interleaved, 10 runs)"
    )
    ap.add_argument("--repeat", type=int, default=None, help="default 3 interleaved, 2 runs")
    ap.add_argument("--segment", type=float, default=2.0, help="interleaved: segment [s]")
    ap.add_argument(
        "--guard", type=float, default=0.5, help="interleaved: left out per segment [s]"
    )
    ap.add_argument("--control", action="store_true", help="interleaved: never start the recorder")
    ap.add_argument("--modes", default="off,process,process-rt", help="runs: modes")
    ap.add_argument("--loop-cpu", type=int, default=1)
    ap.add_argument(
        "--recorder",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [recorder] setting for the recorder modes (TOML value), e.g. "
        'loop_gap_before_s=4.5e-4, fsync=true, compression="lz4"; repeatable',
    )
    ap.add_argument(
        "--fixed-gap",
        action="store_true",
        help="runs: align to the fixed gap only, not to the end of each cycle",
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
    if args.method == "interleaved":
        return _main_interleaved(args, recorder)
    seconds = 10.0 if args.seconds is None else args.seconds
    repeat = 2 if args.repeat is None else args.repeat
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("off", "process", "process-rt"):
            ap.error(f"unknown mode {m!r}")
    p99: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(repeat):
        for m in modes:
            line, worst = run(m, seconds, args.loop_cpu, not args.fixed_gap, recorder)
            p99[m].append(worst)
            print(line, flush=True)
    base = statistics.median(p99["off"]) if "off" in p99 else None
    for m, v in p99.items():
        med = statistics.median(v)
        growth = f", growth over off {(med - base) * 1e6:+.0f} us" if base is not None else ""
        print(f"{m:10s} median p99 of {len(v)} runs {med * 1e6:5.1f} us{growth}")
    return 0


def _main_interleaved(args: argparse.Namespace, recorder: Mapping[str, Any]) -> int:
    seconds = 120.0 if args.seconds is None else args.seconds
    repeat = 3 if args.repeat is None else args.repeat
    runs: list[Interleaved] = []
    for i in range(repeat):
        try:
            res, note = interleaved(
                seconds, args.segment, args.guard, args.loop_cpu, recorder, args.control
            )
        except ValueError as exc:
            print(f"bench_recorder_lateness: {exc}", file=sys.stderr)
            return 2
        if not res.pairs:
            print("bench_recorder_lateness: no off/on segment pair: run longer", file=sys.stderr)
            return 2
        runs.append(res)
        print(f"run {i + 1}: {res.line()}; {note}", flush=True)
        if not args.control:
            print(f"       transients (left out above): {res.transient_line()}", flush=True)
    total = Interleaved.merge(runs)
    lo, hi = total.growth_ci()
    what = "control, no recorder in either" if args.control else "recording"
    print(f"all {repeat} runs ({what}): {total.line()}")
    print(
        f"p99 growth {total.growth:+.1f} us, 90 % interval [{lo:+.1f}, {hi:+.1f}] us "
        f"(bootstrap over the {len(total.pairs)} segment pairs); runs "
        f"{', '.join(f'{r.growth:+.0f}' for r in runs)} us"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
