"""Closed-loop simulation: the plant (linear or nonlinear) under the track-guidance
controller, with a zero-order hold at the control rate (paper Figures 8 and 9).

Per sample k (period Ts = 1/f_s of the controller): the controller reads the plant's
y_i, psi_i at t_k, computes tau_i, and the plant is integrated over [t_k, t_k + Ts]
with tau_i held (no computation delay, as the design assumes). The linear model is
stepped exactly (matrix exponential), the nonlinear one with the ROS2 integrator of
plant/integrate.py (``n_sub`` sub-steps per sample).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roller_rig.control.cascade import ControllerParams, reset_state, step
from roller_rig.plant.integrate import Ros2, ZohLinear
from roller_rig.plant.linear import state_space
from roller_rig.plant.nonlinear import make_rhs
from roller_rig.plant.params import PlantParams
from roller_rig.rig.signals import LaserMeasurement, LateralReference

Array = NDArray[np.float64]
MODELS = ("linear", "nonlinear")


@dataclass(frozen=True)
class SimResult:
    """Time series of a closed-loop run (SI units): t [s], y_ref, y_f, y_r [m],
    psi_f, psi_r [rad], tau_f, tau_r [N m] (controller output, held over a sample),
    saturated (bool: either bridge's torque at its limit), x (the full plant state)."""

    model: str
    v_R: float
    t: Array
    y_ref: Array
    y_f: Array
    y_r: Array
    psi_f: Array
    psi_r: Array
    tau_f: Array
    tau_r: Array
    saturated: NDArray[np.bool_]
    x: Array

    def as_json(self) -> dict[str, object]:
        """The arrays of the ``rig sim step --json`` file."""
        return {
            "model": self.model,
            "v_R": self.v_R,
            **{k: getattr(self, k).tolist() for k in (
                "t", "y_ref", "y_f", "y_r", "psi_f", "psi_r", "tau_f", "tau_r")},
        }


def plant_stepper(model: str, p: PlantParams, v_R: float, Ts: float, n_sub: int = 1
                  ) -> Callable[[Array, tuple[float, float]], Array]:
    """x[k+1] = stepper(x[k], u[k]) for the named model at v_R [m/s], period Ts [s]."""
    if model == "linear":
        A, B = state_space(p, v_R)
        z = ZohLinear(A, B, Ts)
        return z.step
    if model == "nonlinear":
        st = Ros2.about_equilibrium(make_rhs(p, v_R), Ts, n_sub)
        return lambda x, u: st.step(x, u)
    raise ValueError(f"unknown model {model!r}; known: {', '.join(MODELS)}")


def simulate(
    model: str,
    p: PlantParams,
    c: ControllerParams,
    v_R: float,
    y_ref: Callable[[float], float],
    duration: float,
    *,
    tau_extra: Callable[[float], tuple[float, float]] | None = None,
    n_sub: int = 1,
    x0: Array | None = None,
) -> SimResult:
    """Run the closed loop for ``duration`` [s] with reference y_ref(t) [m] on both bridges.

    tau_extra(t) adds an excitation torque (N m) per bridge at the plant input after
    the controller (used for frequency-response estimation).
    """
    Ts = c.Ts
    n = round(duration / Ts) + 1
    stepper = plant_stepper(model, p, v_R, Ts, n_sub)
    x = np.zeros(12) if x0 is None else np.asarray(x0, dtype=float).copy()
    out = np.zeros((n, 12))
    t: Array = np.arange(n, dtype=np.float64) * Ts
    yr = np.empty(n)
    tau = np.zeros((n, 2))
    sat = np.zeros(n, dtype=bool)
    cs = reset_state()
    limit = c.tau_max
    for k in range(n):
        out[k] = x
        tk = float(t[k])
        ref = y_ref(tk)
        yr[k] = ref
        meas = LaserMeasurement(float(x[0]), float(x[2]), float(x[1]), float(x[3]))
        cs, o = step(c, cs, meas, LateralReference(ref, ref), limit, True)
        tf, tr = o.command.tau_f, o.command.tau_r
        sat[k] = o.front.saturated or o.rear.saturated
        if tau_extra is not None:
            ef, er = tau_extra(tk)
            tf, tr = tf + ef, tr + er
        tau[k] = (tf, tr)
        if k < n - 1:
            x = stepper(x, (tf, tr))
            if not np.isfinite(x).all():
                raise FloatingPointError(f"{model} closed loop diverged at t = {tk:.3f} s")
    return SimResult(model=model, v_R=v_R, t=t, y_ref=yr, y_f=out[:, 0], y_r=out[:, 1],
                     psi_f=out[:, 2], psi_r=out[:, 3], tau_f=tau[:, 0], tau_r=tau[:, 1],
                     saturated=sat, x=out)


def simulate_step(model: str, p: PlantParams, c: ControllerParams, v_R: float, *,
                  step_y: float = 0.002, t_step: float = 0.1, duration: float = 1.0,
                  n_sub: int = 1) -> SimResult:
    """The step scenario of Figures 8 and 9: y_ref jumps from 0 to step_y [m] at t_step [s]."""
    return simulate(model, p, c, v_R, lambda t: step_y if t >= t_step else 0.0, duration,
                    n_sub=n_sub)


def settling_time(r: SimResult, step_y: float, t_step: float, band: float = 0.05) -> float:
    """Time after t_step [s] from which both y_f and y_r stay within band*step_y of step_y
    (inf if they never settle within the run)."""
    err = np.maximum(np.abs(r.y_f - step_y), np.abs(r.y_r - step_y))
    outside = np.nonzero(err > band * abs(step_y))[0]
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last >= r.t.size - 1:
        return float("inf")
    return float(r.t[last + 1] - t_step)


def nrms_difference(a: Array, b: Array) -> float:
    """Normalised RMS difference ||a - b||_rms / ||b||_rms."""
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2)))
