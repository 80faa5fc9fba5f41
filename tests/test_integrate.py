"""The integrator choice for the stiff plant: explicit RK4 fails at 1 ms, ROS2 converges."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from roller_rig.plant.integrate import Ros2, ZohLinear
from roller_rig.plant.linear import state_space
from roller_rig.plant.nonlinear import Rhs, make_rhs
from roller_rig.plant.params import PlantParams, load_plant_params

H = 1e-3  # the control period
AMP = 5.0  # N m: about the actuator limit, enough to make wheels slip transiently


@pytest.fixture(scope="module")
def p() -> PlantParams:
    return load_plant_params()


def _u(k: int) -> tuple[float, float]:
    """A ZOH torque history whose switching makes the creep forces saturate at times."""
    return (AMP * np.sign(np.sin(2 * np.pi * 4 * k * H)), 4.0 * np.sin(2 * np.pi * 7 * k * H))


def _x0() -> np.ndarray:
    x = np.zeros(12)
    x[0], x[1], x[2], x[3] = 1e-3, -0.5e-3, 2e-3, 1e-3
    return x


def _reference(rhs: Rhs, n: int) -> np.ndarray:
    x = _x0()
    for k in range(n):
        u = _u(k)
        x = solve_ivp(lambda t, xx, u=u: rhs(t, xx, u), (0.0, H), x, method="Radau",
                      rtol=1e-10, atol=1e-14).y[:, -1]
    return x


def _rk4(rhs: Rhs, n: int) -> np.ndarray:
    x = _x0()
    for k in range(n):
        u = _u(k)
        k1 = np.asarray(rhs(0, x, u))
        k2 = np.asarray(rhs(0, x + H / 2 * k1, u))
        k3 = np.asarray(rhs(0, x + H / 2 * k2, u))
        k4 = np.asarray(rhs(0, x + H * k3, u))
        x = x + H / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.isfinite(x).all() or np.abs(x).max() > 1e6:
            break
    return x


def test_explicit_rk4_at_1ms_is_unstable_at_low_speed(p: PlantParams) -> None:
    # Kalker's linear law (no mu F_N limit to bound the blow-up): RK4 diverges ...
    x = _rk4(make_rhs(p, 0.5, saturation=False), 50)
    assert not np.isfinite(x).all() or np.abs(x).max() > 1e6


@pytest.mark.parametrize("v", [0.5, 2.0, 6.0])
def test_ros2_converges_to_the_radau_reference(p: PlantParams, v: float) -> None:
    rhs = make_rhs(p, v)
    n = 200
    ref = _reference(rhs, n)
    errors = []
    for n_sub in (1, 2, 4):
        st = Ros2.about_equilibrium(rhs, H, n_sub)
        x = _x0()
        for k in range(n):
            x = st.step(x, _u(k))
        errors.append(np.abs(x[:4] - ref[:4]).max() / np.abs(ref[:4]).max())
    # accurate at the control period (relative error of y, psi after 0.2 s) ...
    assert errors[0] < 3e-3
    # ... and converging as the step shrinks
    assert errors[2] < errors[1] < errors[0]
    assert errors[2] < errors[0] / 4


def test_ros2_is_second_order_on_the_linear_model(p: PlantParams) -> None:
    A, B = state_space(p, 6.0)

    def rhs(t: float, x: object, u: object) -> list[float]:
        return list(A @ np.asarray(x) + B @ np.asarray(u))

    exact = ZohLinear(A, B, H)
    ref = _x0()
    for k in range(200):
        ref = exact.step(ref, _u(k))
    errs = []
    for n_sub in (1, 2, 4):
        st = Ros2(rhs, A, H, n_sub)
        x = _x0()
        for k in range(200):
            x = st.step(x, _u(k))
        errs.append(np.abs(x - ref)[:4].max())
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.1)
    assert errs[1] / errs[2] == pytest.approx(4.0, rel=0.1)


def test_zoh_linear_matches_a_fine_integration(p: PlantParams) -> None:
    A, B = state_space(p, 2.0)
    z = ZohLinear(A, B, H)
    x0 = _x0()
    u = (3.0, -1.0)
    ref = solve_ivp(lambda t, x: A @ x + B @ np.asarray(u), (0, H), x0, method="Radau",
                    rtol=1e-12, atol=1e-16).y[:, -1]
    np.testing.assert_allclose(z.step(x0, u), ref, rtol=1e-7, atol=1e-12)
