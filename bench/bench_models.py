"""Benchmarks of the plant models against their speed targets (medians over repeats).

    .venv/bin/python bench/bench_models.py [--repeat 7]

- one nonlinear rhs evaluation [us] (target <= 20 us);
- the 500-speed eigenvalue sweep, v_R = 0.1..50 m/s step 0.1 [ms] (target <= 50 ms);
- closed-loop nonlinear simulation at 1 kHz, 2 mm step, 2 s at 2 and 6 m/s,
  in simulated seconds per wall-clock second (target >= 20).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import timeit

from roller_rig.control.cascade import load_controller_params
from roller_rig.control.closedloop import simulate_step
from roller_rig.plant.eig import sweep
from roller_rig.plant.nonlinear import make_rhs
from roller_rig.plant.params import load_plant_params


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    p = load_plant_params()
    c = load_controller_params()
    rhs = make_rhs(p, 2.0)
    x = [1e-3, 0.5e-3, 1e-3, -1e-3, 0.01, 0.0, 0.01, 0.0, 0.1, 0.0, 0.0, 0.2]
    u = (1.0, 2.0)
    n = 20000
    rhs_us = [t / n * 1e6 for t in timeit.repeat(lambda: rhs(0.0, x, u), number=n,
                                                 repeat=args.repeat)]
    sweep_ms = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        sweep(p, 0.1, 50.0, 0.1)
        sweep_ms.append((time.perf_counter() - t0) * 1e3)
    sim = {}
    for v in (2.0, 6.0):
        rates = []
        for _ in range(max(3, args.repeat // 2)):
            t0 = time.perf_counter()
            simulate_step("nonlinear", p, c, v, duration=2.0)
            rates.append(2.0 / (time.perf_counter() - t0))
        sim[v] = statistics.median(rates)
    out = {
        "rhs_us_median": statistics.median(rhs_us),
        "sweep_500_ms_median": statistics.median(sweep_ms),
        "closed_loop_nonlinear_sim_s_per_wall_s": {str(k): v for k, v in sim.items()},
    }
    sys.stdout.write(json.dumps(out, indent=2) + "\n")
    sys.stdout.write(
        f"rhs: {out['rhs_us_median']:.2f} us (target <= 20)\n"
        f"sweep 500 speeds: {out['sweep_500_ms_median']:.1f} ms (target <= 50)\n"
        + "".join(f"closed loop nonlinear at {k:g} m/s: {v:.1f} sim-s/s (target >= 20)\n"
                  for k, v in sim.items())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
