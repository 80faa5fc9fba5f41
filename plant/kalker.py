"""Kalker's linear creep coefficients C11, C22, C23, C33.

Values of Kalker (1990), "Three-Dimensional Elastic Bodies in Rolling Contact",
Table E.3, as reproduced in Knothe & Stichel (2003, "Schienenfahrzeugdynamik",
table 3.1) and Iwnicki (2006, "Handbook of Railway Vehicle Dynamics", table 4.1),
for Poisson's ratio nu = 0, 0.25 and 0.5. Rows are given for g = a/b <= 1 and
g = b/a <= 1, where a is the semi-axis in the rolling (x) direction and b the lateral
one. :func:`kalker_coefficients` interpolates linearly in a/b on the table's grid
(over a/b from 0.1 to 10) and in nu.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

# columns: C11(nu=0, .25, .5), C22(...), C23(...), C33(...)
_TABLE_A_OVER_B: tuple[tuple[float, tuple[float, ...]], ...] = (
    # (a/b, values) for a/b <= 1
    (0.1, (2.51, 3.31, 4.85, 2.51, 2.52, 2.53, 0.334, 0.473, 0.731, 6.42, 8.28, 11.7)),
    (0.2, (2.59, 3.37, 4.81, 2.59, 2.63, 2.66, 0.483, 0.603, 0.809, 3.46, 4.27, 5.66)),
    (0.3, (2.68, 3.44, 4.80, 2.68, 2.75, 2.81, 0.607, 0.715, 0.889, 2.49, 2.96, 3.72)),
    (0.4, (2.78, 3.53, 4.82, 2.78, 2.88, 2.98, 0.720, 0.823, 0.977, 2.02, 2.32, 2.77)),
    (0.5, (2.88, 3.62, 4.83, 2.88, 3.01, 3.14, 0.827, 0.929, 1.07, 1.74, 1.93, 2.22)),
    (0.6, (2.98, 3.72, 4.91, 2.98, 3.14, 3.31, 0.930, 1.03, 1.18, 1.56, 1.68, 1.86)),
    (0.7, (3.09, 3.81, 4.97, 3.09, 3.28, 3.48, 1.03, 1.14, 1.29, 1.43, 1.50, 1.60)),
    (0.8, (3.19, 3.91, 5.05, 3.19, 3.41, 3.65, 1.13, 1.25, 1.40, 1.34, 1.37, 1.42)),
    (0.9, (3.29, 4.01, 5.12, 3.29, 3.54, 3.82, 1.23, 1.36, 1.51, 1.27, 1.27, 1.27)),
    (1.0, (3.40, 4.12, 5.20, 3.40, 3.67, 3.98, 1.33, 1.47, 1.63, 1.21, 1.19, 1.16)),
)
_TABLE_B_OVER_A: tuple[tuple[float, tuple[float, ...]], ...] = (
    # (b/a, values) for a/b >= 1
    (0.9, (3.51, 4.22, 5.30, 3.51, 3.81, 4.16, 1.44, 1.59, 1.77, 1.16, 1.11, 1.06)),
    (0.8, (3.65, 4.36, 5.42, 3.65, 3.99, 4.39, 1.58, 1.75, 1.94, 1.10, 1.04, 0.954)),
    (0.7, (3.82, 4.54, 5.58, 3.82, 4.21, 4.67, 1.76, 1.95, 2.18, 1.05, 0.965, 0.852)),
    (0.6, (4.06, 4.78, 5.80, 4.06, 4.50, 5.04, 2.01, 2.23, 2.50, 1.01, 0.892, 0.751)),
    (0.5, (4.37, 5.10, 6.11, 4.37, 4.90, 5.56, 2.35, 2.62, 2.96, 0.958, 0.819, 0.650)),
    (0.4, (4.84, 5.57, 6.57, 4.84, 5.48, 6.31, 2.88, 3.24, 3.70, 0.912, 0.747, 0.549)),
    (0.3, (5.57, 6.34, 7.34, 5.57, 6.40, 7.51, 3.79, 4.32, 5.01, 0.868, 0.674, 0.446)),
    (0.2, (6.96, 7.78, 8.82, 6.96, 8.14, 9.79, 5.72, 6.63, 7.89, 0.828, 0.601, 0.341)),
    (0.1, (10.7, 11.7, 12.9, 10.7, 12.8, 16.0, 12.2, 14.6, 18.0, 0.795, 0.526, 0.228)),
)

# One grid in a/b ascending, 0.1 ... 10.
_GRID: tuple[tuple[float, tuple[float, ...]], ...] = _TABLE_A_OVER_B + tuple(
    (1.0 / g, v) for g, v in _TABLE_B_OVER_A
)
_X = [x for x, _ in _GRID]
_NU = (0.0, 0.25, 0.5)


@dataclass(frozen=True, slots=True)
class KalkerCoefficients:
    """Dimensionless Kalker coefficients for one contact (a/b, nu)."""

    C11: float
    C22: float
    C23: float
    C33: float


def _interp_nu(values: tuple[float, float, float], nu: float) -> float:
    if nu <= 0.25:
        w = nu / 0.25
        return values[0] + w * (values[1] - values[0])
    w = (nu - 0.25) / 0.25
    return values[1] + w * (values[2] - values[1])


def kalker_coefficients(a_over_b: float, nu: float) -> KalkerCoefficients:
    """C11, C22, C23, C33 for the semi-axis ratio a/b (0.1..10) and nu (0..0.5).

    Raises ValueError outside the table.
    """
    if not 0.1 <= a_over_b <= 10.0:
        raise ValueError(f"a/b = {a_over_b:.4g} is outside Kalker's table (0.1 to 10)")
    if not 0.0 <= nu <= 0.5:
        raise ValueError(f"nu = {nu:.4g} is outside Kalker's table (0 to 0.5)")
    k = bisect.bisect_left(_X, a_over_b)
    if k == 0:
        lo = hi = 0
        w = 0.0
    else:
        lo, hi = k - 1, min(k, len(_X) - 1)
        w = 0.0 if hi == lo else (a_over_b - _X[lo]) / (_X[hi] - _X[lo])
    row = [
        _GRID[lo][1][c] + w * (_GRID[hi][1][c] - _GRID[lo][1][c]) for c in range(12)
    ]
    out = [_interp_nu((row[3 * n], row[3 * n + 1], row[3 * n + 2]), nu) for n in range(4)]
    return KalkerCoefficients(C11=out[0], C22=out[1], C23=out[2], C33=out[3])
