"""Integrators for the stiff running-gear plant, one control period at a time.

The plant is stiff at low v_R: its fastest eigenvalues scale as 1/v_R and reach
-1e4 .. -1.3e5 1/s below 1 m/s, so explicit RK4 at 1 ms is unstable there. Two choices:

- :class:`ZohLinear`: the linear model discretised exactly under a zero-order hold
  (matrix exponential): x[k+1] = Ad x[k] + Bd u[k]. Exact for any step.
- :class:`Ros2`: the two-stage Rosenbrock-W method ROS2 of Verwer, Spee, Blom and
  Hundsdorfer (1999, SIAM J. Sci. Comput. 20(4)), gamma = 1 + 1/sqrt(2). It is of
  order 2 for *any* matrix W in place of the Jacobian (the W property) and L-stable
  when W is the exact Jacobian. W is the numerical Jacobian of the model, computed at
  straight running and then only again when the contact regime changes (a wheel's
  creep force enters or leaves the mu F_N limit: the model's ``saturated`` mask), at
  the state where it changed. So (I - gamma h W)^-1 is formed rarely and a step costs
  two evaluations of the right-hand side and two 12x12 matrix-vector products. A W
  frozen through a saturation is wrong by the full creep stiffness c11 r0^2/(v_R C) and
  slows a slipping wheel's spin-up by orders of magnitude; the refresh is what keeps
  the error at the ZOH period small (tests/test_integrate.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from roller_rig.plant.linearise import linearise
from roller_rig.plant.nonlinear import Rhs

Array = NDArray[np.float64]

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


class ZohLinear:
    """Exact zero-order-hold discretisation of x' = A x + B u with step h [s]."""

    def __init__(self, A: Array, B: Array, h: float) -> None:
        n, m = B.shape
        big = np.zeros((n + m, n + m))
        big[:n, :n] = A * h
        big[:n, n:] = B * h
        e = expm(big)
        self.Ad: Array = e[:n, :n]
        self.Bd: Array = e[:n, n:]
        self.h = h

    def step(self, x: Array, u: Sequence[float]) -> Array:
        """State after one step with the input held at u."""
        out: Array = self.Ad @ x + self.Bd @ np.asarray(u, dtype=float)
        return out


class Ros2:
    """ROS2 Rosenbrock-W integrator, ``n_sub`` steps per call, W refreshed on regime change.

    rhs: x' = rhs(t, x, u) (if it has a ``saturated`` mask, W follows the contact regime);
    W: the initial Jacobian [1/s]; h: the call's time step [s] (each call integrates over
    h with n_sub equal sub-steps, u held constant). A sub-step across which the regime
    changes (a wheel sticks or slips between the two stages) is halved, up to
    ``max_depth`` times, so the switch is located to h / n_sub / 2**max_depth.
    n_sub >= 1 (ValueError otherwise).
    """

    def __init__(
        self, rhs: Rhs, W: Array, h: float, n_sub: int = 1, max_depth: int = 4
    ) -> None:
        if n_sub < 1:
            raise ValueError("n_sub must be >= 1")
        self.rhs = rhs
        self.h = h
        self.n_sub = n_sub
        self.max_depth = max_depth
        self._hs = h / n_sub
        self._eye = np.eye(W.shape[0])
        self._W = W
        self._winv: dict[float, Array] = {}
        self._pattern = 0
        self._tracks = hasattr(rhs, "saturated")
        self.refreshes = 0
        """How often W was recomputed because the contact regime changed."""
        self.splits = 0
        """How often a sub-step was halved at a regime change."""

    @classmethod
    def about_equilibrium(
        cls, rhs: Rhs, h: float, n_sub: int = 1, n_states: int = 12, n_inputs: int = 2
    ) -> Ros2:
        """W = the Jacobian of ``rhs`` at x = 0, u = 0 (straight running)."""
        W, _ = linearise(rhs, [0.0] * n_states, [0.0] * n_inputs)
        return cls(rhs, W, h, n_sub)

    def _winv_for(self, h: float) -> Array:
        cached = self._winv.get(h)
        if cached is not None:
            return cached
        w: Array = np.linalg.inv(self._eye - GAMMA * h * self._W).astype(np.float64)
        self._winv[h] = w
        return w

    def _pattern_now(self) -> int:
        return int(getattr(self.rhs, "saturated", 0))

    def _advance(self, x: Array, u: tuple[float, float], t: float, h: float, depth: int) -> Array:
        rhs = self.rhs
        # tolist(): the rhs does scalar float arithmetic, far faster on Python floats
        f0 = rhs(t, x.tolist(), u)
        p0 = self._pattern_now()
        if p0 != self._pattern:
            self._W, _ = linearise(rhs, x, u, t=t)
            self._winv.clear()
            self._pattern = p0
            self.refreshes += 1
        winv = self._winv_for(h)
        k1 = winv @ np.array(f0)
        x1 = x + h * k1
        f1 = rhs(t + h, x1.tolist(), u)
        if self._pattern_now() != p0 and depth < self.max_depth:
            self.splits += 1
            half = 0.5 * h
            xm = self._advance(x, u, t, half, depth + 1)
            return self._advance(xm, u, t + half, half, depth + 1)
        k2 = winv @ (np.array(f1) - 2.0 * k1)
        out: Array = x + h * (1.5 * k1 + 0.5 * k2)
        return out

    def step(self, x: Array, u: Sequence[float], t: float = 0.0) -> Array:
        """State after h [s] with the input held at u."""
        uu = (float(u[0]), float(u[1]))
        hs = self._hs
        for i in range(self.n_sub):
            x = self._advance(x, uu, t + i * hs, hs, 0)
        return x
