"""Benchmark: one track-guidance controller step for both bridges (control.cascade.step).

Target: far below the 30 us budget of one control step (BENCHMARKS.md); the controller
alone should take well under 10 us. Reports the median (and p90) over repeated batches, per step.

    .venv/bin/python bench/bench_controller.py [--batches 50] [--per-batch 2000]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time

from roller_rig.control.cascade import RESET_STATE, load_controller_params, step
from roller_rig.rig.signals import LaserMeasurement, LateralReference


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--per-batch", type=int, default=2000)
    args = ap.parse_args(argv)
    p = load_controller_params()
    # A measurement sequence that keeps the controller in its normal, partly saturated,
    # regime: a 2 mm step on a bridge that is still near the centre.
    meas = [
        LaserMeasurement(1e-4 * (k % 7), 1e-5 * (k % 5), -1e-4 * (k % 3), 2e-5)
        for k in range(args.per_batch)
    ]
    ref = LateralReference(0.002, 0.002)
    s = RESET_STATE
    s, _ = step(p, s, meas[0], ref, p.tau_max, True)
    per_step: list[float] = []
    gc.collect()
    gc.disable()
    try:
        for _ in range(args.batches):
            t0 = time.perf_counter_ns()
            for m in meas:
                s, _ = step(p, s, m, ref, p.tau_max, True)
            per_step.append((time.perf_counter_ns() - t0) / args.per_batch / 1000.0)
    finally:
        gc.enable()
    per_step.sort()
    med = statistics.median(per_step)
    p90 = per_step[int(0.9 * (len(per_step) - 1))]
    sys.stdout.write(
        f"controller step, both bridges: median {med:.2f} us, p90 {p90:.2f} us "
        f"({args.batches} batches x {args.per_batch} steps, "
        f"Python {sys.version.split()[0]})\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
