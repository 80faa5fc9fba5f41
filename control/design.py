"""Gain design and verification of the track-guidance controller on the linear model.

Method (docs/control-design.md has the numbers):

1. The linear plant of eq. (13), ``dx/dt = A x + Bu u`` with x = (y_f, y_r, psi_f, psi_r,
   dy_f, dy_r, dpsi_f, dpsi_r, dOmega_fr, dOmega_fl, dOmega_rr, dOmega_rl) and
   u = (tau_f, tau_r), is discretised exactly with a zero-order hold at the controller's
   sample period Ts: ``expm([[A, Bu], [0, 0]] Ts) = [[Ad, Bd], [0, I]]``.
2. The controller's own difference equations (control/cascade.py, unsaturated) are
   written as a discrete state space per bridge, state z = (I[k], D[k-1], psi[k-1]),
   input m = (y_i, psi_i) with y_ref = 0, output tau_i:
   ``z[k+1] = Ac z[k] + Bc m[k]``, ``tau[k] = Cc z[k] + Dc m[k]``.
   :func:`controller_matrices` is held to :func:`control.cascade.step_bridge` by a test.
3. Plant and both controllers give the discrete closed loop; it is stable when every
   eigenvalue has magnitude below 1. Optionally one sample of actuation delay
   (``delay=1``: the torque computed at sample k acts from k+1) models a loop that
   writes its command one period late.
4. Margins: the loop is broken at the plant input tau_i (the other bridge's loop
   closed) and the discrete loop transfer function ``L(e^{j w Ts})`` is evaluated on a
   frequency grid up to the Nyquist frequency. Gain margins are read where L crosses
   the negative real axis (the plant is open-loop unstable at most speeds, so there is
   a lower gain margin, a factor below 1 the loop gain must not drop under, besides the
   usual upper one), the phase margin where |L| = 1. :func:`closed_loop_with_gain`
   scales the broken loop by a real factor so that the gain margins can be checked
   against the closed-loop eigenvalues.
5. The 2 mm lateral-step response of Figures 8 and 9 is computed with the real,
   saturating controller step on the ZOH-discretised linear plant (exact at the samples
   for a linear plant with a zero-order hold, so no integrator is needed here).
6. :func:`tune` chose the gains of config/control.toml: the smallest ITAE of those
   steps at 2 and 6 m/s, subject to robust stability over v_R and margin floors.

Functions take plain numpy arrays; :func:`linear_plant` builds them from the project's
plant model (plant.linear.state_space). Nothing here runs in the control loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import expm

from roller_rig.control.cascade import (
    RESET_STATE,
    CascadeState,
    ControllerParams,
    step,
)
from roller_rig.rig.signals import LaserMeasurement, LateralReference

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

N_STATES = 12
"""Plant states, ordered as plant.linear.state_space."""
IDX_Y = (0, 1)
"""Indices of y_f, y_r in the plant state."""
IDX_PSI = (2, 3)
"""Indices of psi_f, psi_r in the plant state."""
BRIDGES = ("f", "r")

StateSpaceFn = Callable[[float], tuple[FloatArray, FloatArray]]
"""v_R [m/s] -> (A [12x12], Bu [12x2]) of the continuous linear plant."""


def linear_plant(plant_config: str | None = None) -> StateSpaceFn:
    """The project's linear model (plant.linear, eq. 13) as a function of v_R [m/s].

    ``plant_config`` is a plant TOML file (default: the project's config/plant.toml).
    """
    from roller_rig.plant.linear import state_space
    from roller_rig.plant.params import load_plant_params

    pp = load_plant_params(plant_config)

    def ss(v_R: float) -> tuple[FloatArray, FloatArray]:
        A, B = state_space(pp, v_R)
        return np.asarray(A, dtype=float), np.asarray(B, dtype=float)

    return ss


def discretise_zoh(A: FloatArray, B: FloatArray, Ts: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation at sample period Ts [s]: (Ad, Bd)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * Ts)
    return E[:n, :n].copy(), E[:n, n:].copy()


def controller_matrices(p: ControllerParams) -> tuple[FloatArray, FloatArray, FloatArray,
                                                      FloatArray]:
    """One bridge controller as a discrete state space (Ac, Bc, Cc, Dc), unsaturated.

    State z = (I[k] [rad], D[k-1] [rad/s], psi[k-1] [rad]); input m = (y_i [m], psi_i [rad])
    with y_ref = 0; output tau_i [N m]. Mirrors control.cascade.step_bridge.
    """
    a, b = p.filter_a, p.filter_b
    Ac = np.array([[1.0, 0.0, 0.0], [0.0, a, -b], [0.0, 0.0, 0.0]])
    Bc = np.array([[-p.ki_ts, 0.0], [0.0, b], [0.0, 1.0]])
    Cc = np.array([[p.Kp_psi, -p.Kd_psi * a, p.Kd_psi * b]])
    Dc = np.array([[-p.Kp_psi * p.Kp_y, -p.Kp_psi - p.Kd_psi * b]])
    return Ac, Bc, Cc, Dc


@dataclass(frozen=True)
class LoopSystem:
    """The discrete loop broken at one plant input, as x+ = A x + B w, r = C x + D w.

    w is the torque entering the plant at the cut [N m], r the controller's torque
    command for that input [N m]. The loop transfer function is L = -(C (zI-A)^-1 B + D);
    closing the loop is w = r.
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: float
    Ts: float


def broken_loop(Ad: FloatArray, Bd: FloatArray, p: ControllerParams, cut: int,
                delay: int = 0) -> LoopSystem:
    """Plant (Ad, Bd) with both bridge controllers, broken at plant input ``cut`` (0 or 1).

    ``delay`` = 0 (torque acts in the sample it is computed) or 1 (one sample later).
    """
    if cut not in (0, 1):
        raise ValueError(f"cut must be 0 (tau_f) or 1 (tau_r), got {cut}")
    if delay not in (0, 1):
        raise ValueError(f"delay must be 0 or 1 sample, got {delay}")
    Ac, Bc, Cc, Dc = controller_matrices(p)
    n = Ad.shape[0]
    nz = 3
    # Measurement matrices per bridge: m_i = Cm_i x.
    Cm = []
    for i in range(2):
        c = np.zeros((2, n))
        c[0, IDX_Y[i]] = 1.0
        c[1, IDX_PSI[i]] = 1.0
        Cm.append(c)
    nq = 2 * delay
    N = n + 2 * nz + nq
    A = np.zeros((N, N))
    B = np.zeros((N, 1))
    # Controller command u_c,i = Cc z_i + Dc Cm_i x, as a row over the full state.
    Uc = np.zeros((2, N))
    for i in range(2):
        zs = slice(n + i * nz, n + (i + 1) * nz)
        Uc[i, :n] = (Dc @ Cm[i])[0]
        Uc[i, zs] = Cc[0]
        A[zs, :n] = Bc @ Cm[i]
        A[zs, zs] = Ac
    A[:n, :n] = Ad
    if delay == 0:
        # Plant input: the other bridge's command, and w at the cut.
        other = 1 - cut
        A[:n, :] += np.outer(Bd[:, other], Uc[other])
        B[:n, 0] = Bd[:, cut]
        C = Uc[cut:cut + 1, :].copy()
    else:
        qs = n + 2 * nz
        A[qs:qs + 2, :] = Uc  # q[k+1] = u_c[k]
        other = 1 - cut
        A[:n, qs + other] += Bd[:, other]
        B[:n, 0] = Bd[:, cut]
        C = np.zeros((1, N))
        C[0, qs + cut] = 1.0
    return LoopSystem(A=A, B=B, C=C, D=0.0, Ts=p.Ts)


def closed_loop_with_gain(loop: LoopSystem, k: float = 1.0) -> FloatArray:
    """Closed-loop system matrix with the broken loop closed through gain k: w = k r."""
    if loop.D != 0.0:
        raise ValueError("loop with direct feedthrough not supported")
    return loop.A + k * (loop.B @ loop.C)


def closed_loop_matrix(Ad: FloatArray, Bd: FloatArray, p: ControllerParams,
                       delay: int = 0) -> FloatArray:
    """The discrete closed loop of the plant with both bridge controllers."""
    return closed_loop_with_gain(broken_loop(Ad, Bd, p, cut=0, delay=delay), 1.0)


def spectral_radius(M: FloatArray) -> float:
    """Largest eigenvalue magnitude of M."""
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def loop_frequency_response(loop: LoopSystem, omega: FloatArray) -> ComplexArray:
    """L(e^{j omega Ts}) = -(C (zI - A)^-1 B + D) at angular frequencies omega [rad/s]."""
    z = np.exp(1j * omega * loop.Ts)
    n = loop.A.shape[0]
    M = z[:, None, None] * np.eye(n)[None, :, :] - loop.A[None, :, :]
    rhs = np.broadcast_to(loop.B.astype(complex), (len(omega), n, 1))
    X = np.linalg.solve(M, rhs)
    G = np.asarray((loop.C[None, :, :] @ X)[:, 0, 0], dtype=np.complex128) + loop.D
    out: ComplexArray = -G
    return out


@dataclass(frozen=True)
class Margins:
    """Stability margins of a loop broken at one plant input.

    gm_upper: factor by which the loop gain may grow before instability [1] (inf: none).
    gm_lower: factor below which the loop gain may not drop [1] (0: none), from phase
        crossings where |L| > 1 (the open loop is unstable).
    pm_deg: smallest phase margin over all gain crossovers [deg].
    w_gc: gain crossover frequency of that phase margin [rad/s].
    w_pc_upper, w_pc_lower: phase crossover frequencies of gm_upper, gm_lower [rad/s]
        (nan if none).
    """

    gm_upper: float
    gm_lower: float
    pm_deg: float
    w_gc: float
    w_pc_upper: float
    w_pc_lower: float

    @property
    def gm_upper_db(self) -> float:
        """Upper gain margin [dB]."""
        return float(20.0 * np.log10(self.gm_upper)) if np.isfinite(self.gm_upper) else np.inf

    @property
    def gm_lower_db(self) -> float:
        """Lower gain margin [dB] (negative: the gain may drop by this much)."""
        return float(20.0 * np.log10(self.gm_lower)) if self.gm_lower > 0 else -np.inf


def margins_from_response(omega: FloatArray, L: ComplexArray) -> Margins:
    """Gain and phase margins from L on an increasing frequency grid omega [rad/s].

    Crossings are located by linear interpolation between grid points; the last grid
    point should be the Nyquist frequency, where L is real.
    """
    re, im, mag = L.real, L.imag, np.abs(L)
    gm_up, gm_lo = np.inf, 0.0
    w_up, w_lo = np.nan, np.nan
    # Phase crossings: Im L changes sign while Re L < 0.
    for k in range(len(omega) - 1):
        if im[k] == 0.0 or im[k] * im[k + 1] < 0.0:
            t = 0.0 if im[k] == 0.0 else im[k] / (im[k] - im[k + 1])
            r = re[k] + t * (re[k + 1] - re[k])
            if r >= 0.0:
                continue
            w = omega[k] + t * (omega[k + 1] - omega[k])
            g = 1.0 / -r
            if g > 1.0 and g < gm_up:
                gm_up, w_up = g, w
            elif g < 1.0 and g > gm_lo:
                gm_lo, w_lo = g, w
    if re[-1] < 0.0 and abs(im[-1]) <= 1e-9 * max(1.0, mag[-1]):
        g = 1.0 / -re[-1]
        if g > 1.0 and g < gm_up:
            gm_up, w_up = g, float(omega[-1])
        elif g < 1.0 and g > gm_lo:
            gm_lo, w_lo = g, float(omega[-1])
    # Gain crossovers: |L| crosses 1.
    pm, w_gc = np.inf, np.nan
    lm = np.log(mag)
    for k in range(len(omega) - 1):
        if lm[k] == 0.0 or lm[k] * lm[k + 1] < 0.0:
            t = 0.0 if lm[k] == 0.0 else lm[k] / (lm[k] - lm[k + 1])
            Lc = L[k] + t * (L[k + 1] - L[k])
            phase = float(np.degrees(np.angle(Lc)))
            m_deg = 180.0 - abs(phase)
            if m_deg < pm:
                pm, w_gc = m_deg, float(omega[k] + t * (omega[k + 1] - omega[k]))
    return Margins(gm_upper=float(gm_up), gm_lower=float(gm_lo), pm_deg=float(pm),
                   w_gc=float(w_gc), w_pc_upper=float(w_up), w_pc_lower=float(w_lo))


def frequency_grid(Ts: float, n: int = 4000, w_min: float = 1e-2) -> FloatArray:
    """Log-spaced angular frequencies from w_min to the Nyquist frequency pi/Ts [rad/s]."""
    g: FloatArray = np.logspace(np.log10(w_min), np.log10(np.pi / Ts), n)
    g[-1] = np.pi / Ts
    return g


def loop_margins(Ad: FloatArray, Bd: FloatArray, p: ControllerParams, cut: int,
                 delay: int = 0, n: int = 4000) -> Margins:
    """Margins of the loop broken at plant input ``cut`` (0: tau_f, 1: tau_r)."""
    loop = broken_loop(Ad, Bd, p, cut, delay)
    w = frequency_grid(p.Ts, n)
    return margins_from_response(w, loop_frequency_response(loop, w))


@dataclass(frozen=True)
class SweepResult:
    """Closed-loop eigenvalues over a grid of roller speeds.

    v_R: roller speeds [m/s]; eigenvalues: one row of discrete closed-loop eigenvalues
    per speed (sorted by decreasing magnitude); radius: largest magnitude per speed;
    s_equiv: the dominant eigenvalue mapped to continuous time, ln(z)/Ts [1/s].
    """

    v_R: FloatArray
    eigenvalues: ComplexArray
    radius: FloatArray
    s_equiv: ComplexArray
    delay: int

    @property
    def stable(self) -> bool:
        """True when every closed loop on the grid is asymptotically stable."""
        return bool(np.all(self.radius < 1.0))


def stability_sweep(ss: StateSpaceFn, p: ControllerParams, v_R: Sequence[float] | FloatArray,
                    delay: int = 0) -> SweepResult:
    """Discrete closed-loop eigenvalues (ZOH plant and controller) for each v_R [m/s]."""
    vs = np.asarray(v_R, dtype=float)
    rows = []
    for v in vs:
        A, B = ss(float(v))
        Ad, Bd = discretise_zoh(A, B, p.Ts)
        ev = np.linalg.eigvals(closed_loop_matrix(Ad, Bd, p, delay))
        rows.append(ev[np.argsort(-np.abs(ev), kind="stable")])
    eig = np.array(rows)
    radius = np.abs(eig[:, 0])
    s_eq = np.log(eig[:, 0].astype(complex)) / p.Ts
    return SweepResult(v_R=vs, eigenvalues=eig, radius=radius, s_equiv=s_eq, delay=delay)


@dataclass(frozen=True)
class StepResponse:
    """A lateral step of both bridges' reference on the ZOH-discretised linear plant.

    t [s]; y_ref, y_f, y_r [m]; psi_f, psi_r [rad]; tau_f, tau_r [N m]; saturated: any
    torque sample at the limit; settling_time: last time either y_i is outside 5 % of
    the step (nan if it never settles within the run) [s]; overshoot: largest excess of
    y_i over the step, relative to the step [1].
    """

    t: FloatArray
    y_ref: FloatArray
    y_f: FloatArray
    y_r: FloatArray
    psi_f: FloatArray
    psi_r: FloatArray
    tau_f: FloatArray
    tau_r: FloatArray
    saturated: bool
    settling_time: float
    overshoot: float


def step_response(ss: StateSpaceFn, p: ControllerParams, v_R: float, step_y: float = 0.002,
                  duration: float = 1.0, t_step: float = 0.01) -> StepResponse:
    """Response to a lateral reference step of ``step_y`` [m] at ``t_step`` [s].

    Uses control.cascade.step (saturation, anti-windup and all) on the exact ZOH
    discretisation of the linear plant at v_R [m/s]. The controller is enabled from
    the first sample with the full torque limit p.tau_max, with the plant at rest and
    y_ref = 0 until t_step (so the bumpless enable does not absorb the step); the run
    lasts ``duration`` [s] after the step. Times in the result start at 0 = first sample.
    """
    if t_step <= 0.0:
        raise ValueError(f"t_step must follow the enable, got {t_step} s")
    A, B = ss(v_R)
    Ad, Bd = discretise_zoh(A, B, p.Ts)
    n = round((t_step + duration) / p.Ts) + 1
    x = np.zeros(N_STATES)
    s: CascadeState = RESET_STATE
    out = np.zeros((n, 8))
    sat = False
    for k in range(n):
        t = k * p.Ts
        r = step_y if t >= t_step - 1e-12 else 0.0
        meas = LaserMeasurement(float(x[0]), float(x[2]), float(x[1]), float(x[3]))
        s, o = step(p, s, meas, LateralReference(r, r), p.tau_max, True)
        sat = sat or o.front.saturated or o.rear.saturated
        u = np.array([o.command.tau_f, o.command.tau_r])
        out[k] = (t, r, x[0], x[1], x[2], x[3], u[0], u[1])
        x = Ad @ x + Bd @ u
    t_arr = out[:, 0]
    after = t_arr >= t_step - 1e-12
    band = 0.05 * abs(step_y)
    err = np.maximum(np.abs(out[:, 2] - step_y), np.abs(out[:, 3] - step_y))
    outside = np.nonzero(after & (err > band))[0]
    if len(outside) == 0:
        settle = 0.0
    elif outside[-1] == n - 1:
        settle = float("nan")
    else:
        settle = float(t_arr[outside[-1] + 1] - t_step)
    over = float(max(np.max(out[after, 2]), np.max(out[after, 3])) - step_y) / abs(step_y)
    return StepResponse(t=t_arr, y_ref=out[:, 1], y_f=out[:, 2], y_r=out[:, 3],
                        psi_f=out[:, 4], psi_r=out[:, 5], tau_f=out[:, 6], tau_r=out[:, 7],
                        saturated=sat, settling_time=settle, overshoot=max(over, 0.0))


@dataclass(frozen=True)
class DesignReport:
    """What `rig design` prints: stability over v_R and margins at chosen speeds."""

    sweep: SweepResult
    margins: dict[float, tuple[Margins, Margins]]
    steps: dict[float, StepResponse]

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary."""
        return {
            "stable": self.sweep.stable,
            "delay_samples": self.sweep.delay,
            "v_R": self.sweep.v_R.tolist(),
            "spectral_radius": self.sweep.radius.tolist(),
            "margins": {
                str(v): {
                    name: {
                        "gm_upper": m.gm_upper, "gm_upper_db": m.gm_upper_db,
                        "gm_lower": m.gm_lower, "gm_lower_db": m.gm_lower_db,
                        "pm_deg": m.pm_deg, "w_gc": m.w_gc,
                    }
                    for name, m in zip(("tau_f", "tau_r"), pair, strict=True)
                }
                for v, pair in self.margins.items()
            },
            "steps": {
                str(v): {"saturated": r.saturated, "settling_time": r.settling_time,
                         "overshoot": r.overshoot}
                for v, r in self.steps.items()
            },
        }


DEFAULT_V_GRID: FloatArray = np.round(np.arange(0.5, 10.0 + 1e-9, 0.1), 10)
"""The operating range checked by default: 0.5 to 10 m/s in steps of 0.1 m/s."""
MARGIN_SPEEDS = (2.0, 6.0)
"""Roller speeds of the margins and of the paper's step responses (Figures 8, 9) [m/s]."""


def design_report(ss: StateSpaceFn, p: ControllerParams,
                  v_R: Sequence[float] | FloatArray = DEFAULT_V_GRID,
                  margin_speeds: Sequence[float] = MARGIN_SPEEDS, delay: int = 0,
                  step_y: float = 0.002) -> DesignReport:
    """Stability sweep, margins (both cuts) and 2 mm step responses for the given gains."""
    sweep = stability_sweep(ss, p, v_R, delay)
    mg: dict[float, tuple[Margins, Margins]] = {}
    steps: dict[float, StepResponse] = {}
    for v in margin_speeds:
        A, B = ss(float(v))
        Ad, Bd = discretise_zoh(A, B, p.Ts)
        mg[float(v)] = (loop_margins(Ad, Bd, p, 0, delay), loop_margins(Ad, Bd, p, 1, delay))
        steps[float(v)] = step_response(ss, p, float(v), step_y)
    return DesignReport(sweep=sweep, margins=mg, steps=steps)


ROBUST_CASES: tuple[tuple[float, int], ...] = ((1.0, 0), (0.5, 0), (2.0, 0), (1.0, 1))
"""(torque gain factor, delay samples) cases a tuning must keep stable: the nominal loop,
the actuator gain halved and doubled (+-6 dB on both torques at once), and one sample
of actuation delay."""


def worst_decay_rate(mats: Sequence[tuple[FloatArray, FloatArray]], p: ControllerParams,
                     cases: Sequence[tuple[float, int]] = ROBUST_CASES) -> float:
    """Largest continuous-equivalent real part ln|z|/Ts [1/s] of any closed-loop eigenvalue.

    Taken over the discretised plants ``mats`` (Ad, Bd) and the robustness ``cases``;
    negative means every case is stable, and the more negative the faster the slowest mode.
    """
    worst = -np.inf
    for Ad, Bd in mats:
        for gain, delay in cases:
            r = spectral_radius(closed_loop_matrix(Ad, gain * Bd, p, delay))
            worst = max(worst, float(np.log(max(r, 1e-300)) / p.Ts))
    return worst


def step_itae(ss: StateSpaceFn, p: ControllerParams, speeds: Sequence[float] = MARGIN_SPEEDS,
              step_y: float = 0.002, duration: float = 1.0) -> float:
    """Sum over ``speeds`` of the ITAE of the 2 mm step: integral of t |e|/step dt [s^2].

    e is the worse of the two bridges' tracking errors, from :func:`step_response`
    (saturating controller, ZOH linear plant).
    """
    total = 0.0
    for v in speeds:
        r = step_response(ss, p, float(v), step_y, duration)
        e = np.maximum(np.abs(r.y_f - step_y), np.abs(r.y_r - step_y)) / abs(step_y)
        total += float(np.sum(r.t * e) * p.Ts)
    return total


def tune(ss: StateSpaceFn, start: ControllerParams, v_R: Sequence[float],
         starts: Sequence[Sequence[float]] = (), maxiter: int = 300,
         min_decay: float = 1.0, min_pm_deg: float = 35.0,
         min_gm_db: float = 9.0) -> tuple[ControllerParams, float]:
    """Choose Kp_y, Ki_y, Kp_psi, Kd_psi: the fastest 2 mm steps that stay robustly stable.

    Minimises :func:`step_itae` at 2 and 6 m/s (Figures 8 and 9) subject to every
    closed loop on the v_R grid decaying at least at ``min_decay`` [1/s] in every
    :data:`ROBUST_CASES` case (torque gain x0.5 and x2, one sample of delay), with a
    penalty where the phase margin at 2 or 6 m/s falls below ``min_pm_deg`` [deg] or
    the upper gain margin below ``min_gm_db`` [dB] (loop broken at tau_f), by
    Nelder-Mead on the logarithms of the four gains from ``start``'s gains and from
    each extra start point (Kp_y, Ki_y, Kp_psi, Kd_psi). T_f, the limits and f_s stay as
    in ``start``. Returns the best parameters and their ITAE [s^2]. This is how
    config/control.toml was designed (docs/control-design.md); it is not run at start-up.
    """
    from scipy.optimize import minimize

    mats = [discretise_zoh(*ss(float(v)), start.Ts) for v in v_R]

    def params(x: FloatArray) -> ControllerParams:
        g = np.exp(x)
        return start.replace(Kp_y=float(g[0]), Ki_y=float(g[1]), Kp_psi=float(g[2]),
                             Kd_psi=float(g[3]))

    margin_mats = [discretise_zoh(*ss(float(v)), start.Ts) for v in MARGIN_SPEEDS]

    def cost(x: FloatArray) -> float:
        p = params(x)
        worst = worst_decay_rate(mats, p)
        if worst > -min_decay:
            return 1e3 + 100.0 * (worst + min_decay)
        penalty = 0.0
        for Ad, Bd in margin_mats:
            m = loop_margins(Ad, Bd, p, 0, 0, n=1000)
            penalty += max(0.0, min_pm_deg - m.pm_deg) / 10.0
            penalty += max(0.0, min_gm_db - m.gm_upper_db) / 3.0
        return step_itae(ss, p) + penalty

    points = [(start.Kp_y, start.Ki_y, start.Kp_psi, max(start.Kd_psi, 1e-6)), *starts]
    best_x, best_f = None, np.inf
    for pt in points:
        res = minimize(cost, np.log(np.asarray(pt, dtype=float)), method="Nelder-Mead",
                       options={"maxiter": maxiter, "xatol": 1e-2, "fatol": 1e-4})
        if res.fun < best_f:
            best_x, best_f = res.x, float(res.fun)
    if best_x is None:
        raise ValueError("no start point")
    return params(best_x), best_f
