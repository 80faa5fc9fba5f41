"""`rig design`: check the controller gains on the linear model (stability, margins, steps)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

NAME = "design"
HELP = "check the track-guidance gains on the linear model: stability over v_R, margins, 2 mm steps"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="controller TOML file (default config/control.toml)")
    parser.add_argument("--plant-config", type=Path, default=None,
                        help="plant TOML file (default config/plant.toml)")
    parser.add_argument("--vmin", type=float, default=0.5, help="lowest v_R [m/s] (0.5)")
    parser.add_argument("--vmax", type=float, default=10.0, help="highest v_R [m/s] (10)")
    parser.add_argument("--step", type=float, default=0.1, help="v_R grid step [m/s] (0.1)")
    parser.add_argument("--delay", type=int, choices=(0, 1), default=0,
                        help="samples of actuation delay in the loop model (0)")
    parser.add_argument("--json", type=Path, default=None, help="write the summary as JSON")
    parser.add_argument("--plot", type=Path, default=None,
                        help="write a PNG: spectral radius over v_R and the 2 mm steps")
    parser.add_argument("--table", action="store_true",
                        help="print the dominant closed-loop eigenvalue per v_R")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from roller_rig.control.cascade import load_controller_params
    from roller_rig.control.design import design_report, linear_plant
    from roller_rig.rig.errors import ConfigError

    if not (0.0 < args.vmin <= args.vmax) or args.step <= 0.0:
        raise ConfigError("need 0 < --vmin <= --vmax and --step > 0")
    p = load_controller_params(args.config)
    ss = linear_plant(None if args.plant_config is None else str(args.plant_config))
    count = int(np.floor((args.vmax - args.vmin) / args.step + 1e-9)) + 1
    grid = [round(args.vmin + k * args.step, 10) for k in range(count)]
    rep = design_report(ss, p, grid, delay=args.delay)
    sw = rep.sweep
    worst = int(np.argmax(sw.radius))
    print(f"controller: Kp_y={p.Kp_y} Ki_y={p.Ki_y} Kp_psi={p.Kp_psi} Kd_psi={p.Kd_psi} "
          f"T_f={p.T_f} psi_ref_max={p.psi_ref_max} tau_max={p.tau_max} f_s={p.f_s}")
    print(f"closed loop over v_R = {grid[0]:g}..{grid[-1]:g} m/s ({len(grid)} speeds, "
          f"delay {args.delay} sample(s)): {'STABLE' if sw.stable else 'UNSTABLE'}; "
          f"largest |z| = {sw.radius[worst]:.6f} at v_R = {grid[worst]:g} m/s "
          f"(ln|z|/Ts = {sw.s_equiv[worst].real:.3f} 1/s)")
    if args.table:
        print("   v_R [m/s]   max|z|      dominant s = ln(z)/Ts [1/s]")
        for v, r, s in zip(sw.v_R, sw.radius, sw.s_equiv, strict=True):
            print(f"   {v:8.2f}   {r:.6f}   {s.real:9.3f} {s.imag:+9.3f}j")
    for v, pair in rep.margins.items():
        for name, m in zip(("tau_f", "tau_r"), pair, strict=True):
            print(f"margins at v_R = {v:g} m/s, loop broken at {name}: "
                  f"GM up {m.gm_upper_db:.2f} dB, GM down {m.gm_lower_db:.2f} dB, "
                  f"PM {m.pm_deg:.1f} deg at {m.w_gc:.1f} rad/s")
    for v, r in rep.steps.items():
        sat = "yes" if r.saturated else "no"
        print(f"2 mm step at v_R = {v:g} m/s: torque saturated: {sat}; "
              f"settles within 5% after {r.settling_time:.3f} s; "
              f"overshoot {100 * r.overshoot:.1f}%")
    if args.json is not None:
        args.json.write_text(json.dumps(rep.as_dict(), indent=1))
        print(f"wrote {args.json}")
    if args.plot is not None:
        _plot(rep, args.plot)
        print(f"wrote {args.plot}")
    return 0 if sw.stable else 1


def _plot(rep: object, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from roller_rig.control.design import DesignReport

    assert isinstance(rep, DesignReport)
    sw = rep.sweep
    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    a = ax[0, 0]
    a.plot(sw.v_R, sw.radius, "k-")
    a.axhline(1.0, color="r", lw=0.8)
    a.set_xlabel("v_R [m/s]")
    a.set_ylabel("largest |z| of the discrete closed loop")
    a.set_title("stability over v_R (|z| < 1: stable)")
    a.grid(True)
    a = ax[0, 1]
    ts = 1.0 / rep.steps[next(iter(rep.steps))].t[1]
    s = np.log(sw.eigenvalues.astype(complex)) * ts
    vv = np.repeat(sw.v_R[:, None], s.shape[1], axis=1)
    keep = np.abs(s.real) < 150.0
    sc = a.scatter(s.real[keep], s.imag[keep], c=vv[keep], s=6, cmap="viridis")
    fig.colorbar(sc, ax=a, label="v_R [m/s]")
    a.axvline(0.0, color="r", lw=0.8)
    a.set_xlabel("Re ln(z)/Ts [1/s]")
    a.set_ylabel("Im ln(z)/Ts [rad/s]")
    a.set_title("closed-loop eigenvalues near the imaginary axis")
    a.grid(True)
    for v, r in rep.steps.items():
        ax[1, 0].plot(r.t, 1e3 * r.y_f, label=f"y_f, v_R={v:g} m/s")
        ax[1, 1].plot(r.t, r.tau_f, label=f"tau_f, v_R={v:g} m/s")
    first = next(iter(rep.steps.values()))
    ax[1, 0].plot(first.t, 1e3 * first.y_ref, "k--", label="y_ref")
    ax[1, 0].set_xlabel("t [s]")
    ax[1, 0].set_ylabel("y [mm]")
    ax[1, 0].set_title("2 mm step, linear plant (ZOH), saturating controller")
    ax[1, 0].legend()
    ax[1, 0].grid(True)
    ax[1, 1].set_xlabel("t [s]")
    ax[1, 1].set_ylabel("tau [N m]")
    ax[1, 1].set_title("control torque")
    ax[1, 1].legend()
    ax[1, 1].grid(True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
