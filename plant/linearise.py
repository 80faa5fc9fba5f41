"""Numerical linearisation of a right-hand side rhs(t, x, u) about (x0, u0)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from roller_rig.plant.nonlinear import FloatVec, Rhs

Array = NDArray[np.float64]


def linearise(
    rhs: Rhs, x0: FloatVec, u0: FloatVec, *, t: float = 0.0,
    rel_step: float = 1e-6, abs_step: float = 1e-6,
) -> tuple[Array, Array]:
    """(A, B) = (d rhs/dx, d rhs/du) at (x0, u0) by central differences.

    The step for coordinate j is max(abs_step, rel_step |x0_j|) in that coordinate's unit.
    """
    x = np.asarray(x0, dtype=float)
    u = np.asarray(u0, dtype=float)
    n, nu = x.size, u.size
    A = np.empty((n, n))
    B = np.empty((n, nu))
    for j in range(n):
        h = max(abs_step, rel_step * abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        A[:, j] = (np.asarray(rhs(t, xp, u)) - np.asarray(rhs(t, xm, u))) / (2.0 * h)
    for j in range(nu):
        h = max(abs_step, rel_step * abs(u[j]))
        up, um = u.copy(), u.copy()
        up[j] += h
        um[j] -= h
        B[:, j] = (np.asarray(rhs(t, x, up)) - np.asarray(rhs(t, x, um))) / (2.0 * h)
    return A, B
