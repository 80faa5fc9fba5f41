"""Plots of the analyses (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from plant.eig import Sweep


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
