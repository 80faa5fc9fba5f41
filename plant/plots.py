"""Plots of the analyses (matplotlib, Agg backend: no display needed).

Figure numbers are those of Schwarz, Heckmann, Keck, Modelica Conference 2015.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from roller_rig.plant.eig import Sweep
from roller_rig.plant.frf import Frf

Array = NDArray[np.float64]


def plot_eigenvalues(sw: Sweep, path: str | Path, title: str = "") -> None:
    """Figure 5 (all eigenvalues, symlog real axis) and Figure 6 (detail at the imaginary
    axis) side by side, coloured by v_R."""
    k = sw.eig.shape[1]
    v = np.repeat(sw.v_R, k)
    ev = sw.eig.reshape(-1)
    fig, (a5, a6) = plt.subplots(1, 2, figsize=(13, 5.2))
    sc = a5.scatter(ev.real, ev.imag, c=v, s=4, cmap="viridis")
    a5.set_xscale("symlog", linthresh=1.0)
    a5.set_xlabel("Re(lambda) [1/s] (symlog: linear within +-1)")
    a5.set_ylabel("Im(lambda) [rad/s]")
    a5.set_title("Fig. 5: eigenvalues of the linear model")
    a5.axvline(0.0, color="k", lw=0.6)
    a5.grid(True, which="both", lw=0.3)
    near = np.abs(ev.real) < 12.0
    a6.scatter(ev.real[near], ev.imag[near], c=v[near], s=4, cmap="viridis",
               vmin=sw.v_R.min(), vmax=sw.v_R.max())
    a6.axvline(0.0, color="k", lw=0.6)
    a6.set_xlim(-2.0, 12.0)
    a6.set_xlabel("Re(lambda) [1/s]")
    a6.set_ylabel("Im(lambda) [rad/s]")
    a6.set_title("Fig. 6: detail around the imaginary axis")
    a6.grid(True, lw=0.3)
    for c in sw.crossings:
        a6.annotate(f"{c.v_crit:.2f} m/s", (0.0, c.imag), fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    cb = fig.colorbar(sc, ax=(a5, a6), shrink=0.9)
    cb.set_label("v_R [m/s]")
    if title:
        fig.suptitle(title)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_frf(estimates: dict[str, Frf], path: str | Path, title: str = "",
             reference: tuple[Array, NDArray[np.complex128]] | None = None) -> None:
    """Figure 7: Bode plot (magnitude, phase) and coherence of estimated responses."""
    fig, (am, ap, ac) = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for name, e in estimates.items():
        k = e.f > 0
        am.semilogx(e.f[k], e.magnitude_db[k], label=name)
        ap.semilogx(e.f[k], e.phase_deg[k], label=name)
        ac.semilogx(e.f[k], e.coherence[k], label=name)
    if reference is not None:
        f, H = reference
        am.semilogx(f, 20 * np.log10(np.abs(H)), "k--", lw=1, label="linear model, analytic")
        ap.semilogx(f, np.degrees(np.unwrap(np.angle(H))), "k--", lw=1,
                    label="linear model, analytic")
    am.set_ylabel("|y_f / tau_f| [dB re 1 m/(N m)]")
    ap.set_ylabel("phase [deg]")
    ac.set_ylabel("coherence")
    ac.set_xlabel("f [Hz]")
    ac.set_ylim(0, 1.05)
    am.set_title(title or "Frequency response tau_f -> y_f")
    for a in (am, ap, ac):
        a.grid(True, which="both", lw=0.3)
        a.legend(fontsize=8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
