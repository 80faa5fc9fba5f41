"""The track-guidance controller: a cascade per axle bridge (paper, section 2).

Each axle bridge i = f, r has its own controller; both are parameterised identically
by one :class:`ControllerParams`:

* outer PI loop on the lateral displacement: ``e_y = y_ref - y_i`` gives the yaw
  reference ``psi_ref = Kp_y e_y + I`` (I the integrator state, in rad), limited to
  ``+-psi_ref_max``;
* inner PD loop on the yaw angle: ``e_psi = psi_ref - psi_i`` gives the control torque
  ``tau_i = Kp_psi e_psi - Kd_psi D`` where D is the low-pass filtered derivative of the
  *measured* yaw angle (derivative on the measurement: a reference step gives no kick);
* the torque saturated at the actuator limit ``min(torque_limit, tau_max)``; the limit
  is an input every cycle because the safety state machine ramps it on enable. The
  paper models this limitation as part of the controller (section 3).

Sign convention (checked on the linear model of eq. 13, see docs/control-design.md
and tests/test_controller.py): the right wheel of bridge i gets +tau_i and the left
-tau_i. A positive tau_i turns the bridge to positive yaw (dpsi_i > 0), and a positive
yaw angle makes the rolling bridge run towards positive y_i (dy_i ~ v_R psi_i / zeta).
Hence all four gains are positive: a positive lateral error asks for a positive yaw
angle, which asks for a positive torque, which moves y_i towards y_ref.

Discrete time, sample period ``Ts = 1 / f_s``. Per sample k, with no computation delay:

    D[k]      = a D[k-1] + b (psi[k] - psi[k-1])     a = T_f/(T_f+Ts), b = 1/(T_f+Ts)
    psi_ref[k]= sat(Kp_y e_y[k] + I[k], psi_ref_max)
    tau[k]    = sat(Kp_psi (psi_ref[k] - psi[k]) - Kd_psi D[k], limit[k])
    I[k+1]    = I[k] + Ki_y Ts e_y[k]     (unless held by the anti-windup, below)

The derivative filter is the backward-Euler discretisation of ``D = s/(T_f s + 1) psi``;
it is stable for every T_f >= 0 (T_f = 0 is the plain backward difference).

Anti-windup: conditional integration (clamping). The integrator is held, not
integrated, in a sample where the yaw reference or the torque is saturated in the
direction in which e_y drives it (with positive gains, e_y > 0 drives both upwards),
and it is clamped to ``+-psi_ref_max`` (an integrator beyond the reference limit can
only wind up). Chosen over back-calculation because it needs no extra tracking gain,
it treats both saturations of the cascade (psi_ref and tau) with one rule, and its
effect is exact and easy to test: in a saturated sample the integrator does not move.
``anti_windup = false`` switches it off (plain integration), for comparison only.

Enable and disable are bumpless: while disabled the output is exactly zero, the
derivative filter keeps running on the measurement and the integrator tracks the
value that would make the unsaturated torque zero; in the first enabled sample the
integrator is set from the current measurement so that the first torque is zero (up
to rounding) whenever the needed psi_ref lies within its limit.

Everything the controller remembers is in the frozen :class:`BridgeState`; a step is a
pure function of (params, state, inputs), deterministic bit for bit, so a run can be
reset, inspected, logged and replayed. The step uses plain Python floats only (no
numpy, no allocation beyond the result objects, no I/O): it is on the hot path. It
never raises: a non-finite input gives zero torque and ``valid = False``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml
from roller_rig.rig.signals import LaserMeasurement, LateralReference, TorqueCommand

DEFAULT_CONFIG = CONFIG_DIR / "control.toml"
"""The controller's default configuration file (table ``[controller]``)."""


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Gains and limits of one axle-bridge controller (both bridges use the same).

    Kp_y: outer-loop proportional gain [rad/m] (yaw reference per metre of lateral error).
    Ki_y: outer-loop integral gain [rad/(m s)].
    Kp_psi: inner-loop proportional gain [N m/rad].
    Kd_psi: inner-loop derivative gain [N m s/rad], on the measured yaw rate.
    T_f: time constant of the derivative's first-order low-pass filter [s].
    psi_ref_max: limit of the yaw reference |psi_ref| [rad].
    tau_max: actuator torque limit per bridge |tau_i| [N m]; the per-cycle torque limit
        input is clipped to it.
    f_s: sample rate of the discrete controller [Hz]; Ts = 1/f_s.
    anti_windup: conditional integration on (true) or plain integration (false).
    """

    Kp_y: float = bounded(gt=0.0, lt=1e4, unit="rad/m")
    Ki_y: float = bounded(ge=0.0, lt=1e6, unit="rad/(m s)")
    Kp_psi: float = bounded(gt=0.0, lt=1e6, unit="N m/rad")
    Kd_psi: float = bounded(ge=0.0, lt=1e4, unit="N m s/rad")
    T_f: float = bounded(ge=0.0, le=1.0, unit="s")
    psi_ref_max: float = bounded(gt=0.0, le=0.2, unit="rad")
    tau_max: float = bounded(gt=0.0, le=20.0, unit="N m")  # CAN frame range (config/rig.dbc)
    f_s: float = bounded(ge=10.0, le=100_000.0, unit="Hz")
    anti_windup: bool = bounded(default=True)

    # Derived once, used by the hot path.
    Ts: float = field(init=False, repr=False)
    """Sample period [s]."""
    filter_a: float = field(init=False, repr=False)
    """Derivative filter pole T_f/(T_f+Ts) [1]."""
    filter_b: float = field(init=False, repr=False)
    """Derivative filter gain 1/(T_f+Ts) [1/s]."""
    ki_ts: float = field(init=False, repr=False)
    """Integrator increment per metre of error and sample, Ki_y*Ts [rad/m]."""
    kd_over_kp: float = field(init=False, repr=False)
    """Kd_psi/Kp_psi [s], used for the bumpless integrator initialisation."""

    def __post_init__(self) -> None:
        ts = 1.0 / self.f_s
        object.__setattr__(self, "Ts", ts)
        object.__setattr__(self, "filter_a", self.T_f / (self.T_f + ts))
        object.__setattr__(self, "filter_b", 1.0 / (self.T_f + ts))
        object.__setattr__(self, "ki_ts", self.Ki_y * ts)
        object.__setattr__(self, "kd_over_kp", self.Kd_psi / self.Kp_psi)

    def replace(self, **changes: float | bool) -> ControllerParams:
        """A copy with some of the configured fields changed (derived ones recomputed)."""
        names = (
            "Kp_y",
            "Ki_y",
            "Kp_psi",
            "Kd_psi",
            "T_f",
            "psi_ref_max",
            "tau_max",
            "f_s",
            "anti_windup",
        )
        unknown = set(changes) - set(names)
        if unknown:
            raise TypeError(f"unknown controller parameter(s): {', '.join(sorted(unknown))}")
        values = {n: changes.get(n, getattr(self, n)) for n in names}
        return ControllerParams(**values)


def load_controller_params(path: str | Path | None = None) -> ControllerParams:
    """Load :class:`ControllerParams` from the ``[controller]`` table of a TOML file.

    ``path`` defaults to config/control.toml. Unknown, missing or out-of-range keys raise
    :class:`rig.errors.ConfigError` naming the key and the file.
    """
    p = Path(path) if path is not None else DEFAULT_CONFIG
    doc = load_toml(p)
    return params_from_document(doc, str(p))


def params_from_document(doc: dict[str, object], where: str) -> ControllerParams:
    """Build :class:`ControllerParams` from an already loaded (and overridden) document."""
    from roller_rig.rig.errors import ConfigError

    unknown = sorted(set(doc) - {"controller"})
    if unknown:
        raise ConfigError(
            f"{where}: unknown table(s) {', '.join(map(repr, unknown))}; expected [controller]"
        )
    if "controller" not in doc:
        raise ConfigError(f"{where}: missing table [controller]")
    table = doc["controller"]
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [controller] must be a table")
    return from_table(ControllerParams, table, f"{where} [controller]")


class BridgeState(NamedTuple):
    """Everything one bridge controller remembers between samples.

    The controller's state and outputs are NamedTuples, immutable like the frozen
    dataclasses of the parameters and signals but built at tuple speed: a frozen
    dataclass of nine fields takes 2.9 us to construct on this machine's Python 3.11,
    a NamedTuple 0.8 us, and the step builds four per cycle (BENCHMARKS.md, "Controller
    and codec").

    integrator: I, the outer loop's integral part of psi_ref [rad].
    psi_prev: the yaw angle measured in the previous sample [rad].
    derivative: D, the filtered yaw rate of the previous sample [rad/s].
    enabled: whether the previous sample was enabled (for the bumpless enable).
    primed: whether psi_prev holds a measurement (false after a reset: the first sample
        then starts the derivative filter at zero instead of differencing against 0).
    """

    integrator: float
    psi_prev: float
    derivative: float
    enabled: bool
    primed: bool


class BridgeOutput(NamedTuple):
    """The result of one bridge controller sample.

    tau: control torque tau_i [N m] (right wheel +tau, left wheel -tau); exactly zero when
        disabled or invalid.
    saturated: the unsaturated torque exceeded the limit and was clipped.
    ref_limited: the yaw reference was clipped to +-psi_ref_max.
    e_y: lateral error y_ref - y_i [m].
    psi_ref: yaw reference after its limit [rad].
    e_psi: yaw error psi_ref - psi_i [rad].
    integrator: integrator state used in this sample [rad].
    derivative: filtered yaw rate D of this sample [rad/s].
    valid: false when an input was NaN or infinite (torque then zero, state held).
    """

    tau: float
    saturated: bool
    ref_limited: bool
    e_y: float
    psi_ref: float
    e_psi: float
    integrator: float
    derivative: float
    valid: bool


RESET_BRIDGE = BridgeState(0.0, 0.0, 0.0, False, False)
"""The state of a bridge controller after a reset: disabled, nothing measured yet."""


BridgeSample = tuple[float, float, float, bool, bool, float, bool, bool, float, float, float, bool]
"""One bridge sample as a flat tuple (:func:`bridge_sample`): the next state's
integrator, psi_prev, derivative, enabled, primed, then the output's tau, saturated,
ref_limited, e_y, psi_ref, e_psi, valid (the output's integrator and derivative are the
state's integrator before this sample, or the bumpless one, and the next derivative)."""


def bridge_sample(
    p: ControllerParams,
    integrator: float,
    psi_prev: float,
    derivative: float,
    was_enabled: bool,
    primed: bool,
    y: float,
    psi: float,
    y_ref: float,
    torque_limit: float,
    enabled: bool,
) -> tuple[BridgeSample, float]:
    """The arithmetic of one bridge sample (:func:`step_bridge`, which every caller but
    the replay uses) on plain floats: the state as its five fields, the inputs as in
    :func:`step_bridge`. Returns the flat sample and the integrator used in it; one
    implementation of the control law, so the replay's re-run is the controller's
    bit for bit."""
    check = y + psi + y_ref + torque_limit
    if check - check != 0.0:  # a NaN or an infinity among the inputs
        return (
            (integrator, psi_prev, derivative, False, primed,
             0.0, False, False, 0.0, 0.0, 0.0, False),
            integrator,
        )
    # Derivative on the measurement, first-order low-pass (backward Euler).
    d = p.filter_a * derivative + p.filter_b * (psi - psi_prev) if primed else 0.0
    e_y = y_ref - y
    ref_max = p.psi_ref_max
    if not enabled or not was_enabled:
        # Integrator value that makes the unsaturated torque zero with this measurement.
        integ = psi + p.kd_over_kp * d - p.Kp_y * e_y
        if integ > ref_max:
            integ = ref_max
        elif integ < -ref_max:
            integ = -ref_max
        if not enabled:
            return (integ, psi, d, False, True, 0.0, False, False, e_y, 0.0, 0.0, True), integ
    else:
        integ = integrator

    lim = p.tau_max
    if torque_limit < lim:
        lim = torque_limit if torque_limit > 0.0 else 0.0

    v = p.Kp_y * e_y + integ
    if v > ref_max:
        psi_ref = ref_max
        ref_dir = 1
    elif v < -ref_max:
        psi_ref = -ref_max
        ref_dir = -1
    else:
        psi_ref = v
        ref_dir = 0
    e_psi = psi_ref - psi
    u = p.Kp_psi * e_psi - p.Kd_psi * d
    if u > lim:
        tau = lim
        tau_dir = 1
    elif u < -lim:
        tau = -lim
        tau_dir = -1
    else:
        tau = u
        tau_dir = 0

    if p.anti_windup:
        # Conditional integration: hold where e_y drives a saturated quantity further.
        if e_y > 0.0:
            hold = ref_dir > 0 or tau_dir > 0
        elif e_y < 0.0:
            hold = ref_dir < 0 or tau_dir < 0
        else:
            hold = True
        if hold:
            integ_next = integ
        else:
            integ_next = integ + p.ki_ts * e_y
            if integ_next > ref_max:
                integ_next = ref_max
            elif integ_next < -ref_max:
                integ_next = -ref_max
    else:
        integ_next = integ + p.ki_ts * e_y

    return (
        (integ_next, psi, d, True, True,
         tau, tau_dir != 0, ref_dir != 0, e_y, psi_ref, e_psi, True),
        integ,
    )


def step_bridge(
    p: ControllerParams,
    s: BridgeState,
    y: float,
    psi: float,
    y_ref: float,
    torque_limit: float,
    enabled: bool,
) -> tuple[BridgeState, BridgeOutput]:
    """One sample of one axle-bridge controller; a pure function.

    y, psi: measured lateral displacement [m] and yaw angle [rad] of the bridge.
    y_ref: desired lateral displacement [m].
    torque_limit: the torque limit for this sample [N m] (clipped to [0, p.tau_max]).
    enabled: false gives exactly zero torque while the state tracks (bumpless).
    Returns the state for the next sample and this sample's output.
    """
    (i_next, psi_prev, d, en, primed, tau, sat, lim, e_y, psi_ref, e_psi, valid), integ = (
        bridge_sample(p, *s, y, psi, y_ref, torque_limit, enabled)
    )
    return (
        BridgeState(i_next, psi_prev, d, en, primed),
        BridgeOutput(tau, sat, lim, e_y, psi_ref, e_psi, integ, d, valid),
    )


class CascadeState(NamedTuple):
    """The state of both bridge controllers: front (leading) and rear (trailing)."""

    front: BridgeState
    rear: BridgeState


class CascadeOutput(NamedTuple):
    """One sample's result for the rig: the torque command and each bridge's internals."""

    command: TorqueCommand
    front: BridgeOutput
    rear: BridgeOutput


RESET_STATE = CascadeState(RESET_BRIDGE, RESET_BRIDGE)
"""Both controllers reset: disabled, integrators zero, nothing measured yet."""


def reset_state() -> CascadeState:
    """The reset state of both bridge controllers (same as :data:`RESET_STATE`)."""
    return RESET_STATE


def step(
    p: ControllerParams,
    s: CascadeState,
    measurement: LaserMeasurement,
    reference: LateralReference,
    torque_limit: float,
    enabled: bool,
) -> tuple[CascadeState, CascadeOutput]:
    """One sample of the track-guidance controller of both bridges; a pure function.

    The front controller sees (y_f, psi_f, y_ref_f), the rear one (y_r, psi_r, y_ref_r);
    both use the same parameters, torque limit [N m] and enable flag. The result's
    ``command`` is the rig/signals.py :class:`TorqueCommand` (right wheel +tau_i, left
    wheel -tau_i).
    """
    sf, of = step_bridge(
        p, s.front, measurement.y_f, measurement.psi_f, reference.y_ref_f, torque_limit, enabled
    )
    sr, orr = step_bridge(
        p, s.rear, measurement.y_r, measurement.psi_r, reference.y_ref_r, torque_limit, enabled
    )
    return CascadeState(sf, sr), CascadeOutput(TorqueCommand(of.tau, orr.tau), of, orr)
