"""Tests of the track-guidance controller (control/cascade.py)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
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
from roller_rig.control.design import discretise_zoh, linear_plant
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.signals import LaserMeasurement, LateralReference, TorqueCommand

P = ControllerParams(Kp_y=8.0, Ki_y=30.0, Kp_psi=400.0, Kd_psi=2.0, T_f=0.002,
                     psi_ref_max=0.01, tau_max=1.5, f_s=1000.0)
"""Fixed test gains: the behaviour tested here must not depend on the tuning."""
AT_REST = BridgeState(0.0, 0.0, 0.0, True, True)
"""Enabled in the previous sample, at rest: no bumpless initialisation in the next one."""
AT_REST_BOTH = CascadeState(AT_REST, AT_REST)

finite = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False)
angles = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False)
limits = st.floats(min_value=-1.0, max_value=5.0, allow_nan=False)


def run(p: ControllerParams, ys: list[float], psis: list[float], y_ref: float,
        limit: float, enabled: list[bool]) -> tuple[list[float], BridgeState]:
    s = RESET_BRIDGE
    taus = []
    for y, psi, en in zip(ys, psis, enabled, strict=True):
        s, o = step_bridge(p, s, y, psi, y_ref, limit, en)
        taus.append(o.tau)
    return taus, s


# --- saturation -----------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(finite, angles, finite, limits), min_size=1, max_size=30))
def test_torque_never_beyond_limit_and_flag_set(seq: list[tuple[float, float, float, float]]
                                                ) -> None:
    s = RESET_BRIDGE
    for y, psi, y_ref, limit in seq:
        s, o = step_bridge(P, s, y, psi, y_ref, limit, True)
        lim = min(max(limit, 0.0), P.tau_max)
        assert abs(o.tau) <= lim
        # the flag is set exactly when the unsaturated torque was beyond the limit
        u = P.Kp_psi * o.e_psi - P.Kd_psi * o.derivative
        assert o.saturated == (abs(u) > lim)
        if o.saturated:
            assert abs(o.tau) == lim
        assert abs(o.psi_ref) <= P.psi_ref_max


def test_large_error_saturates_at_tau_max_and_at_reduced_limit() -> None:
    _, o = step_bridge(P, AT_REST, 0.0, 0.0, 0.002, 10.0, True)
    assert o.saturated and o.tau == P.tau_max and o.ref_limited
    _, o = step_bridge(P, AT_REST, 0.0, 0.0, -0.002, 0.3, True)
    assert o.saturated and o.tau == -0.3
    _, o = step_bridge(P, AT_REST, 0.0, 0.0, 0.002, -1.0, True)
    assert o.tau == 0.0  # a negative limit is treated as zero


# --- anti-windup ----------------------------------------------------------------------

def test_integrator_bounded_while_saturated_and_winds_up_without_anti_windup() -> None:
    """A plant stuck against the limit: the measurement stays, the error persists (10 s)."""
    n = 10_000
    ys, psis, en = [0.0] * n, [0.0] * n, [True] * n
    _, s_on = run(P, ys, psis, 0.002, 0.2, en)
    _, s_off = run(P.replace(anti_windup=False), ys, psis, 0.002, 0.2, en)
    assert abs(s_on.integrator) <= P.psi_ref_max
    # plain integration: Ki_y * e_y * t beyond the reference limit by far
    assert s_off.integrator > 50 * P.psi_ref_max


def _closed_loop_step(p: ControllerParams, v_R: float, n: int, limit: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Both bridges on the ZOH-discretised linear plant, 2 mm step, torque limit ``limit``."""
    ss = linear_plant()
    Ad, Bd = discretise_zoh(*ss(v_R), p.Ts)
    x = np.zeros(12)
    s = CascadeState(AT_REST, AT_REST)  # enabled at rest, then the step
    y = np.zeros(n)
    tau = np.zeros(n)
    ref = LateralReference(0.002, 0.002)
    for k in range(n):
        meas = LaserMeasurement(float(x[0]), float(x[2]), float(x[1]), float(x[3]))
        s, o = step(p, s, meas, ref, limit, True)
        y[k] = x[0]
        tau[k] = o.command.tau_f
        x = Ad @ x + Bd @ np.array([o.command.tau_f, o.command.tau_r])
    return y, tau


def test_anti_windup_recovers_without_large_overshoot() -> None:
    """With the designed gains and a torque limit low enough to saturate for long."""
    p = load_controller_params()
    limit = 2.5  # N m: half the configured 5 N m, so the step saturates for long
    n = 3000
    y_on, tau_on = _closed_loop_step(p, 2.0, n, limit)
    y_off, _ = _closed_loop_step(p.replace(anti_windup=False), 2.0, n, limit)
    assert np.mean(np.abs(tau_on) >= limit - 1e-12) > 0.02  # saturated for a while
    over_on = (y_on.max() - 0.002) / 0.002
    over_off = (y_off.max() - 0.002) / 0.002
    print(f"overshoot with anti-windup {over_on:.3f}, without {over_off:.3f}")
    assert over_on < 0.25
    assert over_off > over_on + 0.1
    assert abs(y_on[-1] - 0.002) < 0.05 * 0.002


# --- enable and disable ---------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, angles), min_size=2, max_size=20), finite,
       st.floats(min_value=-0.004, max_value=0.004))
def test_disabled_output_is_exactly_zero_and_state_tracks(
        seq: list[tuple[float, float]], y_ref: float, psi_noise: float) -> None:
    s = RESET_BRIDGE
    for y, psi in seq:
        s2, o = step_bridge(P, s, y, psi + psi_noise, y_ref, P.tau_max, False)
        assert o.tau == 0.0 and not o.saturated and o.valid
        assert s2.psi_prev == psi + psi_noise and s2.primed and not s2.enabled
        if s.primed:
            expect_d = P.filter_a * s.derivative + P.filter_b * (psi + psi_noise - s.psi_prev)
            assert s2.derivative == expect_d
        s = s2


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.001, 0.001), st.floats(-0.002, 0.002)), min_size=3,
                max_size=20), st.floats(-0.0005, 0.0005))
def test_enable_is_bumpless(seq: list[tuple[float, float]], y_ref: float) -> None:
    """The first enabled torque follows the last disabled one (zero) without a jump."""
    s = RESET_BRIDGE
    for y, psi in seq:
        s, _ = step_bridge(P, s, y, psi, y_ref, P.tau_max, False)
    y, psi = seq[-1]
    s, o = step_bridge(P, s, y, psi, y_ref, P.tau_max, True)
    # exact whenever the integrator and psi_ref that give zero torque lie within the limit
    needed_ref = psi + P.kd_over_kp * o.derivative
    needed_integ = needed_ref - P.Kp_y * (y_ref - y)
    assume(abs(needed_integ) < P.psi_ref_max and abs(needed_ref) < P.psi_ref_max)
    assert abs(o.tau) < 1e-12
    # the next sample (same measurement) moves only by the integrator increment and the
    # decay of the filtered derivative
    s, o2 = step_bridge(P, s, y, psi, y_ref, P.tau_max, True)
    bound = (P.Kp_psi * P.ki_ts * abs(y_ref - y)
             + P.Kd_psi * (1.0 - P.filter_a) * abs(o.derivative) + 1e-12)
    assert abs(o2.tau - o.tau) <= bound


def test_enable_without_bumpless_would_jump() -> None:
    """A concrete case: steady offset, then enable: the torque starts at zero."""
    s = RESET_BRIDGE
    for _ in range(50):
        s, _ = step_bridge(P, s, 0.0005, 0.001, 0.0, P.tau_max, False)
    s, o = step_bridge(P, s, 0.0005, 0.001, 0.0, P.tau_max, True)
    assert abs(o.tau) < 1e-12
    jump_if_reset = P.Kp_psi * (P.Kp_y * -0.0005 - 0.001)
    assert abs(jump_if_reset) > 0.5  # the jump the initialisation avoided [N m]


def test_disable_then_enable_again_is_bumpless() -> None:
    s = RESET_BRIDGE
    for k in range(100):
        s, o = step_bridge(P, s, 0.0002 * math.sin(k / 10), 0.0, 0.001, P.tau_max, True)
    s, o = step_bridge(P, s, 0.0003, 0.0001, 0.001, P.tau_max, False)
    assert o.tau == 0.0
    s, o = step_bridge(P, s, 0.0003, 0.0001, 0.001, P.tau_max, True)
    assert abs(o.tau) < 1e-12


# --- sign conventions -----------------------------------------------------------------

def test_positive_lateral_error_gives_positive_torque() -> None:
    _, o = step_bridge(P, AT_REST, 0.0, 0.0, 0.0001, P.tau_max, True)
    assert o.e_y > 0 and o.psi_ref > 0 and o.tau > 0


def test_both_bridges_wired_to_their_own_signals() -> None:
    meas = LaserMeasurement(y_f=0.0, psi_f=0.0, y_r=0.0, psi_r=0.0)
    _, out = step(P, AT_REST_BOTH, meas, LateralReference(0.0001, -0.0001), P.tau_max, True)
    assert out.command.tau_f > 0 > out.command.tau_r
    assert out.command.tau_f == out.front.tau and out.command.tau_r == out.rear.tau
    _, out = step(P, AT_REST_BOTH, LaserMeasurement(0.0, 0.0, 0.0, 0.001),
                  LateralReference(0.0, 0.0), P.tau_max, True)
    assert out.command.tau_f == 0.0 and out.command.tau_r < 0.0


def test_plant_input_convention_right_plus_left_minus() -> None:
    """The linear model: tau_i speeds the right wheel of bridge i up and the left down."""
    _, B = linear_plant()(2.0)
    assert B[8, 0] > 0 and B[9, 0] < 0 and B[10, 1] > 0 and B[11, 1] < 0
    assert B[8, 1] == 0 and B[10, 0] == 0


@pytest.mark.parametrize("v_R", [0.5, 2.0, 6.0, 10.0])
def test_positive_torque_turns_bridge_and_moves_it_to_positive_y(v_R: float) -> None:
    """Open loop, linear model: a small positive tau_f pulse gives dpsi_f > 0, then y_f > 0.

    This is why all the controller's gains are positive: a positive lateral error asks
    for a positive torque, which moves y towards the reference.
    """
    Ts = 1e-3
    Ad, Bd = discretise_zoh(*linear_plant()(v_R), Ts)
    x = np.zeros(12)
    psi, y = [], []
    for k in range(60):
        u = np.array([0.05 if k < 20 else 0.0, 0.0])
        x = Ad @ x + Bd @ u
        psi.append(x[2])
        y.append(x[0])
    assert psi[0] > 0 and x[6] != 0.0 and max(psi) > 0
    assert y[-1] > 0 and y[-1] > abs(x[1])  # the front bridge moved, the rear far less


# --- golden values ----------------------------------------------------------------------

G = ControllerParams(Kp_y=10.0, Ki_y=100.0, Kp_psi=1000.0, Kd_psi=10.0, T_f=0.001,
                     psi_ref_max=0.05, tau_max=20.0, f_s=1000.0)
"""Round gains for hand-computed samples: Ts = 1 ms, filter a = 0.5, b = 500 1/s,
Ki_y Ts = 0.1 rad/m, Kd_psi/Kp_psi = 0.01 s."""
NAN = math.nan
BridgeCase = tuple[BridgeState, tuple[float, float, float, float, bool], BridgeState,
                   BridgeOutput]
# From ENGAGED with y = 0, psi = 1 mrad, y_ref = 2 mm: d = 500 (0.001 - 0) = 0.5,
# psi_ref = 10 0.002 + 0.001 = 0.021, unsaturated tau = 1000 0.020 - 10 0.5 = 15.
ENGAGED = BridgeState(0.001, 0.0, 0.0, True, True)
ENGAGED_IN = (0.0, 0.001, 0.002)
ENGAGED_HELD = BridgeState(0.001, 0.001, 0.5, True, True)
"""ENGAGED's next state with the integrator held (a saturated torque)."""


def _engaged_out(tau: float, saturated: bool) -> BridgeOutput:
    return BridgeOutput(tau, saturated, False, 0.002, 0.021, 0.020, 0.001, 0.5, True)


GOLDEN: dict[str, BridgeCase] = {
    "unsaturated PI-PD, integrates": (
        ENGAGED, (*ENGAGED_IN, 20.0, True),
        BridgeState(0.0012, 0.001, 0.5, True, True), _engaged_out(15.0, False)),
    "torque at the safety limit, integrator held": (
        ENGAGED, (*ENGAGED_IN, 6.0, True), ENGAGED_HELD, _engaged_out(6.0, True)),
    "negative limit gives zero torque": (
        ENGAGED, (*ENGAGED_IN, -1.0, True), ENGAGED_HELD, _engaged_out(0.0, True)),
    # 10 0.002 + 0.04 = 0.06 > 0.05; tau = 1000 (0.05 - 0.04) = 10
    "yaw reference at its limit, integrator held": (
        BridgeState(0.04, 0.04, 0.0, True, True), (0.0, 0.04, 0.002, 20.0, True),
        BridgeState(0.04, 0.04, 0.0, True, True),
        BridgeOutput(10.0, False, True, 0.002, 0.05, 0.01, 0.04, 0.0, True)),
    "negative error, both saturated low": (
        BridgeState(0.0, 0.0, 0.0, True, True), (0.004, 0.0, 0.0, 20.0, True),
        BridgeState(0.0, 0.0, 0.0, True, True),
        BridgeOutput(-20.0, True, False, -0.004, -0.04, -0.04, 0.0, 0.0, True)),
    # d = 500 0.002 = 1; I = 0.002 + 0.01 1 - 10 (-0.001) = 0.022
    "disabled: zero torque, integrator tracks": (
        BridgeState(0.0, 0.0, 0.0, False, True), (0.001, 0.002, 0.0, 20.0, False),
        BridgeState(0.022, 0.002, 1.0, False, True),
        BridgeOutput(0.0, False, False, -0.001, 0.0, 0.0, 0.022, 1.0, True)),
    # psi_ref = -0.01 + 0.022 = 0.012; tau = 1000 0.010 - 10 1 = 0; I = 0.022 - 0.0001
    "first enabled sample is bumpless": (
        BridgeState(0.0, 0.0, 0.0, False, True), (0.001, 0.002, 0.0, 20.0, True),
        BridgeState(0.0219, 0.002, 1.0, True, True),
        BridgeOutput(0.0, False, False, -0.001, 0.012, 0.010, 0.022, 1.0, True)),
    "not primed: the derivative starts at zero": (
        BridgeState(0.0, 0.0, 0.0, False, False), (0.0, 0.003, 0.0, 20.0, True),
        BridgeState(0.003, 0.003, 0.0, True, True),
        BridgeOutput(0.0, False, False, 0.0, 0.003, 0.0, 0.003, 0.0, True)),
    "non-finite input: zero torque, state held, disabled": (
        BridgeState(0.001, 0.0005, 0.25, True, True), (NAN, 0.001, 0.002, 20.0, True),
        BridgeState(0.001, 0.0005, 0.25, False, True),
        BridgeOutput(0.0, False, False, 0.0, 0.0, 0.0, 0.001, 0.25, False)),
}


def _assert_fields(got: object, want: object) -> None:
    assert type(got) is type(want)
    for name in type(want)._fields:  # type: ignore[attr-defined]
        g, w = getattr(got, name), getattr(want, name)
        if isinstance(w, bool):
            assert g is w, name
        else:
            # abs: the bumpless sample's torque is a cancellation, zero up to rounding
            assert g == pytest.approx(w, rel=1e-12, abs=1e-12), name


@pytest.mark.parametrize("case", list(GOLDEN))
def test_step_bridge_golden_values(case: str) -> None:
    """Samples computed by hand from the difference equations of control/cascade.py."""
    s, (y, psi, y_ref, limit, enabled), want_state, want_out = GOLDEN[case]
    got_state, got_out = step_bridge(G, s, y, psi, y_ref, limit, enabled)
    _assert_fields(got_state, want_state)
    _assert_fields(got_out, want_out)


def test_without_anti_windup_the_integrator_winds_up_at_the_limit() -> None:
    s, o = step_bridge(G.replace(anti_windup=False), ENGAGED, *ENGAGED_IN, 6.0, True)
    assert o.tau == 6.0 and o.saturated
    assert s.integrator == pytest.approx(0.0012, rel=1e-12)


def test_step_golden_values_both_bridges() -> None:
    front, (y_f, psi_f, ref_f, limit, enabled), want_f, out_f = GOLDEN[
        "unsaturated PI-PD, integrates"]
    rear, (y_r, psi_r, ref_r, _, _), want_r, out_r = GOLDEN["negative error, both saturated low"]
    s, out = step(G, CascadeState(front, rear), LaserMeasurement(y_f, psi_f, y_r, psi_r),
                  LateralReference(ref_f, ref_r), limit, enabled)
    for got, want in ((s.front, want_f), (s.rear, want_r), (out.front, out_f),
                      (out.rear, out_r)):
        _assert_fields(got, want)
    assert type(out.command) is TorqueCommand
    assert out.command == TorqueCommand(out.front.tau, out.rear.tau)
    assert out.command.tau_f == pytest.approx(15.0, rel=1e-12) and out.command.tau_r == -20.0


# --- determinism, reset, invalid input --------------------------------------------------

def _sequence(n: int) -> list[tuple[LaserMeasurement, LateralReference, float, bool]]:
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        m = LaserMeasurement(*(float(v) for v in rng.normal(0.0, 1e-3, 4)))
        r = LateralReference(0.002 if k > 20 else 0.0, 0.002 if k > 20 else 0.0)
        out.append((m, r, float(min(P.tau_max, k * 0.01)), 5 < k < 150 or k > 170))
    return out


def test_deterministic_bit_for_bit_and_replayable_from_logged_state() -> None:
    seq = _sequence(300)

    def go(s0: CascadeState = RESET_STATE, start: int = 0
           ) -> list[tuple[CascadeState, CascadeOutput]]:
        s = s0
        res = []
        for m, r, lim, en in seq[start:]:
            s, o = step(P, s, m, r, lim, en)
            res.append((s, o))
        return res

    a, b = go(), go()
    assert a == b  # dataclass equality compares every float exactly
    # replay from a logged state in the middle gives the same continuation
    c = go(a[99][0], 100)
    assert c == a[100:]


def test_reset_state_restarts_from_scratch() -> None:
    seq = _sequence(80)
    s = RESET_STATE
    first = []
    for m, r, lim, en in seq:
        s, o = step(P, s, m, r, lim, en)
        first.append(o)
    assert s != RESET_STATE
    s = RESET_STATE  # the reset
    again = []
    for m, r, lim, en in seq:
        s, o = step(P, s, m, r, lim, en)
        again.append(o)
    assert again == first
    assert BridgeState(0.0, 0.0, 0.0, False, False) == RESET_BRIDGE


def test_first_sample_after_reset_has_no_derivative_kick() -> None:
    _, o = step_bridge(P, RESET_BRIDGE, 0.0, 0.004, 0.0, P.tau_max, True)
    assert o.derivative == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_gives_zero_torque_and_holds_state(bad: float) -> None:
    s, _ = step_bridge(P, RESET_BRIDGE, 0.0, 0.0, 0.001, P.tau_max, True)
    for args in ((bad, 0.0, 0.0, 1.0), (0.0, bad, 0.0, 1.0), (0.0, 0.0, bad, 1.0),
                 (0.0, 0.0, 0.0, bad)):
        s2, o = step_bridge(P, s, *args, True)
        assert o.tau == 0.0 and not o.valid
        assert s2.integrator == s.integrator and s2.psi_prev == s.psi_prev
        assert not s2.enabled  # the next valid sample re-enables bumplessly


# --- parameters -------------------------------------------------------------------------

def test_config_loads_and_derived_values() -> None:
    p = load_controller_params()
    assert p.Ts == 1.0 / p.f_s
    assert p.filter_a == p.T_f / (p.T_f + p.Ts)
    assert dataclasses.is_dataclass(p)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.Kp_y = 1.0  # type: ignore[misc]


def _write(tmp_path: Path, body: str) -> Path:
    f = tmp_path / "control.toml"
    f.write_text(body)
    return f


GOOD = """[controller]
Kp_y = 8.0
Ki_y = 30.0
Kp_psi = 400.0
Kd_psi = 2.0
T_f = 0.002
psi_ref_max = 0.01
tau_max = 1.5
f_s = 1000.0
"""


def test_config_errors_name_key_and_file(tmp_path: Path) -> None:
    assert load_controller_params(_write(tmp_path, GOOD)) == P
    with pytest.raises(ConfigError, match=r"control.toml.*unknown key.*'Kq'"):
        load_controller_params(_write(tmp_path, GOOD + "Kq = 1.0\n"))
    with pytest.raises(ConfigError, match=r"missing key 'T_f'"):
        load_controller_params(_write(tmp_path, GOOD.replace("T_f = 0.002\n", "")))
    with pytest.raises(ConfigError, match=r"'tau_max' = -1.5 N m is out of range"):
        load_controller_params(_write(tmp_path, GOOD.replace("tau_max = 1.5",
                                                              "tau_max = -1.5")))
    with pytest.raises(ConfigError, match=r"missing table \[controller\]"):
        load_controller_params(_write(tmp_path, ""))
    with pytest.raises(ConfigError, match="file not found"):
        load_controller_params(tmp_path / "nope.toml")
