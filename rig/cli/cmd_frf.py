"""rig frf: frequency response tau_f -> y_f from a chirp (paper Figure 7)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rig.errors import RigError

NAME = "frf"
HELP = "frequency response tau_f -> y_f estimated from a chirp in closed loop (Figure 7)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", action="append", choices=("linear", "nonlinear"),
                   help="plant model; give several times to compare (default nonlinear)")
    p.add_argument("--v-roller", type=float, default=2.0, help="roller speed v_R [m/s] (default 2)")
    p.add_argument("--amplitude", type=float, default=0.5,
                   help="chirp torque added to tau_f [N m] (default 0.5)")
    p.add_argument("--f0", type=float, default=0.1, help="chirp start frequency [Hz]")
    p.add_argument("--f1", type=float, default=20.0, help="chirp end frequency [Hz]")
    p.add_argument("--duration", type=float, default=40.0, help="chirp length [s] (default 40)")
    p.add_argument("--plant-config", help="plant TOML (default config/plant.toml)")
    p.add_argument("--control-config", help="controller TOML (default config/control.toml)")
    p.add_argument("--json", metavar="FILE", help="write f, magnitude, phase, coherence")
    p.add_argument("--plot", metavar="FILE.png", help="write the Bode plot")


def run(args: argparse.Namespace) -> int:
    from control.cascade import load_controller_params
    from plant.closedloop import simulate
    from plant.frf import Frf, chirp, estimate_frf, model_frf
    from plant.linear import state_space
    from plant.params import load_plant_params

    if not args.v_roller > 0.0:
        raise RigError(f"--v-roller must be > 0 m/s, got {args.v_roller}")
    if not 0.0 < args.f0 < args.f1:
        raise RigError("need 0 < --f0 < --f1")
    p = load_plant_params(args.plant_config)
    c = load_controller_params(args.control_config)
    if args.f1 >= 0.5 * c.f_s:
        raise RigError(f"--f1 must be below the Nyquist frequency {0.5 * c.f_s:g} Hz")
    n = round(args.duration / c.Ts) + 1
    t = np.arange(n, dtype=np.float64) * c.Ts
    r = chirp(t, args.f0, args.f1, args.amplitude)
    estimates = {}
    for m in dict.fromkeys(args.model or ["nonlinear"]):
        try:
            res = simulate(m, p, c, args.v_roller, lambda _t: 0.0, args.duration,
                           tau_extra=lambda tk: (float(r[round(tk / c.Ts)]), 0.0))
        except FloatingPointError as exc:
            raise RigError(str(exc)) from exc
        full = estimate_frf(res.tau_f, res.y_f, c.f_s, r=r)
        # only the chirp's band carries information
        band = (full.f >= args.f0) & (full.f <= args.f1)
        e = Frf(f=full.f[band], H=full.H[band], coherence=full.coherence[band])
        estimates[m] = e
        band = np.ones(e.f.size, dtype=bool)
        k1 = int(np.argmin(np.abs(e.f - 1.0)))
        print(f"{m:>9}: v_R = {args.v_roller:g} m/s, {band.sum()} bins in "
              f"{args.f0:g}..{args.f1:g} Hz, median coherence {np.median(e.coherence[band]):.3f}, "
              f"|H(1 Hz)| = {abs(e.H[k1]) * 1e3:.4g} mm/(N m)")
    first = next(iter(estimates.values()))
    A, B = state_space(p, args.v_roller)
    ref_f = first.f
    ref = (ref_f, model_frf(A, B, 0, 0, ref_f))
    if args.json:
        data = {m: {"f": e.f.tolist(), "magnitude_db": e.magnitude_db.tolist(),
                    "phase_deg": e.phase_deg.tolist(), "coherence": e.coherence.tolist()}
                for m, e in estimates.items()}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(data))
        print(f"wrote {args.json}")
    if args.plot:
        from plant.plots import plot_frf

        plot_frf(estimates, args.plot, f"tau_f -> y_f at v_R = {args.v_roller:g} m/s "
                 "(chirp in closed loop)", reference=ref)
        print(f"wrote {args.plot}")
    return 0
