"""control/cascade.py's step and step_bridge against the implementation they replaced.

The hot path builds its frozen result objects without their generated __init__ (the
speed-up of issue 6). That must not change a single output bit: every float, every
flag and every type of the state and output must equal what the straightforward
implementation below (the one before the speed-up, kept verbatim) computes, over
random input sequences that visit every branch: NaN and infinite inputs, disabled
and re-enabled samples, torque limits below zero, zero, inside and above tau_max, a
lateral error of exactly zero, both saturations, anti-windup off, T_f = 0, Kd = Ki = 0.
A digest of one such sequence, recorded with the old implementation, is checked too,
so that both implementations cannot drift together.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import random
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from roller_rig.control.cascade import (
    RESET_BRIDGE,
    RESET_STATE,
    BridgeOutput,
    BridgeState,
    CascadeOutput,
    CascadeState,
    ControllerParams,
    load_controller_params,
    step,
    step_bridge,
)
from roller_rig.rig.signals import LaserMeasurement, LateralReference, TorqueCommand


def _reference_bridge(
    p: ControllerParams,
    s: BridgeState,
    y: float,
    psi: float,
    y_ref: float,
    torque_limit: float,
    enabled: bool,
) -> tuple[BridgeState, BridgeOutput]:
    """control/cascade.py step_bridge as of commit 751cb7f (before the speed-up)."""
    check = y + psi + y_ref + torque_limit
    if check - check != 0.0:  # a NaN or an infinity among the inputs
        return (
            BridgeState(s.integrator, s.psi_prev, s.derivative, False, s.primed),
            BridgeOutput(0.0, False, False, 0.0, 0.0, 0.0, s.integrator, s.derivative, False),
        )
    d = p.filter_a * s.derivative + p.filter_b * (psi - s.psi_prev) if s.primed else 0.0
    e_y = y_ref - y
    ref_max = p.psi_ref_max
    if not enabled or not s.enabled:
        integ = psi + p.kd_over_kp * d - p.Kp_y * e_y
        if integ > ref_max:
            integ = ref_max
        elif integ < -ref_max:
            integ = -ref_max
        if not enabled:
            return (
                BridgeState(integ, psi, d, False, True),
                BridgeOutput(0.0, False, False, e_y, 0.0, 0.0, integ, d, True),
            )
    else:
        integ = s.integrator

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
        BridgeState(integ_next, psi, d, True, True),
        BridgeOutput(tau, tau_dir != 0, ref_dir != 0, e_y, psi_ref, e_psi, integ, d, True),
    )


def _reference_step(
    p: ControllerParams,
    s: CascadeState,
    measurement: LaserMeasurement,
    reference: LateralReference,
    torque_limit: float,
    enabled: bool,
) -> tuple[CascadeState, CascadeOutput]:
    """control/cascade.py step as of commit 751cb7f (before the speed-up)."""
    sf, of = _reference_bridge(
        p, s.front, measurement.y_f, measurement.psi_f, reference.y_ref_f, torque_limit, enabled
    )
    sr, orr = _reference_bridge(
        p, s.rear, measurement.y_r, measurement.psi_r, reference.y_ref_r, torque_limit, enabled
    )
    return CascadeState(sf, sr), CascadeOutput(TorqueCommand(of.tau, orr.tau), of, orr)


def _tokens(obj: Any) -> list[str]:
    """Every leaf of a result, exactly: type name and float.hex (NaN, -0.0 included)."""
    if dataclasses.is_dataclass(obj):
        out = [type(obj).__qualname__]
        for f in dataclasses.fields(obj):
            out += _tokens(getattr(obj, f.name))
        return out
    if isinstance(obj, float):
        return ["float", "nan" if math.isnan(obj) else obj.hex()]
    return [type(obj).__name__, repr(obj)]


DEFAULT = load_controller_params()
PARAMS = [
    DEFAULT,
    ControllerParams(
        Kp_y=8.0,
        Ki_y=30.0,
        Kp_psi=400.0,
        Kd_psi=2.0,
        T_f=0.002,
        psi_ref_max=0.01,
        tau_max=1.5,
        f_s=1000.0,
    ),
    DEFAULT.replace(anti_windup=False),
    DEFAULT.replace(T_f=0.0, Kd_psi=0.0),
    DEFAULT.replace(Ki_y=0.0, f_s=2500.0, psi_ref_max=0.002),
]


def _value(rng: random.Random, scale: float) -> float:
    r = rng.random()
    if r < 0.02:
        return rng.choice([math.nan, math.inf, -math.inf])
    if r < 0.07:
        return rng.choice([0.0, -0.0])
    if r < 0.15:
        return rng.uniform(-20.0, 20.0) * scale  # far into saturation
    if r < 0.55:
        return rng.uniform(-0.05, 0.05) * scale  # mostly unsaturated
    return rng.uniform(-1.0, 1.0) * scale


def _sequence(seed: int, n: int) -> list[tuple[LaserMeasurement, LateralReference, float, bool]]:
    rng = random.Random(seed)
    enabled = False
    smooth = False
    y_f = psi_f = y_r = psi_r = 0.0
    seq = []
    for _ in range(n):
        if rng.random() < 0.03:
            enabled = not enabled
        if rng.random() < 0.02:
            smooth = not smooth
        if smooth:  # a slow random walk: the unsaturated, linear regime
            y_f = _walk(y_f, rng, 2e-6)
            psi_f = _walk(psi_f, rng, 1e-6)
            y_r = _walk(y_r, rng, 2e-6)
            psi_r = _walk(psi_r, rng, 1e-6)
        else:
            y_f, psi_f = _value(rng, 0.003), _value(rng, 0.01)
            y_r, psi_r = _value(rng, 0.003), _value(rng, 0.01)
        # A lateral error of exactly zero now and then (the integrator's hold branch).
        near = 2e-4 if smooth else 0.0
        ref_f = y_f if rng.random() < 0.05 else _near(y_f, rng, near) or _value(rng, 0.003)
        ref_r = y_r if rng.random() < 0.05 else _near(y_r, rng, near) or _value(rng, 0.003)
        meas = LaserMeasurement(y_f, psi_f, y_r, psi_r)
        lim = rng.choice([-1.0, 0.0, 0.3, 2.0, 5.0, 7.0, rng.uniform(-1.0, 8.0)])
        seq.append((meas, LateralReference(ref_f, ref_r), lim, enabled))
    return seq


def _near(x: float, rng: random.Random, by: float) -> float:
    """A reference ``by`` or less from x (0.0, i.e. none, when by is 0)."""
    return x + rng.uniform(-by, by) if by else 0.0


def _walk(x: float, rng: random.Random, step: float) -> float:
    return rng.uniform(-step, step) if x != x or abs(x) > 0.05 else x + rng.uniform(-step, step)


def _digest(stepper: Any, seed: int, n: int) -> str:
    h = hashlib.sha256()
    for p in PARAMS:
        s = RESET_STATE
        for meas, ref, lim, en in _sequence(seed, n):
            s, out = stepper(p, s, meas, ref, lim, en)
            h.update(" ".join(_tokens(s) + _tokens(out)).encode())
    return h.hexdigest()


RECORDED_DIGEST = "bec15daa02ec2a361e2500ffb63f603c4f160c2e5b1ff1794f116902d1d1f05b"
"""_digest(_reference_step, 2026, 4000) computed with the old implementation."""


def test_reference_implementation_matches_the_recorded_digest() -> None:
    assert _digest(_reference_step, 2026, 4000) == RECORDED_DIGEST


def test_step_matches_the_recorded_digest() -> None:
    assert _digest(step, 2026, 4000) == RECORDED_DIGEST


def test_step_equals_the_reference_sample_by_sample() -> None:
    for seed in range(3):
        for p in PARAMS:
            s = r = RESET_STATE
            for k, (meas, ref, lim, en) in enumerate(_sequence(seed, 1500)):
                s, out = step(p, s, meas, ref, lim, en)
                r, want = _reference_step(p, r, meas, ref, lim, en)
                assert _tokens(s) == _tokens(r), (seed, p, k)
                assert _tokens(out) == _tokens(want), (seed, p, k)
                assert s == r and out == want
                assert type(s.front) is BridgeState and type(out.front) is BridgeOutput
                assert type(out.command) is TorqueCommand


value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-0.05, max_value=0.05),
    st.sampled_from([0.0, -0.0, 1e-300, 5.0, -5.0]),
)
limit = st.one_of(
    st.floats(allow_nan=True),
    st.sampled_from([0.0, -0.0, 1.5, 5.0]),
    st.integers(min_value=-2, max_value=8),
)


@settings(max_examples=400, deadline=None)
@given(
    st.lists(st.tuples(value, value, value, limit, st.booleans()), min_size=1, max_size=20),
    st.sampled_from(range(len(PARAMS))),
    st.builds(BridgeState, value, value, value, st.booleans(), st.booleans()),
)
def test_step_bridge_equals_the_reference(
    seq: list[tuple[float, float, float, float, bool]], which: int, start: BridgeState
) -> None:
    p = PARAMS[which]
    s = r = start
    for y, psi, y_ref, lim, en in seq:
        s, out = step_bridge(p, s, y, psi, y_ref, lim, en)
        r, want = _reference_bridge(p, r, y, psi, y_ref, lim, en)
        assert _tokens(s) == _tokens(r)
        assert _tokens(out) == _tokens(want)


def test_reset_bridge_is_unchanged() -> None:
    assert _tokens(RESET_BRIDGE) == _tokens(BridgeState(0.0, 0.0, 0.0, False, False))
