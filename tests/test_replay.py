"""rig/tools/replay.py and `rig replay`: determinism, another tuning, mid-run starts and
gaps, missing channels, `rig frf --log` (--to-bus: tests/test_playback.py)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from roller_rig.rig.cli import main
from roller_rig.rig.errors import LogFormatError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.recorder import Field, Recorder, RecorderConfig
from roller_rig.rig.tools.replay import ReplayLog, load_replay_log, replay

REFERENCE = Path(__file__).parent / "data" / "replay" / "reference.mcap"
CONTROL_TOML = Path(__file__).parents[1] / "config" / "control.toml"


@pytest.fixture(scope="module")
def log() -> ReplayLog:
    return load_replay_log(REFERENCE)


def _rows(log: ReplayLog, keep: np.ndarray) -> ReplayLog:
    """The log restricted to the rows ``keep`` (a bool mask), gaps recomputed."""
    changes = {}
    for f in dataclasses.fields(log):
        v = getattr(log, f.name)
        if isinstance(v, np.ndarray):
            changes[f.name] = v[keep]
    idx = np.flatnonzero(keep)
    gap = np.zeros(idx.size, dtype=bool)
    gap[1:] = np.diff(idx) > 1
    gap |= log.gap_before[keep]
    changes["gap_before"] = gap
    return dataclasses.replace(log, **changes)


def test_same_config_replays_exactly(log: ReplayLog) -> None:
    res = replay(log)
    assert res.start == "reset" and res.n_compared == log.cycles
    assert res.exact and res.first_diverging is None
    assert res.front.max_abs == 0.0 and res.rear.rms == 0.0
    assert np.array_equal(res.tau_f, log.tau_f) and np.array_equal(res.tau_r, log.tau_r)
    assert log.enabled.sum() > 1000  # the controller acted in this log


def test_mid_run_start_is_reconstructed_exactly(log: ReplayLog) -> None:
    running = np.flatnonzero(log.enabled)
    cut = int(running[len(running) // 3])  # mid-run, while the controller acts
    keep = np.arange(log.cycles) >= cut
    res = replay(_rows(log, keep))
    assert res.start == "reconstructed" and res.start_row == 1
    assert res.exact and res.n_compared == log.cycles - cut - 1


def test_a_dropped_cycle_reseeds_the_state(log: ReplayLog) -> None:
    running = np.flatnonzero(log.enabled)
    hole = int(running[len(running) // 2])
    keep = np.ones(log.cycles, dtype=bool)
    keep[hole] = False
    cut = _rows(log, keep)
    res = replay(cut)
    assert res.exact and len(res.segments) == 2
    assert res.n_compared == cut.cycles - 1  # the row after the gap re-seeds the state
    # Without re-seeding (gap ignored) the chain of states breaks: not exact any more.
    joined = dataclasses.replace(cut, gap_before=np.zeros(cut.cycles, dtype=bool))
    assert not replay(joined).exact


def test_other_tuning_differs_and_plots(tmp_path: Path, log: ReplayLog,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.toml"
    text = CONTROL_TOML.read_text().replace("Kp_psi = 4470.0", "Kp_psi = 3000.0")
    assert "Kp_psi = 3000.0" in text
    other.write_text(text)
    png, js = tmp_path / "cmp.png", tmp_path / "cmp.json"
    assert main(["replay", str(REFERENCE), "--config", str(other), "--plot", str(png),
                 "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "exact" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    doc = json.loads(js.read_text())
    assert doc["log_config"]["exact"] is True
    o = doc["other_config"]
    assert o["exact"] is False and o["params"]["Kp_psi"] == 3000.0
    assert o["tau_f"]["max_abs"] > 1e-3 and o["tau_r"]["rms"] > 0.0
    assert o["first_diverging_cycle"] is not None


def test_changed_controller_exits_1(tmp_path: Path, log: ReplayLog,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import roller_rig.rig.tools.replay as mod

    orig = mod.replay
    monkeypatch.setattr(mod, "replay", lambda lg, p=None: orig(
        lg, lg.params.replace(Ki_y=lg.params.Ki_y * 1.01) if p is None else p))
    assert main(["replay", str(REFERENCE)]) == 1


def test_missing_channel_is_named(tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    rec = Recorder(RecorderConfig(), resolved_config={"controller": {}})
    laser = rec.register_channel("/meas/laser", "rig.LaserMeasurement",
                                 [Field("y_f"), Field("psi_f"), Field("y_r"), Field("psi_r")])
    path = tmp_path / "partial.mcap"
    rec.start(path)
    rec.push(laser, 1, (0.0, 0.0, 0.0, 0.0))
    rec.stop()
    with pytest.raises(LogFormatError, match=r"missing channel\(s\) /ref/lateral, /rig/state, "
                                             r"/cmd/torque, /ctrl/cascade"):
        load_replay_log(path)
    assert main(["replay", str(path)]) == 2
    assert "error:" in capsys.readouterr().err


def test_frf_from_a_log_is_finite(tmp_path: Path) -> None:
    js = tmp_path / "frf.json"
    assert main(["frf", "--log", str(REFERENCE), "--json", str(js)]) == 0
    doc = json.loads(js.read_text())["log"]
    assert doc["method"].startswith("H1") and doc["samples"] > 1000
    mag = np.asarray(doc["magnitude_db"])
    assert mag.size > 10 and np.all(np.isfinite(mag))
    assert np.all(np.isfinite(doc["phase_deg"]))


def test_the_fixed_layout_channel_replays_as_the_old_channels(
    tmp_path: Path, log: ReplayLog
) -> None:
    """A recording in the current format (/ctrl/cycle, Unix epoch log times, written by
    foxglove-sdk as the recorder writes, three copies of the reference one after the
    other) loads from that one channel through its indexes with the values of the old
    channels, re-seeds the state after each copy and replays exactly."""
    from benchmod import load_bench

    bench = load_bench("bench_replay")
    path = bench.build_long_log(3, tmp_path / "three.mcap")
    new = load_replay_log(path)
    assert new.cycles == 3 * log.cycles
    info = logread.read_info(path)
    assert logread.epoch_offset_ns(info.metadata) > 0
    assert abs(new.t_ns[0] * 1e-9 - time.time()) < 600.0  # Unix epoch, not monotonic
    for f in dataclasses.fields(ReplayLog):
        a, b = getattr(new, f.name), getattr(log, f.name)
        if isinstance(b, np.ndarray) and f.name not in ("t_ns", "gap_before"):
            assert np.array_equal(a[: log.cycles], b, equal_nan=True), f.name
    n = log.cycles
    assert new.gap_before[n] and new.gap_before[2 * n]  # the 2 ms step between copies
    # every gap of the old channels is one here (a skipped deadline is one too)
    assert not np.any(log.gap_before & ~new.gap_before[:n])
    res = replay(new)
    assert res.exact and res.n_compared > 2 * log.cycles
