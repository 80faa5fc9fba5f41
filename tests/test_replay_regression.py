"""Replay regression ("process replay", openpilot): the committed reference recording
tests/data/replay/reference.mcap is replayed with the current controller and the log's
own configuration, and the torques must equal the committed outputs
tests/data/replay/expected.json within TOLERANCE_NM on every cycle.

A failure means the controller's outputs changed. If that was intended, regenerate the
reference with ONE command and commit both files:

    .venv/bin/python -m tests.data.replay.regenerate
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from roller_rig.rig.tools.replay import load_replay_log, replay

DATA = Path(__file__).parent / "data" / "replay"
REFERENCE_LOG = DATA / "reference.mcap"
EXPECTED = DATA / "expected.json"
TOLERANCE_NM = 1e-9
"""Largest accepted |replayed - expected| torque per cycle and bridge [N m]: far below
the TORQUE_CMD resolution (0.01 N m, config/rig.dbc), far above float rounding of a
refactoring that reorders arithmetic (about 1e-15 N m at 5 N m)."""
REGENERATE = ".venv/bin/python -m tests.data.replay.regenerate"


def test_reference_log_is_small() -> None:
    assert REFERENCE_LOG.stat().st_size < 1_000_000
    assert EXPECTED.stat().st_size < 300_000


def test_controller_outputs_match_the_reference() -> None:
    expected = json.loads(EXPECTED.read_text())
    log = load_replay_log(REFERENCE_LOG)
    res = replay(log)
    t_ns = np.asarray(expected["t_ns"], dtype=np.int64)
    assert np.array_equal(log.t_ns, t_ns), "reference.mcap and expected.json do not belong " \
        f"together; regenerate both with: {REGENERATE}"
    assert res.start == "reset" and res.n_compared == log.cycles
    # The reference exercises the controller: enabled, stepped, saturated and disabled.
    assert log.enabled.any() and not log.enabled.all()
    assert float(np.max(np.abs(log.tau_f))) > 1.0
    for name, got in (("tau_f", res.tau_f), ("tau_r", res.tau_r)):
        want = np.asarray(expected[name], dtype=np.float64)
        err = np.abs(got - want)
        bad = np.flatnonzero(~(err <= TOLERANCE_NM))
        if bad.size:
            k = int(bad[0])
            raise AssertionError(
                f"{name} differs from the reference beyond {TOLERANCE_NM:g} N m in "
                f"{bad.size} of {err.size} cycles; first at cycle {k} (t = "
                f"{(t_ns[k] - t_ns[0]) * 1e-9:.6f} s since the log's start): expected "
                f"{float(want[k])!r}, got {float(got[k])!r}; max |diff| "
                f"{float(np.nanmax(err)):.3g} N m. "
                f"If the controller changed on purpose, regenerate the reference with: "
                f"{REGENERATE} (and commit tests/data/replay/)"
            )
