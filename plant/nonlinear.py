"""The nonlinear analytical model of section 3.2, eq. (1)-(11), of Schwarz, Heckmann, Keck,
Modelica Conference 2015.

State x (12, the same coordinates as the linear model):
    (y_f, y_r, psi_f, psi_r, dy_f, dy_r, dpsi_f, dpsi_r,
     dOmega_fr, dOmega_fl, dOmega_rr, dOmega_rl)       [m, rad, m/s, rad/s, rad/s]
with omega_ij = omega_0 + dOmega_ij, omega_0 = -v_R / r0; input u = (tau_f, tau_r) [N m]
(the right wheel of bridge i gets +tau_i, the left -tau_i). v_R [m/s] is a parameter.

Coordinate frames (z down): x forward, y to the right, z down; the psi frame is the
bridge frame rotated by psi_i about z. Right wheels sit at +f/2, left at -f/2.

Kinematics of wheel ij (side s = +1 right, -1 left), all in the psi frame:
- roll alpha_i = -Gamma y_i (eq. 5); the contact point's lateral position on the wheel
  y_c = (s f/2 - y_i) / cos psi_i + r0 alpha_i (the rail line seen from the yawed,
  rolled bridge);
- rolling radius r = r_bar - s d y_c (eq. 9);
- longitudinal contact shift x_c = s (f/2) sin psi_i r0 / (r0 + rR): on a roller the
  contact lies on the line of centres of wheel and roller, whose wheel centre is
  displaced by -s (f/2) sin psi_i; zero on a real track;
- contact normal tilted by the cone and the roll: n = (0, s d + Gamma y_i, 1);
  lateral contact direction e_y = (0, 1, -(s d + Gamma y_i)), e_x = (1, 0, 0);
- wheel angular velocity (eq. 8) Omega = (alpha' cos psi, omega - alpha' sin psi, psi');
- contact point velocity (eq. 8) v = A_psiI (0, y', z') + Omega x (x_c, y_c, r) with
  z' from eq. (6); relative to the roller surface, whose velocity is -v_R along the
  inertial x axis;
- creepages (eq. 11): s_x = e_x.v_rel / v_R, s_y = e_y.v_rel / v_R,
  spin phi = -n.Omega / v_R;
- creep forces (eq. 1): f_x = -c11 s_x, f_y = -c22 s_y - c23 phi, limited in magnitude
  to mu F_N (the direction kept), the creep torque neglected as in the paper;
- generalised forces (eq. 7): Q = (dv/dq')^T (f_x e_x + f_y e_y) + (dOmega/dq')^T
  (0, s tau_i, 0). The motor reaction on y (Gamma sin psi s tau_i) cancels between the
  two wheels of a bridge and is left out.
The Lagrangian part M(q) q'' + h(q, q') of eq. (2)-(6) is written out by hand in
:func:`lagrange_terms` (fast); plant/derive.py derives the same terms symbolically with
sympy into plant/_lagrange.py, against which a test holds the hand-written form.

Where this linearises differently from the printed eq. (13), docs/model-notes.md says
why.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from roller_rig.plant.params import PlantParams

FloatVec = Sequence[float] | NDArray[np.float64]
"""A state or input vector: a float sequence or a float64 array."""

Rhs = Callable[[float, FloatVec, FloatVec], list[float]]


def contact_point(
    s: float, y: float, cos_psi: float, sin_psi: float, p: PlantParams
) -> tuple[float, float, float, float]:
    """Contact geometry of one wheel (s = +1 right, -1 left) of a bridge at (y, psi).

    Returns (y_c, r, x_c, n_y): the contact point's lateral position on the wheel in
    the bridge frame [m], the rolling radius (eq. 9) [m], the longitudinal contact
    shift on the roller [m], and the lateral component of the contact normal [-].
    """
    return _contact(s, y, cos_psi, sin_psi, 0.5 * p.f, p.Gamma * p.r0, p.r_bar, p.d,
                    0.5 * p.f * p.r0 * p.inv_r0_rR, p.Gamma)


def _contact(
    s: float, y: float, cp: float, sp: float, half_f: float, Gam_r0: float, r_bar: float,
    d: float, xshift: float, Gam: float,
) -> tuple[float, float, float, float]:
    y_c = (s * half_f - y) / cp - Gam_r0 * y
    return y_c, r_bar - s * d * y_c, s * xshift * sp, s * d + Gam * y


class NonlinearRhs:
    """x' = rhs(t, x, u) of the nonlinear model at one v_R, callable like a function.

    ``saturated`` is a bit mask of the wheels whose creep force was limited to mu F_N in
    the last evaluation (bit 0 fr, 1 fl, 2 rr, 3 rl); integrators use it to refresh their
    Jacobian when the contact regime changes.
    """

    __slots__ = ("_cell", "_f", "v_R")

    def __init__(self, f: Rhs, cell: list[int], v_R: float) -> None:
        self._f = f
        self._cell = cell
        self.v_R = v_R

    def __call__(self, t: float, x: FloatVec, u: FloatVec) -> list[float]:
        return self._f(t, x, u)

    @property
    def saturated(self) -> int:
        return self._cell[0]


def make_rhs(
    p: PlantParams, v_R: float, *, creep: bool = True, saturation: bool = True
) -> NonlinearRhs:
    """The right-hand side x' = rhs(t, x, u) at roller speed v_R [m/s].

    ``creep=False`` switches the creep forces off (the conservative system of the
    energy test); ``saturation=False`` drops the mu F_N limit (Kalker's law unlimited).
    The returned function is pure: it reads only its arguments and the constants bound
    here. x and u are any float sequences; the result is a new list of 12 floats.
    Needs v_R > 0 (the creepages are referred to v_R; ValueError otherwise).
    """
    if not v_R > 0.0:
        raise ValueError(f"the nonlinear model needs v_R > 0 (slip is referred to v_R), got {v_R}")
    M, m, B, C, k, g = p.M, p.m, p.B, p.C, p.k, p.g
    d, f, r0, Gam, r_bar = p.d, p.f, p.r0, p.Gamma, p.r_bar
    c11, c22, c23 = p.c11, p.c22, p.c23
    f_max = p.mu * p.F_N if saturation else math.inf
    f_max2 = f_max * f_max
    half_f = 0.5 * f
    xshift = half_f * r0 * p.inv_r0_rR
    a_coef = 0.5 * d * f
    inv_v = 1.0 / v_R
    omega0 = -v_R / r0
    inv_C = 1.0 / C
    Gam_r0 = Gam * r0
    cos, sin, sqrt = math.cos, math.sin, math.sqrt
    contact = _contact
    cell = [0]
    use_creep = creep

    def wheel(
        s: float, y: float, dy: float, cp: float, sp: float, dpsi: float, dom: float,
        tau: float,
    ) -> tuple[float, float, float, int]:
        """(Q_y, Q_psi, domega/dt, saturated) contributions of one wheel; tau is the bridge's tau_i,
        applied as s tau_i (right +, left -)."""
        omega = omega0 + dom
        y_c, r, x_c, n_y = contact(s, y, cp, sp, half_f, Gam_r0, r_bar, d, xshift, Gam)
        Om_x = -Gam * dy * cp
        Om_y = omega + Gam * dy * sp
        a_z = a_coef * sp / (cp * cp)
        b_z = -2.0 * Gam * y
        dz = a_z * dpsi + b_z * dy
        v_x = dy * sp + Om_y * r - dpsi * y_c + v_R * cp
        v_y = dy * cp + dpsi * x_c - Om_x * r - v_R * sp
        v_z = dz + Om_x * y_c - Om_y * x_c
        s_x = v_x * inv_v
        s_y = (v_y - n_y * v_z) * inv_v
        phi = -(Om_y * n_y + dpsi) * inv_v
        fx = -c11 * s_x
        fy = -c22 * s_y - c23 * phi
        F2 = fx * fx + fy * fy
        sat = 0
        if F2 > f_max2:
            scale = f_max / sqrt(F2)
            fx *= scale
            fy *= scale
            sat = 1
        # Jacobian rows of the contact-point velocity w.r.t. (y', psi', omega)
        wx0 = sp * (1.0 + Gam * r)
        wx1 = -y_c
        dvz_dy = b_z - Gam * cp * y_c - Gam * sp * x_c
        wy0 = cp * (1.0 + Gam * r) - n_y * dvz_dy
        wy1 = x_c - n_y * a_z
        wy2 = n_y * x_c
        return (
            fx * wx0 + fy * wy0,
            fx * wx1 + fy * wy1,
            (fx * r + fy * wy2 + s * tau) * inv_C,
            sat,
        )

    def rhs(t: float, x: FloatVec, u: FloatVec) -> list[float]:
        y_f, y_r, psi_f, psi_r, dy_f, dy_r, dpsi_f, dpsi_r, w_fr, w_fl, w_rr, w_rl = x
        tau_f, tau_r = u[0], u[1]
        m00, m01, m02, m03, m11, m12, m13, m22, m23, m33, h0, h1, h2, h3 = lagrange_terms(
            y_f, y_r, psi_f, psi_r, dy_f, dy_r, dpsi_f, dpsi_r, M, m, B, k, g, d, f, Gam
        )
        if use_creep:
            cf, sf = cos(psi_f), sin(psi_f)
            cr, sr = cos(psi_r), sin(psi_r)
            a1, b1, dw_fr, s1 = wheel(1.0, y_f, dy_f, cf, sf, dpsi_f, w_fr, tau_f)
            a2, b2, dw_fl, s2 = wheel(-1.0, y_f, dy_f, cf, sf, dpsi_f, w_fl, tau_f)
            a3, b3, dw_rr, s3 = wheel(1.0, y_r, dy_r, cr, sr, dpsi_r, w_rr, tau_r)
            a4, b4, dw_rl, s4 = wheel(-1.0, y_r, dy_r, cr, sr, dpsi_r, w_rl, tau_r)
            Q0, Q1, Q2, Q3 = a1 + a2, a3 + a4, b1 + b2, b3 + b4
            cell[0] = s1 | (s2 << 1) | (s3 << 2) | (s4 << 3)
        else:
            Q0 = Q1 = Q2 = Q3 = 0.0
            dw_fr, dw_fl = tau_f * inv_C, -tau_f * inv_C
            dw_rr, dw_rl = tau_r * inv_C, -tau_r * inv_C
        acc = _solve4(m00, m01, m02, m03, m11, m12, m13, m22, m23, m33,
                      Q0 - h0, Q1 - h1, Q2 - h2, Q3 - h3)
        return [dy_f, dy_r, dpsi_f, dpsi_r, acc[0], acc[1], acc[2], acc[3],
                dw_fr, dw_fl, dw_rr, dw_rl]

    return NonlinearRhs(rhs, cell, v_R)


def lagrange_terms(
    y_f: float, y_r: float, psi_f: float, psi_r: float,
    dy_f: float, dy_r: float, dpsi_f: float, dpsi_r: float,
    M: float, m: float, B: float, k: float, g: float, d: float, f: float, Gamma: float,
) -> tuple[float, float, float, float, float, float, float, float, float, float,
           float, float, float, float]:
    """Mass matrix M(q) (upper triangle m00..m33) and bias h = M' q' - dT/dq + dV/dq
    (h0..h3) of eq. (2)-(6) for q = (y_f, y_r, psi_f, psi_r); SI units.

    With z_i = (d f/2)(1/cos psi_i - 1) - Gamma y_i^2 (eq. 6), z_i' = J_i q' where J_i has
    a_i = (d f/2) tan psi_i / cos psi_i at psi_i and b_i = -2 Gamma y_i at y_i. The vertical
    kinetic energy T_z = 1/2 z'^T mu z', mu = [[M/4 + m, M/4], [M/4, M/4 + m]], then adds
    J^T mu J to the mass matrix and J^T mu (J' q') to the bias (the terms in dJ/dq cancel
    because a_i depends on psi_i only and b_i on y_i only), J' q' = (a_i' psi_i'^2 -
    2 Gamma y_i'^2) with a_i' = (d f/2)(1 + sin^2 psi_i)/cos^3 psi_i.
    """
    c = 0.5 * d * f
    cf, sf = math.cos(psi_f), math.sin(psi_f)
    cr, sr = math.cos(psi_r), math.sin(psi_r)
    a_f = c * sf / (cf * cf)
    a_r = c * sr / (cr * cr)
    ap_f = c * (1.0 + sf * sf) / (cf * cf * cf)
    ap_r = c * (1.0 + sr * sr) / (cr * cr * cr)
    b_f = -2.0 * Gamma * y_f
    b_r = -2.0 * Gamma * y_r
    mu_d = 0.25 * M + m
    mu_o = 0.25 * M
    # bias of z'' per bridge, then mu times it
    zb_f = ap_f * dpsi_f * dpsi_f - 2.0 * Gamma * dy_f * dy_f
    zb_r = ap_r * dpsi_r * dpsi_r - 2.0 * Gamma * dy_r * dy_r
    w_f = mu_d * zb_f + mu_o * zb_r
    w_r = mu_o * zb_f + mu_d * zb_r
    m_y = mu_d + B * Gamma * Gamma
    G = (2.0 * m + M) * g * 0.5
    return (
        m_y + mu_d * b_f * b_f,  # m00 (y_f, y_f)
        mu_o + mu_o * b_f * b_r,  # m01 (y_f, y_r)
        mu_d * b_f * a_f,  # m02 (y_f, psi_f)
        mu_o * b_f * a_r,  # m03 (y_f, psi_r)
        m_y + mu_d * b_r * b_r,  # m11
        mu_o * b_r * a_f,  # m12
        mu_d * b_r * a_r,  # m13
        B + mu_d * a_f * a_f,  # m22
        mu_o * a_f * a_r,  # m23
        B + mu_d * a_r * a_r,  # m33
        b_f * (w_f + G),  # h0: J^T mu J'q' + dV/dy_f, dV/dy_f = G b_f
        b_r * (w_r + G),  # h1
        a_f * (w_f + G) + k * psi_f,  # h2: dV/dpsi_f = k psi_f + G a_f
        a_r * (w_r + G) + k * psi_r,  # h3
    )


def _solve4(
    a00: float, a01: float, a02: float, a03: float, a11: float, a12: float, a13: float,
    a22: float, a23: float, a33: float, b0: float, b1: float, b2: float, b3: float,
) -> tuple[float, float, float, float]:
    """Solve a symmetric positive definite 4x4 system by Cholesky (LDL^T), no allocation."""
    d0 = a00
    l10 = a01 / d0
    l20 = a02 / d0
    l30 = a03 / d0
    d1 = a11 - l10 * a01
    l21 = (a12 - l20 * a01) / d1
    l31 = (a13 - l30 * a01) / d1
    d2 = a22 - l20 * a02 - l21 * l21 * d1
    l32 = (a23 - l30 * a02 - l31 * l21 * d1) / d2
    d3 = a33 - l30 * a03 - l31 * l31 * d1 - l32 * l32 * d2
    z0 = b0
    z1 = b1 - l10 * z0
    z2 = b2 - l20 * z0 - l21 * z1
    z3 = b3 - l30 * z0 - l31 * z1 - l32 * z2
    x3 = z3 / d3
    x2 = z2 / d2 - l32 * x3
    x1 = z1 / d1 - l21 * x2 - l31 * x3
    x0 = z0 / d0 - l10 * x1 - l20 * x2 - l30 * x3
    return x0, x1, x2, x3


def energy(x: FloatVec, p: PlantParams, v_R: float) -> float:
    """T + V of eq. (3)-(4) [J] at state x (wheel speeds omega_ij = omega_0 + dOmega_ij)."""
    y_f, y_r, psi_f, psi_r, dy_f, dy_r, dpsi_f, dpsi_r = x[:8]
    omega0 = -v_R / p.r0
    Gam, d, f = p.Gamma, p.d, p.f

    def z(y: float, psi: float) -> float:
        return d * f / 2.0 * (1.0 / math.cos(psi) - 1.0) - Gam * y * y

    def dz(y: float, psi: float, dy: float, dpsi: float) -> float:
        return d * f / 2.0 * math.sin(psi) / math.cos(psi) ** 2 * dpsi - 2.0 * Gam * y * dy

    zf_d, zr_d = dz(y_f, psi_f, dy_f, dpsi_f), dz(y_r, psi_r, dy_r, dpsi_r)
    T = (
        p.M / 8.0 * ((dy_f + dy_r) ** 2 + (zf_d + zr_d) ** 2)
        + p.m / 2.0 * (dy_f**2 + dy_r**2 + zf_d**2 + zr_d**2)
        + p.B / 2.0 * (dpsi_f**2 + dpsi_r**2 + (Gam * dy_f) ** 2 + (Gam * dy_r) ** 2)
        + p.C / 2.0 * sum((omega0 + w) ** 2 for w in x[8:12])
    )
    V = p.k / 2.0 * (psi_f**2 + psi_r**2) + (2.0 * p.m + p.M) * p.g * (
        z(y_f, psi_f) + z(y_r, psi_r)
    ) / 2.0
    return T + V
