"""Closed-loop simulation (Figures 8, 9) and frequency-response estimation (Figure 7)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from roller_rig.control.cascade import ControllerParams, load_controller_params
from roller_rig.control.closedloop import nrms_difference, settling_time, simulate, simulate_step
from roller_rig.plant.frf import chirp, estimate_frf, model_frf
from roller_rig.plant.linear import state_space
from roller_rig.plant.params import PlantParams, load_plant_params
from roller_rig.rig.cli import main


@pytest.fixture(scope="module")
def p() -> PlantParams:
    return load_plant_params()


@pytest.fixture(scope="module")
def c() -> ControllerParams:
    return load_controller_params()


@pytest.mark.parametrize("v", [2.0, 6.0])
@pytest.mark.parametrize("model", ["linear", "nonlinear"])
def test_step_saturates_and_settles_within_5_percent(
    p: PlantParams, c: ControllerParams, v: float, model: str
) -> None:
    r = simulate_step(model, p, c, v, step_y=0.002, t_step=0.1, duration=1.0)
    assert r.saturated.any()
    assert np.abs(r.tau_f).max() == pytest.approx(c.tau_max)
    assert settling_time(r, 0.002, 0.1) < 0.5
    assert abs(r.y_f[-1] - 0.002) < 0.05 * 0.002 and abs(r.y_r[-1] - 0.002) < 0.05 * 0.002
    # before the step the running gear stays centred
    assert np.abs(r.y_f[r.t < 0.1]).max() < 1e-9


@pytest.mark.parametrize(("v", "tau_tol"), [(2.0, 0.03), (6.0, 0.15)])
def test_linear_and_nonlinear_models_agree(
    p: PlantParams, c: ControllerParams, v: float, tau_tol: float
) -> None:
    lin = simulate_step("linear", p, c, v)
    non = simulate_step("nonlinear", p, c, v)
    assert nrms_difference(non.y_f, lin.y_f) < 0.01
    assert nrms_difference(non.y_r, lin.y_r) < 0.01
    assert nrms_difference(non.tau_f, lin.tau_f) < tau_tol


def test_unstable_plant_is_stabilised_from_an_offset(p: PlantParams, c: ControllerParams) -> None:
    x0 = np.zeros(12)
    x0[0] = x0[1] = 1e-3
    r = simulate("nonlinear", p, c, 6.0, lambda t: 0.0, 1.5, x0=x0)
    assert abs(r.y_f[-1]) < 5e-5 and abs(r.y_r[-1]) < 5e-5


def test_open_loop_estimator_recovers_a_known_filter() -> None:
    fs = 1000.0
    rng = np.random.default_rng(0)
    u = rng.normal(size=60_000)
    b, a = signal.butter(2, 50.0, fs=fs)
    y = signal.lfilter(b, a, u)
    e = estimate_frf(u, y, fs, nperseg=2048)
    _, H = signal.freqz(b, a, worN=e.f, fs=fs)
    k = (e.f > 1) & (e.f < 100)
    np.testing.assert_allclose(np.abs(e.H[k]), np.abs(H[k]), rtol=0.05)
    assert np.median(e.coherence[k]) > 0.98


def test_closed_loop_chirp_estimates_the_plant(p: PlantParams, c: ControllerParams) -> None:
    v, T = 2.0, 30.0
    t = np.arange(int(T / c.Ts) + 1) * c.Ts
    r = chirp(t, 0.2, 15.0, 0.5)
    res = simulate("linear", p, c, v, lambda _t: 0.0, T,
                   tau_extra=lambda tk: (float(r[round(tk / c.Ts)]), 0.0))
    e = estimate_frf(res.tau_f, res.y_f, c.f_s, r=r)
    A, B = state_space(p, v)
    # away from the lightly damped hunting resonance near 1.35 Hz, which the Welch
    # resolution (fs / 4096 = 0.24 Hz) smears
    k = (e.f > 0.4) & (e.f < 8.0) & (e.coherence > 0.95) & (np.abs(e.f - 1.35) > 0.4)
    assert k.sum() > 20
    H = model_frf(A, B, 0, 0, e.f[k])
    np.testing.assert_allclose(np.abs(e.H[k]), np.abs(H), rtol=0.1)


def test_sim_step_cli_writes_the_documented_json(tmp_path: Path) -> None:
    out = tmp_path / "step.json"
    assert main(["sim", "step", "--model", "linear", "--v-roller", "2", "--duration", "0.5",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("t", "y_ref", "y_f", "y_r", "psi_f", "psi_r", "tau_f", "tau_r"):
        assert len(data[key]) == 501
    assert data["y_ref"][-1] == 0.002


def test_sim_cli_refuses_bad_speed(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "step", "--v-roller", "0"]) == 2
    assert "error: --v-roller must be > 0" in capsys.readouterr().err


def test_frf_cli_json(tmp_path: Path) -> None:
    out = tmp_path / "frf.json"
    assert main(["frf", "--model", "linear", "--duration", "10", "--f0", "0.5", "--f1", "10",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())["linear"]
    assert min(data["f"]) >= 0.5 and max(data["f"]) <= 10.0
    assert np.median(data["coherence"]) > 0.9
