"""The designed gains (config/control.toml) on the linear model, and the design tools."""

from __future__ import annotations

import numpy as np
import pytest

from roller_rig.control.cascade import (
    BridgeState,
    ControllerParams,
    load_controller_params,
    step_bridge,
)
from roller_rig.control.design import (
    DEFAULT_V_GRID,
    StateSpaceFn,
    broken_loop,
    closed_loop_with_gain,
    controller_matrices,
    discretise_zoh,
    linear_plant,
    loop_margins,
    spectral_radius,
    stability_sweep,
    step_response,
)

# The figures written down in docs/control-design.md (rounded down there, checked here).
DOC_MARGINS = {  # v_R: (upper GM [dB], lower GM [dB], PM [deg])
    2.0: (14.1, -21.6, 38.5),
    6.0: (11.3, -11.7, 34.9),
}
DOC_SETTLING_S = {2.0: 0.33, 6.0: 0.175}


@pytest.fixture(scope="module")
def ss() -> StateSpaceFn:
    return linear_plant()


@pytest.fixture(scope="module")
def p() -> ControllerParams:
    return load_controller_params()


@pytest.mark.parametrize("delay", [0, 1])
def test_stable_over_operating_range(ss: StateSpaceFn, p: ControllerParams, delay: int) -> None:
    sw = stability_sweep(ss, p, DEFAULT_V_GRID, delay=delay)
    assert sw.v_R[0] == 0.5 and sw.v_R[-1] == 10.0 and len(sw.v_R) == 96
    assert sw.stable, f"unstable at v_R = {sw.v_R[sw.radius >= 1.0]}"
    assert np.all(sw.radius < 0.999)  # decays faster than 1/s everywhere


def test_plant_alone_is_unstable_so_the_test_can_fail(ss: StateSpaceFn,
                                                       p: ControllerParams) -> None:
    for v in (2.0, 6.0, 10.0):
        Ad, _ = discretise_zoh(*ss(v), p.Ts)
        assert spectral_radius(Ad) > 1.0
    weak = p.replace(Kp_psi=p.Kp_psi / 20.0, Kd_psi=0.0)
    assert not stability_sweep(ss, weak, [6.0, 10.0]).stable


@pytest.mark.parametrize("v_R", sorted(DOC_MARGINS))
@pytest.mark.parametrize("cut", [0, 1])
def test_margins_at_least_as_documented(ss: StateSpaceFn, p: ControllerParams, v_R: float,
                                        cut: int) -> None:
    Ad, Bd = discretise_zoh(*ss(v_R), p.Ts)
    m = loop_margins(Ad, Bd, p, cut)
    gm_up, gm_lo, pm = DOC_MARGINS[v_R]
    assert m.gm_upper_db >= gm_up
    assert m.gm_lower_db <= gm_lo
    assert m.pm_deg >= pm


@pytest.mark.parametrize("v_R", sorted(DOC_MARGINS))
def test_gain_margins_agree_with_closed_loop_eigenvalues(ss: StateSpaceFn, p: ControllerParams,
                                                          v_R: float) -> None:
    """Scaling the broken loop just inside the margins is stable, just outside is not."""
    Ad, Bd = discretise_zoh(*ss(v_R), p.Ts)
    m = loop_margins(Ad, Bd, p, 0)
    loop = broken_loop(Ad, Bd, p, 0)
    assert spectral_radius(closed_loop_with_gain(loop, 1.0)) < 1.0
    assert spectral_radius(closed_loop_with_gain(loop, 0.97 * m.gm_upper)) < 1.0
    assert spectral_radius(closed_loop_with_gain(loop, 1.03 * m.gm_upper)) > 1.0
    assert spectral_radius(closed_loop_with_gain(loop, 1.03 * m.gm_lower)) < 1.0
    assert spectral_radius(closed_loop_with_gain(loop, 0.97 * m.gm_lower)) > 1.0


def test_one_sample_delay_costs_phase(ss: StateSpaceFn, p: ControllerParams) -> None:
    Ad, Bd = discretise_zoh(*ss(2.0), p.Ts)
    m0, m1 = loop_margins(Ad, Bd, p, 0, 0), loop_margins(Ad, Bd, p, 0, 1)
    # a delay of Ts costs w_gc * Ts rad of phase at the crossover
    assert m1.pm_deg == pytest.approx(m0.pm_deg - np.degrees(m0.w_gc * p.Ts), abs=1.0)


@pytest.mark.parametrize("v_R", sorted(DOC_SETTLING_S))
def test_two_mm_step_saturates_and_settles(ss: StateSpaceFn, p: ControllerParams,
                                           v_R: float) -> None:
    r = step_response(ss, p, v_R, 0.002, 1.0)
    assert r.saturated
    assert np.max(np.abs(r.tau_f)) == pytest.approx(p.tau_max)
    assert r.settling_time <= DOC_SETTLING_S[v_R]
    assert abs(r.y_f[-1] - 0.002) < 0.05 * 0.002 and abs(r.y_r[-1] - 0.002) < 0.05 * 0.002


def test_controller_matrices_match_the_controller_step() -> None:
    """The design's difference equations are the implemented ones (unsaturated)."""
    p = ControllerParams(Kp_y=9.0, Ki_y=60.0, Kp_psi=4000.0, Kd_psi=80.0, T_f=0.002,
                         psi_ref_max=0.2, tau_max=20.0, f_s=1000.0)
    Ac, Bc, Cc, Dc = controller_matrices(p)
    rng = np.random.default_rng(3)
    s = BridgeState(0.0, 0.0, 0.0, True, True)
    z = np.zeros(3)
    for _ in range(200):
        y, psi = rng.normal(0.0, 2e-5), rng.normal(0.0, 2e-6)
        s, o = step_bridge(p, s, float(y), float(psi), 0.0, 20.0, True)
        m = np.array([y, psi])
        tau = float((Cc @ z + Dc @ m)[0])
        assert not o.saturated
        assert o.tau == pytest.approx(tau, rel=1e-9, abs=1e-12)
        z = Ac @ z + Bc @ m
        assert z[0] == pytest.approx(s.integrator, rel=1e-9, abs=1e-15)
        assert z[1] == pytest.approx(s.derivative, rel=1e-9, abs=1e-15)


def test_zoh_discretisation_of_a_scalar_system() -> None:
    a, b, Ts = -3.0, 2.0, 0.01
    Ad, Bd = discretise_zoh(np.array([[a]]), np.array([[b]]), Ts)
    assert Ad[0, 0] == pytest.approx(np.exp(a * Ts))
    assert Bd[0, 0] == pytest.approx(b / a * (np.exp(a * Ts) - 1.0))
