"""The linear analytical model, exactly as printed in eq. (12)-(13) of Schwarz, Heckmann,
Keck, Modelica Conference 2015.

    T x' = B u + (A1 + A2) x,
    x = (y_f, y_r, psi_f, psi_r, dy_f, dy_r, dpsi_f, dpsi_r,
         dOmega_fr, dOmega_fl, dOmega_rr, dOmega_rl),   u = (tau_f, tau_r),

with dOmega_ij = omega_ij - omega_0, omega_0 = -v_R / r0. Units: m, rad, m/s, rad/s;
u in N m (the right wheel of bridge i gets +tau_i, the left -tau_i).

The creep matrix A2 depends on v_R as A2 = K0 + K1 / v_R; :func:`linear_parts` returns
the pieces so that a sweep over v_R is a handful of array operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roller_rig.plant.params import PlantParams

N_STATES = 12
N_INPUTS = 2
STATE_NAMES = (
    "y_f", "y_r", "psi_f", "psi_r", "dy_f", "dy_r", "dpsi_f", "dpsi_r",
    "dOmega_fr", "dOmega_fl", "dOmega_rr", "dOmega_rl",
)
INPUT_NAMES = ("tau_f", "tau_r")

# indices
Y = (0, 1)
PSI = (2, 3)
DY = (4, 5)
DPSI = (6, 7)
DOM = ((8, 9), (10, 11))  # (right, left) of bridge f, r

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LinearParts:
    """Pieces of eq. (12)-(13): T x' = Bm u + (K0 + K1 / v_R) x.

    T: 12x12 mass matrix of eq. (12) (identity on the position rows);
    K0: the v_R-independent part of A1 + A2 with the kinematic rows q' = dq;
    K1: the part of A2 proportional to 1/v_R [units of K0 times m/s];
    Bm: 12x2 input matrix.
    """

    T: Array
    K0: Array
    K1: Array
    Bm: Array


def linear_parts(p: PlantParams) -> LinearParts:
    """Assemble eq. (13) for parameters ``p`` (v_R enters later)."""
    T = np.zeros((N_STATES, N_STATES))
    K0 = np.zeros((N_STATES, N_STATES))
    K1 = np.zeros((N_STATES, N_STATES))
    Bm = np.zeros((N_STATES, N_INPUTS))
    M, m, B, C, k, g = p.M, p.m, p.B, p.C, p.k, p.g
    d, f, r0 = p.d, p.f, p.r0
    Gam, zeta, eta = p.Gamma, p.zeta, p.eta
    c11, c22, c23 = p.c11, p.c22, p.c23
    inv = p.inv_r0_rR  # 1 / (r0 + rR), zero on a real track
    # kinematic rows: d/dt (y, psi) = (dy, dpsi)
    for i in range(4):
        T[i, i] = 1.0
        K0[i, 4 + i] = 1.0
    # lateral rows (mass coupling through the frame, M/4)
    for i in range(2):
        T[DY[i], DY[i]] = M / 4.0 + m + B * Gam**2
        T[DY[i], DY[1 - i]] = M / 4.0
        T[DPSI[i], DPSI[i]] = B
        for j in range(2):
            T[DOM[i][j], DOM[i][j]] = C
    for i in range(2):
        y, psi, dy, dpsi = Y[i], PSI[i], DY[i], DPSI[i]
        wr, wl = DOM[i]
        # lateral displacement y_i
        K0[dy, y] = (2 * m + M) * g * Gam - 4.0 * c23 * d / (f * r0) * (eta + Gam * f * d / 2.0)
        K0[dy, psi] = 2.0 * c22 * eta
        K1[dy, dy] = -2.0 * c22 * eta * zeta
        K1[dy, dpsi] = 2.0 * c23 * eta
        K1[dy, wr] = c23 * eta * d
        K1[dy, wl] = -c23 * eta * d
        # yaw psi_i
        K0[dpsi, psi] = -((2 * m + M) * g * d * f / 4.0 + k) - c23 * f * d * (inv - d**2 / r0)
        K0[dpsi, y] = -c11 * f * d * zeta / r0
        K1[dpsi, dpsi] = -c11 * f * r0 / 2.0 * (f / r0)
        K1[dpsi, wr] = c11 * f * r0 / 2.0
        K1[dpsi, wl] = -c11 * f * r0 / 2.0
        # right wheel (+tau_i)
        Bm[wr, i] = 1.0
        K0[wr, y] = c11 * d * zeta
        K1[wr, dpsi] = c11 * r0 * f / 2.0
        K1[wr, wr] = -c11 * r0**2
        K0[wr, psi] = -c23 * f * d**2 / 2.0 * inv
        # left wheel (-tau_i)
        Bm[wl, i] = -1.0
        K0[wl, y] = -c11 * d * zeta
        K1[wl, dpsi] = -c11 * r0 * f / 2.0
        K1[wl, wl] = -c11 * r0**2
        K0[wl, psi] = c23 * f * d**2 / 2.0 * inv
    return LinearParts(T=T, K0=K0, K1=K1, Bm=Bm)


def state_space(p: PlantParams, v_R: float) -> tuple[Array, Array]:
    """(A, B) of x' = A x + B u at roller speed v_R [m/s] (v_R > 0)."""
    if not v_R > 0.0:
        raise ValueError(f"the linear model needs v_R > 0, got {v_R}")
    parts = linear_parts(p)
    Tinv = np.linalg.inv(parts.T)
    return Tinv @ (parts.K0 + parts.K1 / v_R), Tinv @ parts.Bm


def state_matrices(p: PlantParams, v_R: Array) -> Array:
    """A for every speed in ``v_R`` at once: shape (n, 12, 12)."""
    v = np.asarray(v_R, dtype=float)
    if np.any(v <= 0.0):
        raise ValueError("the linear model needs v_R > 0")
    parts = linear_parts(p)
    Tinv = np.linalg.inv(parts.T)
    A0 = Tinv @ parts.K0
    A1 = Tinv @ parts.K1
    out: Array = A0[None, :, :] + A1[None, :, :] / v[:, None, None]
    return out
