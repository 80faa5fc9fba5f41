"""rig/replay.py steps each bridge with control.cascade.step_bridge directly (no
per-cycle LaserMeasurement, LateralReference or cascade objects): its torques must be
exactly those of control.cascade.step, the daemon's call, over every row of a log."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from roller_rig.control.cascade import RESET_STATE, CascadeState, ControllerParams, step
from roller_rig.rig.signals import LaserMeasurement, LateralReference
from roller_rig.rig.tools.replay import ReplayLog, _run, load_replay_log, reconstruct_state, replay

REFERENCE = Path(__file__).parent / "data" / "replay" / "reference.mcap"


@pytest.fixture(scope="module")
def log() -> ReplayLog:
    return load_replay_log(REFERENCE)


def _step_torques(
    log: ReplayLog, p: ControllerParams, first: int, s: CascadeState
) -> tuple[list[str], list[str]]:
    """The torques of control.cascade.step over rows first.. of the log (float.hex)."""
    tf: list[str] = []
    tr: list[str] = []
    for k in range(first, log.cycles):
        meas = LaserMeasurement(
            float(log.y_f[k]), float(log.psi_f[k]), float(log.y_r[k]), float(log.psi_r[k])
        )
        ref = LateralReference(float(log.y_ref_f[k]), float(log.y_ref_r[k]))
        s, out = step(p, s, meas, ref, float(log.torque_limit[k]), bool(log.enabled[k]))
        tf.append(out.command.tau_f.hex())
        tr.append(out.command.tau_r.hex())
    return tf, tr


@pytest.mark.parametrize("kp_psi", [None, 3000.0])
def test_replayed_torques_are_the_cascade_steps_bit_for_bit(
    log: ReplayLog, kp_psi: float | None
) -> None:
    # None: the log's own parameters (the reset check's steps are kept); 3000: another
    # tuning (re-run from the reset state), whose torques differ from the logged ones.
    p = log.params if kp_psi is None else log.params.replace(Kp_psi=kp_psi)
    res = replay(log, p)
    assert res.start == "reset" and res.segments == ((0, log.cycles),)
    assert res.exact == (kp_psi is None)
    tf, tr = _step_torques(log, p, 0, RESET_STATE)
    assert [float(x).hex() for x in res.tau_f] == tf
    assert [float(x).hex() for x in res.tau_r] == tr


def test_reconstructed_start_steps_like_the_cascade(log: ReplayLog) -> None:
    # Another tuning, and a rear reference unlike the front one (the reference log has
    # the same on both): each bridge must get its own signals.
    log = dataclasses.replace(log, y_ref_r=-0.5 * log.y_ref_r)
    p = log.params.replace(Ki_y=2.0 * log.params.Ki_y)
    j = int(np.flatnonzero(log.enabled)[100])
    n = log.cycles
    tau_f, tau_r = [float("nan")] * n, [float("nan")] * n
    _run(p, reconstruct_state(log, j), log, j + 1, n, tau_f, tau_r)
    tf, tr = _step_torques(log, p, j + 1, reconstruct_state(log, j))
    assert [x.hex() for x in tau_f[j + 1 :]] == tf
    assert [x.hex() for x in tau_r[j + 1 :]] == tr
