"""Benchmark of the MCAP recorder (rig/recording/).

Measures, for a realistic 1 kHz mix (per 1 ms cycle 4 CAN frames, 5 small JSON records:
laser, references, controller internals, commands, loop timing, and the fixed-layout
/ctrl/cycle message replay reads):

1. the writer process's sustained rate [messages/s]: a burst of ``--cycles`` cycles is
   pushed into a large queue and timed until the writer has written all of it;
2. the file size per minute of recording [MB/min];
3. the cost of push() and push_frame() in the caller [ns, median of batches];
4. optionally (``--loop-seconds``), the lateness of a 1 kHz sleep-then-spin loop that
   pushes the mix, without and with the recorder running, and with the recorder at a
   lower GIL switch interval.

Every figure is a median over ``--repeat`` runs. Run:
    .venv/bin/python bench/bench_recorder.py
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

from roller_rig.rig.daemon.channels import Cycle
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig


class Mix:
    """The channels of one daemon recording and one cycle's worth of pushes."""

    def __init__(self, rec: Recorder) -> None:
        self.rec = rec
        self.rx = rec.register_frame_channel("/can/rx", bus="can0", direction="rx")
        self.tx = rec.register_frame_channel("/can/tx", bus="can0", direction="tx")
        self.laser = rec.register_channel(
            "/meas/laser",
            "rig.LaserMeasurement",
            [Field(n, unit="m") for n in ("y_f", "psi_f", "y_r", "psi_r")],
        )
        self.ref = rec.register_channel("/ref", "rig.LateralReference", ["y_ref_f", "y_ref_r"])
        self.ctrl = rec.register_channel(
            "/control/internals",
            "rig.ControllerInternals",
            [
                "e_f",
                "e_r",
                "i_f",
                "i_r",
                "d_f",
                "d_r",
                Field("sat_f", "boolean"),
                Field("sat_r", "boolean"),
            ],
        )
        self.cmd = rec.register_channel("/cmd/torque", "rig.TorqueCommand", ["tau_f", "tau_r"])
        self.timing = rec.register_channel(
            "/loop/timing",
            "rig.LoopTiming",
            ["lateness", "exec_time", Field("overruns", "integer")],
        )
        self.cyc = Cycle.register(rec)
        self.rng = random.Random(1)

    def cycle(self, k: int, t_ns: int) -> None:
        """Push one 1 ms cycle: 2 frames in, 2 frames out, 6 records."""
        rec, g = self.rec, self.rng.gauss
        c = k & 0x0F
        laser = bytes([c, k & 0xFF, *self.rng.randbytes(6)])
        rec.push_frame(self.rx, t_ns, 0x100, False, False, False, 8, laser)
        rec.push_frame(self.rx, t_ns + 20_000, 0x101, False, False, False, 8, laser[::-1])
        y_f, psi_f, y_r, psi_r = g(0, 1e-3), g(0, 1e-3), g(0, 1e-3), g(0, 1e-3)
        rec.push(self.laser, t_ns, (y_f, psi_f, y_r, psi_r))
        rec.push(self.ref, t_ns, (0.002, 0.002))
        rec.push(
            self.ctrl,
            t_ns,
            (
                y_f - 0.002,
                y_r - 0.002,
                g(0, 1e-4),
                g(0, 1e-4),
                g(0, 1.0),
                g(0, 1.0),
                False,
                k % 100 == 0,
            ),
        )
        tau = (g(0, 2.0), g(0, 2.0))
        rec.push(self.cmd, t_ns, tau)
        rec.push(
            self.cyc,
            t_ns,
            (
                y_f,
                psi_f,
                y_r,
                psi_r,
                0.002,
                0.002,
                *tau,
                10.0,
                0.0,
                0.0,
                0.0,
                0.0,
                t_ns,
                True,
                True,
                True,
            ),
        )
        cmd = bytes([c, *self.rng.randbytes(7)])
        rec.push_frame(self.tx, t_ns + 60_000, 0x200, False, False, False, 8, cmd)
        rec.push_frame(self.tx, t_ns + 61_000, 0x201, False, False, False, 8, cmd[::-1])
        rec.push(self.timing, t_ns, (abs(g(0, 2e-5)), 4e-5 + abs(g(0, 5e-6)), 0))


MESSAGES_PER_CYCLE = 10


def writer_rate(cycles: int, directory: Path, compression: str) -> tuple[float, float]:
    """One burst: returns (messages per second written, file bytes per second of log)."""
    rec = Recorder(
        RecorderConfig(queue_capacity=cycles * MESSAGES_PER_CYCLE + 16, compression=compression)
    )
    mix = Mix(rec)
    path = directory / f"rate-{compression}.mcap"
    rec.start(path)
    total = cycles * MESSAGES_PER_CYCLE
    t_start = time.perf_counter()
    for k in range(cycles):
        mix.cycle(k, 1_700_000_000_000_000_000 + k * 1_000_000)
    while rec.status().written < total:
        time.sleep(0.0005)
    elapsed = time.perf_counter() - t_start
    status = rec.stop()
    if status.dropped or status.invalid or status.state != "stopped":
        raise SystemExit(f"benchmark run not clean: {status}")
    size = path.stat().st_size
    path.unlink()
    return total / elapsed, size / (cycles * 1e-3)


def push_cost(directory: Path, batches: int = 200, batch: int = 1000) -> tuple[float, float]:
    """Median cost of one push() and one push_frame() in the caller [ns]."""
    rec = Recorder(RecorderConfig(queue_capacity=10_000_000))
    cid = rec.register_channel("/x", "t.X", ["a", "b", "c", "d"])
    fid = rec.register_frame_channel("/can/rx")
    rec.start(directory / "push.mcap")
    values = (1.0, 2.0, 3.0, 4.0)
    data = bytes(8)
    per_push, per_frame = [], []
    push, push_frame = rec.push, rec.push_frame
    clock = time.perf_counter_ns
    for _ in range(batches):
        t0 = clock()
        for _ in range(batch):
            push(cid, 0, values)
        t1 = clock()
        for _ in range(batch):
            push_frame(fid, 0, 0x100, False, False, False, 8, data)
        t2 = clock()
        per_push.append((t1 - t0) / batch)
        per_frame.append((t2 - t1) / batch)
    status = rec.stop()
    if status.dropped:
        raise SystemExit(f"push benchmark dropped messages: {status}")
    return statistics.median(per_push), statistics.median(per_frame)


def loop_lateness(seconds: float, rec: Recorder | None, mix: Mix | None) -> tuple[float, ...]:
    """A 1 kHz loop (sleep to 150 us before the deadline, then spin); lateness [us]."""
    period = 1_000_000
    clock = time.monotonic_ns
    late: list[int] = []
    next_t = clock() + period
    for k in range(int(seconds * 1000)):
        while True:
            remaining = next_t - clock()
            if remaining <= 0:
                break
            if remaining > 150_000:
                time.sleep((remaining - 150_000) * 1e-9)
        now = clock()
        late.append(now - next_t)
        if mix is not None:
            mix.cycle(k, now)
        next_t += period
        if now > next_t:  # skip whole missed periods
            next_t += ((now - next_t) // period + 1) * period
    late.sort()
    n = len(late)
    return (late[n // 2] / 1e3, late[min(n - 1, math.ceil(0.99 * n) - 1)] / 1e3, late[-1] / 1e3)


def say(text: str) -> None:
    """Report a line (stdout; the project's T20 rule keeps print() to rig/cli)."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000, help="1 ms cycles per burst")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument(
        "--loop-seconds",
        type=float,
        default=3.0,
        help="duration of each 1 kHz lateness run (0 skips them)",
    )
    ap.add_argument("--loop-repeat", type=int, default=3, help="alternating lateness runs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        say(f"mix: {MESSAGES_PER_CYCLE} messages per 1 ms cycle (4 CAN frames, 6 records)")
        for compression in ("zstd", "lz4"):
            runs = [writer_rate(args.cycles, d, compression) for _ in range(args.repeat)]
            rate = statistics.median(r[0] for r in runs)
            size = statistics.median(r[1] for r in runs)
            need = MESSAGES_PER_CYCLE * 1000
            say(
                f"[{compression}] writer sustained rate: {rate:,.0f} messages/s "
                f"({rate / need:.1f} x the {need} messages/s the 1 kHz mix needs)"
            )
            say(
                f"[{compression}] file size: {size * 60 / 1e6:.1f} MB per minute "
                f"({size / 1e3:.0f} kB/s)"
            )
        p, f = push_cost(d)
        say(f"push() in the caller: median {p:.0f} ns; push_frame(): median {f:.0f} ns")
        if args.loop_seconds > 0:
            old = sys.getswitchinterval()
            cases = (
                ("no recorder (the loop only builds the mix)", None),
                ("recorder, default switch interval", old),
                ("recorder, sys.setswitchinterval(1e-4)", 1e-4),
            )
            results: dict[str, list[tuple[float, ...]]] = {label: [] for label, _ in cases}
            for _ in range(args.loop_repeat):
                for label, interval in cases:
                    rec = Recorder()
                    mix = Mix(rec)
                    if interval is not None:
                        sys.setswitchinterval(interval)
                        rec.start(d / "loop.mcap")
                    results[label].append(loop_lateness(args.loop_seconds, rec, mix))
                    rec.stop()
                    sys.setswitchinterval(old)
            say(
                f"1 kHz loop lateness [us], median of {args.loop_repeat} runs of "
                f"{args.loop_seconds:g} s:   p50    p99     max"
            )
            for label, runs_ in results.items():
                p50, p99, pmax = (statistics.median(r[i] for r in runs_) for i in range(3))
                say(f"  {label:<44} {p50:6.0f} {p99:6.0f} {pmax:7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
