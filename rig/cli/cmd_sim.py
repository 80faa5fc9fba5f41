"""rig sim step: closed-loop step of the lateral reference (paper Figures 8 and 9)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from roller_rig.rig.errors import RigError

NAME = "sim"
HELP = "closed-loop simulation: `rig sim step` (Figures 8 and 9)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="scenario", metavar="SCENARIO", required=True)
    s = sub.add_parser("step", help="step of the desired lateral position on both bridges")
    s.add_argument("--model", action="append", choices=("linear", "nonlinear"),
                   help="plant model; give several times to compare (default nonlinear)")
    s.add_argument("--v-roller", type=float, required=True, help="roller speed v_R [m/s]")
    s.add_argument("--step-y", type=float, default=0.002, help="step size [m] (default 0.002)")
    s.add_argument("--t-step", type=float, default=0.1, help="time of the step [s] (default 0.1)")
    s.add_argument("--duration", type=float, default=1.0, help="simulated time [s] (default 1)")
    s.add_argument("--n-sub", type=int, default=1,
                   help="integrator sub-steps per control period (nonlinear; default 1)")
    s.add_argument("--plant-config", help="plant TOML (default config/plant.toml)")
    s.add_argument("--control-config", help="controller TOML (default config/control.toml)")
    s.add_argument("--json", metavar="FILE", help="write the time series as JSON")
    s.add_argument("--plot", metavar="FILE.png", help="write the plot")


def run(args: argparse.Namespace) -> int:
    from roller_rig.control.cascade import load_controller_params
    from roller_rig.control.closedloop import nrms_difference, settling_time, simulate_step
    from roller_rig.plant.params import load_plant_params

    models = args.model or ["nonlinear"]
    if not args.v_roller > 0.0:
        raise RigError(f"--v-roller must be > 0 m/s, got {args.v_roller}")
    if not args.duration > args.t_step >= 0.0:
        raise RigError("need 0 <= --t-step < --duration")
    p = load_plant_params(args.plant_config)
    c = load_controller_params(args.control_config)
    results = {}
    for m in dict.fromkeys(models):
        try:
            r = simulate_step(m, p, c, args.v_roller, step_y=args.step_y, t_step=args.t_step,
                              duration=args.duration, n_sub=args.n_sub)
        except FloatingPointError as exc:
            raise RigError(str(exc)) from exc
        results[m] = r
        ts = settling_time(r, args.step_y, args.t_step)
        print(f"{m:>9}: v_R = {args.v_roller:g} m/s, step {args.step_y * 1e3:g} mm at "
              f"{args.t_step:g} s: settles within 5% after {ts:.3f} s; "
              f"max y_f = {r.y_f.max() * 1e3:.3f} mm; torque at its limit "
              f"{c.tau_max:g} N m in {int(r.saturated.sum())} samples")
    if "linear" in results and "nonlinear" in results:
        lin, non = results["linear"], results["nonlinear"]
        for k in ("y_f", "y_r", "tau_f", "tau_r"):
            print(f"  nonlinear vs linear, normalised RMS difference of {k}: "
                  f"{nrms_difference(getattr(non, k), getattr(lin, k)):.4f}")
    if args.json:
        data: dict[str, object]
        if len(results) == 1:
            data = next(iter(results.values())).as_json()
        else:
            first = next(iter(results.values()))
            data = {"t": first.t.tolist(), "y_ref": first.y_ref.tolist(),
                    "models": {m: r.as_json() for m, r in results.items()}}
            # the arrays of the first model also at the top level, as for one model
            data.update({k: v for k, v in first.as_json().items() if k not in data})
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(data))
        print(f"wrote {args.json}")
    if args.plot:
        from roller_rig.control.plots import plot_step

        plot_step(list(results.values()), args.plot, c.tau_max)
        print(f"wrote {args.plot}")
    return 0
