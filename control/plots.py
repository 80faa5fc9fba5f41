"""Plots of the closed-loop simulation (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from roller_rig.control.closedloop import SimResult


def plot_step(results: list[SimResult], path: str | Path, tau_max: float) -> None:
    """Figures 8/9: desired and actual lateral displacement, and the torques, per model."""
    fig, (ay, at) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    r0 = results[0]
    ay.plot(r0.t, r0.y_ref * 1e3, "k--", lw=1.2, label="y_ref")
    styles = {"linear": "-", "nonlinear": ":"}
    for r in results:
        ls = styles.get(r.model, "-")
        ay.plot(r.t, r.y_f * 1e3, ls, label=f"y_f {r.model}")
        ay.plot(r.t, r.y_r * 1e3, ls, label=f"y_r {r.model}")
        at.plot(r.t, r.tau_f, ls, label=f"tau_f {r.model}")
        at.plot(r.t, r.tau_r, ls, label=f"tau_r {r.model}")
    for s in (1, -1):
        at.axhline(s * tau_max, color="grey", lw=0.8, ls="--")
    ay.set_ylabel("lateral displacement [mm]")
    at.set_ylabel("control torque [N m]")
    at.set_xlabel("t [s]")
    ay.set_title(f"Closed-loop step at v_R = {r0.v_R:g} m/s")
    for a in (ay, at):
        a.grid(True, lw=0.3)
        a.legend(fontsize=8, ncol=2)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
