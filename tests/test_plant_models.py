"""The nonlinear and linear models: kinematics, creep saturation, energy, symmetry,
linearisation against eq. (13), and the eigenvalue features the paper reports."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from roller_rig.plant.eig import sweep
from roller_rig.plant.linear import linear_parts, state_space
from roller_rig.plant.linearise import linearise
from roller_rig.plant.nonlinear import contact_point, energy, make_rhs
from roller_rig.plant.params import PlantParams, load_plant_params
from roller_rig.rig.config import CONFIG_DIR


@pytest.fixture(scope="module")
def p() -> PlantParams:
    return load_plant_params()


def test_rolling_radii_follow_lateral_displacement(p: PlantParams) -> None:
    y = 1e-3
    _, r_right, _, _ = contact_point(1.0, y, 1.0, 0.0, p)
    _, r_left, _, _ = contact_point(-1.0, y, 1.0, 0.0, p)
    # eq. (9) with y_c = +-f/2 - zeta y: r = r0 +- d zeta y (bridge moved right: right radius grows)
    assert r_right == pytest.approx(p.r0 + p.d * p.zeta * y, rel=1e-12)
    assert r_left == pytest.approx(p.r0 - p.d * p.zeta * y, rel=1e-12)
    y_c, r, x_c, n_y = contact_point(1.0, 0.0, 1.0, 0.0, p)
    assert (y_c, r, x_c, n_y) == pytest.approx((p.f / 2, p.r0, 0.0, p.d))


def test_contact_shift_on_roller_and_rail(p: PlantParams) -> None:
    psi = 0.01
    _, _, x_c, _ = contact_point(1.0, 0.0, math.cos(psi), math.sin(psi), p)
    assert x_c == pytest.approx(p.f / 2 * math.sin(psi) * p.r0 / (p.r0 + p.rR))
    rail = p.replace(track="rail")
    _, _, x_rail, _ = contact_point(1.0, 0.0, math.cos(psi), math.sin(psi), rail)
    assert x_rail == 0.0


def test_straight_running_is_an_equilibrium(p: PlantParams) -> None:
    for v in (0.1, 2.0, 50.0):
        assert np.abs(make_rhs(p, v)(0.0, [0.0] * 12, [0.0, 0.0])).max() < 1e-9


def test_creep_force_saturates_at_mu_FN(p: PlantParams) -> None:
    v = 2.0
    rhs = make_rhs(p, v)
    x = [0.0] * 12
    x[8] = 5.0  # right front wheel spinning 5 rad/s faster than rolling: slip >> mu F_N / c11
    dw = rhs(0.0, x, [0.0, 0.0])[8]
    # Kalker's forces at this state: f_x from the slip, f_y from the static spin
    fx = -p.c11 * (5.0 * p.r0) / v
    fy = -p.c23 * (-(-v / p.r0 + 5.0) * p.d / v)
    scale = p.mu * p.F_N / math.hypot(fx, fy)
    assert scale < 0.1
    # C domega/dt = r f_x + n_y x_c f_y (x_c = 0 here): f_x scaled to |f| = mu F_N
    assert dw * p.C / p.r0 == pytest.approx(fx * scale, rel=1e-9)
    unlimited = make_rhs(p, v, saturation=False)(0.0, x, [0.0, 0.0])[8]
    assert abs(unlimited) > 10 * abs(dw)
    # small slip: linear Kalker law, no saturation
    x[8] = 1e-4
    dw_small = rhs(0.0, x, [0.0, 0.0])[8]
    assert dw_small * p.C / p.r0 == pytest.approx(-p.c11 * p.r0 * 1e-4 / v, rel=1e-6)


def test_energy_is_conserved_without_creep(p: PlantParams) -> None:
    v = 2.0
    rhs = make_rhs(p, v, creep=False)
    x0 = np.array([2e-3, -1e-3, 5e-3, -3e-3, 0.01, -0.02, 0.05, 0.02, 0.3, -0.2, 0.1, 0.0])
    E0 = energy(x0, p, v)
    sol = solve_ivp(lambda t, x: rhs(t, x, (0.0, 0.0)), (0.0, 2.0), x0, method="DOP853",
                    rtol=1e-12, atol=1e-15, dense_output=True)
    assert sol.success
    drift = max(abs(energy(sol.sol(t), p, v) - E0) for t in np.linspace(0, 2.0, 50))
    # the motion is not trivial: psi oscillates through zero
    assert np.ptp(sol.y[2]) > 5e-3
    assert drift < 1e-9 * abs(E0)
    # and a torque does work: energy is not conserved when driven
    sol2 = solve_ivp(lambda t, x: rhs(t, x, (1.0, 0.0)), (0.0, 0.5), x0, rtol=1e-10, atol=1e-14)
    assert abs(energy(sol2.y[:, -1], p, v) - E0) > 1e-3


def _mirror_front_rear(x: np.ndarray) -> np.ndarray:
    return x[[1, 0, 3, 2, 5, 4, 7, 6, 10, 11, 8, 9]]


def _mirror_left_right(x: np.ndarray) -> np.ndarray:
    # y -> -y, psi -> -psi, right and left wheels exchanged
    m = x[[0, 1, 2, 3, 4, 5, 6, 7, 9, 8, 11, 10]].copy()
    m[:8] *= -1.0
    return m


def test_front_rear_and_left_right_symmetry(p: PlantParams) -> None:
    rhs = make_rhs(p, 3.0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=12) * np.array([1e-3] * 2 + [2e-3] * 2 + [1e-2] * 4 + [0.1] * 4)
        u = rng.normal(size=2) * 3.0
        f = np.array(rhs(0.0, x, u))
        f_fr = np.array(rhs(0.0, _mirror_front_rear(x), u[::-1]))
        np.testing.assert_allclose(f_fr, _mirror_front_rear(f), rtol=1e-10, atol=1e-12)
        f_lr = np.array(rhs(0.0, _mirror_left_right(x), -u))
        np.testing.assert_allclose(f_lr, _mirror_left_right(f), rtol=1e-10, atol=1e-12)


# Entries of eq. (13) where the consistent linearisation of eq. (1)-(11) differs from
# the printed equation (docs/model-notes.md, findings 1-3), with the expected ratio.
def _expected_ratio(p: PlantParams) -> dict[tuple[int, int], float]:
    g_term = (2 * p.m + p.M) * p.g * p.Gamma
    paper_k = g_term - 4 * p.c23 * p.d / (p.f * p.r0) * (p.eta + p.Gamma * p.f * p.d / 2)
    model_k = g_term - 2 * p.Gamma * p.c23 / p.r0 * (
        p.eta + p.Gamma * p.f * p.d / 2 + 2 * p.d**2
    )
    return {
        ("y", "y"): model_k / paper_k,  # finding 2
        ("y", "psi"): 1 + p.d * p.f / 2 * p.inv_r0_rR,  # finding 3
        ("y", "dy"): p.eta / p.zeta,  # finding 1
    }


@pytest.mark.parametrize("v", [0.5, 2.0, 6.0, 20.0])
@pytest.mark.parametrize("track", ["roller", "rail"])
def test_numerical_linearisation_matches_eq13(p: PlantParams, v: float, track: str) -> None:
    pp = p if track == "roller" else p.replace(track="rail")
    A_num, B_num = linearise(make_rhs(pp, v, saturation=False), [0.0] * 12, [0.0, 0.0])
    # compare the force rows before the mass matrix mixes them: T A
    parts = linear_parts(pp)
    F_num = parts.T @ A_num
    F_pap = parts.K0 + parts.K1 / v
    np.testing.assert_allclose(parts.T @ B_num, parts.Bm, atol=1e-9)
    ratios = _expected_ratio(pp)
    idx = {"y": (0, 1), "psi": (2, 3), "dy": (4, 5)}
    special = {}
    for (_, b), rat in ratios.items():
        for i in range(2):
            special[(4 + i, idx[b][i])] = rat
    for i in range(12):
        for j in range(12):
            want = F_pap[i, j] * special.get((i, j), 1.0)
            # central differences (step 1e-6): accurate to ~1e-8 of the row's largest entry
            tol = 1e-6 * abs(want) + 1e-10 * np.abs(F_pap[i]).max() + 1e-9
            assert abs(F_num[i, j] - want) <= tol, (i, j, F_num[i, j], want)


def test_eigenvalues_of_linear_and_linearised_nonlinear_model_agree(p: PlantParams) -> None:
    for v in (0.1, 2.0, 6.0):
        A_num, _ = linearise(make_rhs(p, v, saturation=False), [0.0] * 12, [0.0, 0.0])
        e1 = np.sort_complex(np.linalg.eigvals(state_space(p, v)[0]))
        e2 = np.sort_complex(np.linalg.eigvals(A_num))
        np.testing.assert_allclose(np.abs(e2), np.abs(e1), rtol=2e-2)


def test_eigenvalue_features_reported_by_the_paper(p: PlantParams) -> None:
    ev = np.linalg.eigvals(state_space(p, 0.1)[0])
    assert ev.real.min() == pytest.approx(-1.3e5, rel=0.02)
    # the fastest value is a pair (front and rear)
    fastest = np.sort(ev.real)[:2]
    assert fastest[1] == pytest.approx(fastest[0], rel=1e-6)
    complex_ev = ev[np.abs(ev.imag) > 1e-6]
    assert complex_ev.size == 4  # two of the six eigenvalue pairs are complex
    assert np.abs(complex_ev.imag).max() == pytest.approx(8.4, rel=0.01)
    real_unstable = ev[(np.abs(ev.imag) <= 1e-6) & (ev.real > 0)]
    assert real_unstable.size >= 1  # the potential energy's real unstable eigenvalue


def test_unstable_real_eigenvalue_is_caused_by_the_potential_energy(p: PlantParams) -> None:
    # remove the elevation-energy term (2m+M) g Gamma y of A1: no real unstable value left
    parts = linear_parts(p)
    K0 = parts.K0.copy()
    for row, col in ((4, 0), (5, 1)):
        K0[row, col] -= (2 * p.m + p.M) * p.g * p.Gamma
    ev = np.linalg.eigvals(np.linalg.solve(parts.T, K0 + parts.K1 / 2.0))
    assert not np.any((np.abs(ev.imag) <= 1e-6) & (ev.real > 0.0))
    ev_full = np.linalg.eigvals(state_space(p, 2.0)[0])
    assert np.any((np.abs(ev_full.imag) <= 1e-6) & (ev_full.real > 0.0))


def test_sweep_tracks_modes_and_finds_hunting_speed(p: PlantParams) -> None:
    sw = sweep(p, 0.1, 50.0, 0.1)
    assert sw.v_R.size == 500 and sw.eig.shape == (500, 12)
    assert sw.v_R[-1] == pytest.approx(50.0)
    # each branch is continuous: above 1 m/s neighbouring speeds (0.1 m/s apart) differ
    # by a small relative amount (below, the 1/v_R terms change by up to 50% per step)
    fast = sw.v_R >= 1.0
    e = sw.eig[fast]
    jumps = np.abs(np.diff(e, axis=0)) / (np.abs(e[:-1]) + 1.0)
    assert jumps.max() < 0.1
    hunting = [c for c in sw.crossings if c.imag > 1.0 and c.direction > 0]
    assert len(hunting) == 4  # two complex pairs (front-rear combinations)
    assert 1.0 < min(c.v_crit for c in hunting) < 10.0
    # every crossing is a real sign change of that branch
    for c in sw.crossings:
        k = int(np.searchsorted(sw.v_R, c.v_crit))
        assert np.sign(sw.eig[k - 1, c.mode].real) != np.sign(sw.eig[k, c.mode].real)


def test_full_scale_ngt_sweep_runs() -> None:
    p = load_plant_params(CONFIG_DIR / "plant-ngt.toml")
    sw = sweep(p, 1.0, 110.0, 1.0)
    assert np.isfinite(sw.eig).all()
    parts = linear_parts(p)
    # on a real track the 1/(r0 + rR) terms vanish: wheel rows have no psi coupling
    assert parts.K0[8, 2] == 0.0 and parts.K0[9, 2] == 0.0


def test_hand_written_lagrange_terms_equal_the_symbolic_derivation(p: PlantParams) -> None:
    from roller_rig.plant._lagrange import mass_and_bias
    from roller_rig.plant.nonlinear import lagrange_terms

    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.normal(size=8) * np.array([3e-3, 3e-3, 0.05, 0.05, 0.1, 0.1, 1.0, 1.0])
        args = (*map(float, q), p.M, p.m, p.B, p.k, p.g, p.d, p.f, p.Gamma)
        np.testing.assert_allclose(lagrange_terms(*args), mass_and_bias(*args),
                                   rtol=1e-10, atol=1e-14)
