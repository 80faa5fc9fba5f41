"""rig frf: frequency response tau_f -> y_f from a chirp (paper Figure 7)."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

from roller_rig.rig.errors import RigError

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
    p.add_argument("--log", type=Path, metavar="LOG.mcap",
                   help="estimate from a daemon's recording instead of a simulation: the "
                        "logged torque command tau_f -> the measured y_f")
    p.add_argument("--excitation", metavar="TOPIC.FIELD",
                   help="with --log: the logged excitation r; default the daemon's "
                        "excitation channel if the log has it, else H1 = S_uy/S_uu")


def run(args: argparse.Namespace) -> int:
    if args.log is not None:
        return _from_log(args)
    from roller_rig.control.cascade import load_controller_params
    from roller_rig.control.closedloop import simulate
    from roller_rig.plant.frf import Frf, chirp, estimate_frf, model_frf
    from roller_rig.plant.linear import state_space
    from roller_rig.plant.params import load_plant_params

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
        k1 = int(np.argmin(np.abs(e.f - 1.0)))
        print(f"{m:>9}: v_R = {args.v_roller:g} m/s, {e.f.size} bins in "
              f"{args.f0:g}..{args.f1:g} Hz, median coherence {np.median(e.coherence):.3f}, "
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
        from roller_rig.plant.plots import plot_frf

        plot_frf(estimates, args.plot, f"tau_f -> y_f at v_R = {args.v_roller:g} m/s "
                 "(chirp in closed loop)", reference=ref)
        print(f"wrote {args.plot}")
    return 0


def _from_log(args: argparse.Namespace) -> int:
    """``rig frf --log``: tau_f -> y_f from a recording (docs/logging.md, Replay)."""
    from roller_rig.plant.frf import Frf, estimate_frf
    from roller_rig.rig.daemon.channels import Excitation, Laser, Torque
    from roller_rig.rig.errors import LogFormatError
    from roller_rig.rig.recording import reader as logread
    from roller_rig.rig.tools.replay import log_config, params_from_log_config

    path = args.log
    u_name, y_name = Torque.tau_f.name, Laser.y_f.name
    # the excitation used when present: an added chirp torque
    exc_topic, exc_field = Excitation.topic, Excitation.tau_f.name
    if args.excitation:
        exc_topic, _, exc_field = args.excitation.rpartition(".")
    wanted = [(Torque.topic, u_name), (Laser.topic, y_name), (exc_topic, exc_field)]
    asked: dict[str, dict[str, str]] = {}
    for topic, field in wanted:
        asked.setdefault(topic, {})[field] = "float"
    scan = logread.scan_log(path, columns=asked)  # one pass: the three columns, the config
    topics = {c.topic: c for c in scan.info.channels}
    if args.excitation and exc_topic not in topics:
        raise LogFormatError(f"{path}: --excitation {args.excitation!r}: no channel "
                             f"{exc_topic!r} in the log")
    use_r = exc_topic in topics
    used = wanted if use_r else wanted[:2]
    for topic, field in used:
        if topic not in topics:
            raise LogFormatError(f"{path}: no topic {topic!r}; topics are "
                                 f"{', '.join(sorted(topics)) or 'none'}")
        if field not in topics[topic].fields:
            raise LogFormatError(f"{path}: channel {topic} has no field {field}")
    t = functools.reduce(np.intersect1d, [scan.columns[topic].t_ns for topic, _ in used])

    def at(topic: str, field: str) -> npt.NDArray[np.float64]:
        c = scan.columns[topic]
        return c.values[field][np.searchsorted(c.t_ns, t)]

    u_all, y_all = at(Torque.topic, u_name), at(Laser.topic, y_name)
    r_all = at(exc_topic, exc_field) if use_r else None
    ok = np.isfinite(u_all) & np.isfinite(y_all)
    if r_all is not None:
        ok &= np.isfinite(r_all)
    # the longest stretch of finite samples (lasers missing at the start give NaN)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], ok.astype(np.int8), [0]))))
    starts, ends = edges[::2], edges[1::2]  # each stretch of True: [start, end)
    k = int(np.argmax(ends - starts)) if starts.size else 0
    a, b = (int(starts[k]), int(ends[k])) if starts.size else (0, 0)
    if b - a < 64:
        raise LogFormatError(f"{path}: fewer than 64 consecutive cycles with a finite "
                             f"{u_name} and {y_name} ({b - a}); nothing to estimate")
    fs = params_from_log_config(log_config(path, scan), str(path)).f_s
    u = u_all[a:b]
    y = y_all[a:b]
    if float(np.std(u)) == 0.0:
        raise LogFormatError(f"{path}: {u_name} is constant over the recording; the log has "
                             "no excitation (record a chirp or a step)")
    full = estimate_frf(u, y, fs, r=None if r_all is None else r_all[a:b])
    keep = full.f > 0.0
    e = Frf(f=full.f[keep], H=full.H[keep], coherence=full.coherence[keep])
    method = f"S_ry/S_ru with r = {exc_topic}.{exc_field}" if use_r else "H1 = S_uy/S_uu"
    k1 = int(np.argmin(np.abs(e.f - 1.0)))
    print(f"{path}: {b - a} samples at {fs:g} Hz ({(b - a) / fs:.3f} s), {method}; "
          f"{e.f.size} bins {e.f[0]:.3g}..{e.f[-1]:.4g} Hz, median coherence "
          f"{np.median(e.coherence):.3f}, |H({e.f[k1]:.3g} Hz)| = {abs(e.H[k1]) * 1e3:.4g} "
          "mm/(N m)")
    if args.json:
        data = {"log": {"f": e.f.tolist(), "magnitude_db": e.magnitude_db.tolist(),
                        "phase_deg": e.phase_deg.tolist(), "coherence": e.coherence.tolist(),
                        "method": method, "samples": int(b - a), "fs": fs}}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(data))
        print(f"wrote {args.json}")
    if args.plot:
        from roller_rig.plant.plots import plot_frf

        plot_frf({"log": e}, args.plot, f"tau_f -> y_f from {Path(path).name} ({method})")
        print(f"wrote {args.plot}")
    return 0
