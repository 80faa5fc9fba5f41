"""rig eig: eigenvalues of the linear model over v_R (paper Figures 5 and 6)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from roller_rig.plant.eig import sweep
from roller_rig.plant.params import load_plant_params

NAME = "eig"
HELP = "eigenvalue sweep of the linear model over the roller speed v_R (Figures 5 and 6)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="plant TOML file (default config/plant.toml)")
    p.add_argument("--vmin", type=float, default=0.1, help="lowest v_R [m/s] (default 0.1)")
    p.add_argument("--vmax", type=float, default=50.0, help="highest v_R [m/s] (default 50)")
    p.add_argument("--step", type=float, default=0.1, help="v_R step [m/s] (default 0.1)")
    p.add_argument("--json", metavar="FILE", help="write v_R, eigenvalues and critical speeds")
    p.add_argument("--plot", metavar="FILE.png", help="write the Figure 5/6 plot")


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.errors import RigError

    params = load_plant_params(args.config)
    try:
        sw = sweep(params, args.vmin, args.vmax, args.step)
    except ValueError as exc:
        raise RigError(str(exc)) from exc
    first = sw.eig[0]
    print(f"{params.name}: {sw.v_R.size} speeds, v_R = {sw.v_R[0]:g} .. {sw.v_R[-1]:g} m/s")
    print(f"at v_R = {sw.v_R[0]:g} m/s: most negative Re = {first.real.min():.4g} 1/s, "
          f"max |Im| = {abs(first.imag).max():.4g} rad/s, "
          f"{int((abs(first.imag) > 1e-9).sum()) // 2} complex pairs, "
          f"{int((first.real > 0).sum())} unstable eigenvalues")
    for c in sw.crossings:
        kind = "becomes unstable" if c.direction > 0 else "becomes stable"
        print(f"  mode {c.mode:2d} {kind} at v_R = {c.v_crit:.3f} m/s (|Im| = {c.imag:.3f} rad/s)")
    for j in sw.unstable_from_start():
        print(f"  mode {j:2d} unstable from the lowest speed (real: {abs(first[j].imag) < 1e-9})")
    if args.json:
        data = {
            "config": params.name,
            "v_R": sw.v_R.tolist(),
            "eigenvalues_re": sw.eig.real.tolist(),
            "eigenvalues_im": sw.eig.imag.tolist(),
            "critical_speeds": [
                {"mode": c.mode, "v_crit": c.v_crit, "direction": c.direction, "imag": c.imag}
                for c in sw.crossings
            ],
            "unstable_from_start": list(sw.unstable_from_start()),
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(data))
        print(f"wrote {args.json}")
    if args.plot:
        from roller_rig.plant.plots import plot_eigenvalues

        plot_eigenvalues(sw, args.plot, title=params.name)
        print(f"wrote {args.plot}")
    return 0
