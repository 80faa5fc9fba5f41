"""Eigenvalue analysis of the linear model over the roller speed v_R (Figures 5 and 6 of
Schwarz, Heckmann, Keck, Modelica Conference 2015).

:func:`sweep` computes all 12 eigenvalues at every speed in one batched LAPACK call,
then orders them into continuous branches (each branch one mode followed over v_R,
matched between neighbouring speeds by minimum total distance), so that per mode the
critical speed where its real part crosses zero can be read off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from roller_rig.plant.linear import state_matrices
from roller_rig.plant.params import PlantParams

Array = NDArray[np.float64]
CArray = NDArray[np.complex128]


@dataclass(frozen=True)
class Crossing:
    """A mode's real part changing sign between two grid speeds.

    mode: branch index; v_crit [m/s]: linear interpolation of the zero crossing;
    direction: +1 stable -> unstable, -1 unstable -> stable; imag [rad/s]: |Im| there.
    """

    mode: int
    v_crit: float
    direction: int
    imag: float


@dataclass(frozen=True)
class Sweep:
    """Eigenvalues over v_R: v_R (n,) [m/s], eig (n, 12) [1/s] ordered into branches."""

    v_R: Array
    eig: CArray
    crossings: tuple[Crossing, ...]

    def unstable_from_start(self) -> tuple[int, ...]:
        """Modes unstable already at the lowest speed (no crossing inside the grid)."""
        return tuple(int(i) for i in np.nonzero(self.eig[0].real > 0.0)[0])


def track_branches(eig: CArray) -> CArray:
    """Reorder each row of eig (n, k) so that column j follows one mode continuously."""
    out = np.empty_like(eig)
    out[0] = eig[0][np.lexsort((eig[0].imag, eig[0].real))]
    for i in range(1, eig.shape[0]):
        prev, cur = out[i - 1], eig[i]
        scale = np.abs(prev)[:, None] + np.abs(cur)[None, :] + 1e-12
        cost = np.abs(prev[:, None] - cur[None, :]) / scale
        _, col = linear_sum_assignment(cost)
        out[i] = cur[col]
    return out


def sweep(
    p: PlantParams, vmin: float = 0.1, vmax: float = 50.0, step: float = 0.1
) -> Sweep:
    """All eigenvalues of eq. (13) for v_R = vmin, vmin + step, ..., vmax [m/s].

    Needs 0 < vmin <= vmax and step > 0 (ValueError otherwise); eigenvalues in [1/s].
    """
    if not 0.0 < vmin <= vmax:
        raise ValueError(f"need 0 < vmin <= vmax, got vmin={vmin}, vmax={vmax}")
    if not step > 0.0:
        raise ValueError(f"need step > 0, got {step}")
    n = int(np.floor((vmax - vmin) / step + 1e-9)) + 1
    v: Array = vmin + step * np.arange(n, dtype=np.float64)
    ev = np.linalg.eigvals(state_matrices(p, v))
    ev = track_branches(ev.astype(np.complex128))
    crossings: list[Crossing] = []
    re = ev.real
    for j in range(ev.shape[1]):
        s = np.sign(re[:, j])
        idx = np.nonzero(s[1:] * s[:-1] < 0)[0]
        for i in idx:
            r0, r1 = re[i, j], re[i + 1, j]
            w = r0 / (r0 - r1)
            crossings.append(
                Crossing(
                    mode=j,
                    v_crit=float(v[i] + w * (v[i + 1] - v[i])),
                    direction=1 if r1 > 0 else -1,
                    imag=float(abs(ev[i, j].imag + w * (ev[i + 1, j].imag - ev[i, j].imag))),
                )
            )
    crossings.sort(key=lambda c: c.v_crit)
    return Sweep(v_R=v, eig=ev, crossings=tuple(crossings))
