"""Hertzian contact ellipse of a wheel on a roller (or rail).

Classical solution (Hertz 1882; Johnson 1985, "Contact Mechanics", section 4.2):
the relative curvatures A (rolling direction x) and B (lateral y) of the two
bodies, A = (1/R1x + 1/R2x)/2, B = (1/R1y + 1/R2y)/2, fix the eccentricity e of the
ellipse through the complete elliptic integrals K(e), E(e); then the semi-axes a and
b follow in closed form (eq. (10) of Schwarz, Heckmann, Keck, Modelica Conference
2015, after Popp & Schiehlen 2010, is the same solution written with Hertz's
coefficients m, n). Equal elastic constants for wheel and roller are assumed (both
steel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.optimize import brentq
from scipy.special import ellipe, ellipk


@dataclass(frozen=True, slots=True)
class ContactEllipse:
    """Semi-axes a (rolling direction x) and b (lateral y) [m], and the ratio a/b."""

    a: float
    b: float

    @property
    def a_over_b(self) -> float:
        return self.a / self.b


def _curvature_ratio(e2: float) -> float:
    """B/A as a function of e^2 = 1 - (b/a)^2 for a > b (major axis along x)."""
    k, ee = ellipk(e2), ellipe(e2)
    # Johnson (4.39): B/A = ((1/(1-e^2)) E - K) / (K - E)
    return float(((ee / (1.0 - e2)) - k) / (k - ee))


def hertz_ellipse(F_N: float, A: float, B: float, E: float, nu: float) -> ContactEllipse:
    """Semi-axes of the Hertzian contact ellipse.

    F_N: normal force [N]; A, B: relative curvatures in x and y [1/m] (A = (1/R1x +
    1/R2x)/2 etc.); E: Young's modulus [Pa]; nu: Poisson's ratio (both bodies alike).
    """
    if F_N <= 0 or A <= 0 or B <= 0:
        raise ValueError("Hertz contact needs F_N > 0 and positive relative curvatures")
    E_star = E / (2.0 * (1.0 - nu * nu))  # combined modulus of two equal bodies
    if math.isclose(A, B, rel_tol=1e-12):
        R = 1.0 / (A + B)
        c = (3.0 * F_N * R / (4.0 * E_star)) ** (1.0 / 3.0)
        return ContactEllipse(a=c, b=c)
    # The major axis lies along the direction of smaller relative curvature.
    small, large = min(A, B), max(A, B)
    ratio = large / small
    e2 = brentq(lambda s: _curvature_ratio(s) - ratio, 1e-12, 1.0 - 1e-15, xtol=1e-15)
    k, ee = float(ellipk(e2)), float(ellipe(e2))
    # Johnson (1985) eq. (3.59): small = 3 F_N (K - E) / (2 pi E* e^2 a^3), where small is
    # the relative curvature along the major axis (for e -> 0 this is the circular case
    # a^3 = 3 F_N R / (4 E*), R = 1/(A + B)).
    a_maj = (3.0 * F_N * (k - ee) / (2.0 * math.pi * E_star * small * e2)) ** (1.0 / 3.0)
    b_min = a_maj * math.sqrt(1.0 - e2)
    if A <= B:
        return ContactEllipse(a=a_maj, b=b_min)
    return ContactEllipse(a=b_min, b=a_maj)
