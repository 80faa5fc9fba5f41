"""The channel catalogues (rig/daemon/channels.py, rig/sim/channels.py): each recorded
channel is declared once, and everything that records or reads a channel takes its
topic and fields from there.

- the recorder holds exactly the catalogue's channels, with its fields and schema;
- each row builder gives one value per field, of the field's JSON type;
- no module of rig/ outside the catalogues spells a catalogue topic;
- a catalogue with renamed topics and fields (in a fresh interpreter) still records,
  replays exactly, plots the demo and estimates the FRF: nothing reads the old names.
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from roller_rig.control.cascade import RESET_STATE, step
from roller_rig.drivers.can_rig import RigHealth
from roller_rig.rig.daemon import channels as daemon_channels
from roller_rig.rig.daemon.safety import SafetyInputs, SafetyOutput, State, Transition
from roller_rig.rig.recording.catalogue import FrameChannel, RecordChannel
from roller_rig.rig.recording.recorder import FRAME_FIELDS, Recorder, RecorderConfig
from roller_rig.rig.runtime.stats import LoopStats
from roller_rig.rig.signals import LaserMeasurement, LateralReference, TorqueCommand
from roller_rig.rig.sim import channels as sim_channels

ROOT = Path(__file__).resolve().parents[1]
CATALOGUES = (ROOT / "rig" / "daemon" / "channels.py", ROOT / "rig" / "sim" / "channels.py")
RECORDER = (ROOT / "rig" / "recording" / "recorder.py", ROOT / "rig" / "recording" / "schema.py")
"""Declare the recorder's own status channel (RECORDER_STATUS_TOPIC, schema.py) and the
default topics of its transition and fault helpers (recorder.py), beneath the catalogues."""

Catalogued = type[RecordChannel] | type[FrameChannel]


def _topics() -> set[str]:
    out = {c.topic for c in (*daemon_channels.RECORDED, *sim_channels.RECORDED)}
    return out | {daemon_channels.Excitation.topic, daemon_channels.RecorderCounters.topic}


@pytest.mark.parametrize(
    ("module", "bus"),
    [(daemon_channels, "can0"), (sim_channels, "vcan0")],
    ids=["daemon", "plant"],
)
def test_the_recorder_holds_exactly_the_catalogue(module: Any, bus: str) -> None:
    rec = Recorder(RecorderConfig())
    ids = module.register(rec, bus)
    specs = rec.channels
    recorded: tuple[Catalogued, ...] = module.RECORDED
    assert [s.topic for s in specs] == [c.topic for c in recorded]
    assert [s.id for s in specs] == [getattr(ids, f) for f in ids.__slots__]
    for spec, decl in zip(specs, recorded, strict=True):
        assert spec.schema_name == decl.schema
        assert spec.fields == decl.names()
        if issubclass(decl, FrameChannel):
            assert spec.kind == "frame" and spec.metadata["direction"] == decl.direction
            assert spec.metadata["bus"] == bus and spec.fields == FRAME_FIELDS
        else:
            props = spec.schema["properties"]
            for f in decl.fields:
                assert props[f.name]["type"] == f.type
                if f.unit:
                    assert f"[{f.unit}]" in props[f.name]["description"]


def test_the_daemon_registers_the_catalogue(tmp_path: Path) -> None:
    from test_daemon import make_config

    from roller_rig.rig.daemon.daemon import Daemon

    d = Daemon(make_config(tmp_path), apply_rt=False)
    try:
        topics = [s.topic for s in d.recorder.channels]
    finally:
        d.stop()
    assert topics == [c.topic for c in daemon_channels.RECORDED]


_PY_TYPE = {"number": float, "integer": int, "boolean": bool, "string": str}


def _check_row(decl: type[RecordChannel], row: tuple[Any, ...]) -> None:
    assert len(row) == len(decl.fields), decl.topic
    for f, v in zip(decl.fields, row, strict=True):
        want = _PY_TYPE[f.type]
        ok = type(v) is want or (want is float and type(v) is int and not isinstance(v, bool))
        assert ok, f"{decl.topic}.{f.name}: {v!r} is not a JSON {f.type}"


def test_each_daemon_row_has_one_value_of_its_type_per_field() -> None:
    from roller_rig.rig.daemon.config import load_rig_config

    cfg = load_rig_config()
    m = LaserMeasurement(0.001, 0.002, -0.001, 0.0)
    ref = LateralReference(0.001, 0.0)
    _state, ctl = step(cfg.controller, RESET_STATE, m, ref, 10.0, True)
    inputs = SafetyInputs(0, 1, 2, m.y_f, m.psi_f, m.y_r, m.psi_r, False, 3, 4, False, 0)
    out = SafetyOutput(State.RUNNING, 10.0, True, None, None, "")
    tr = Transition(State.RUNNING, State.FAULT, "laser timeout")
    stats = LoopStats(10, 10, 1e-3)
    stats.record(1_000_000, 20_000, 30_000, 40_000, 50_000, 0)
    health = RigHealth(
        t=1.0, laser_cycles_f=0, laser_cycles_r=0, laser_stale=False, motor_stale=False,
        roller_stale=False, e2e=(), e2e_errors=1, bus_off=False, error_frames=0, tx_drops=0,
        tx_errors=0, rx_errors=0, cmd_clamped=0, cmd_invalid=0, plant_heartbeat_age=0.01,
        converter_heartbeat_age=0.02, plant_state=1, plant_overruns=0,
        fault_injection_active=False, converter_state=(1, 1, 1, 1),
    )
    summary = stats.summary()
    assert summary is not None
    c = daemon_channels
    _check_row(c.Laser, c.Laser.row(m, inputs, True))
    _check_row(c.Reference, c.Reference.row(ref, (0.002, 0.0)))
    _check_row(c.Cascade, c.Cascade.row(ctl))
    _check_row(c.Torque, c.Torque.row(TorqueCommand(1.0, -1.0), out))
    _check_row(c.Safety, c.Safety.row(out, inputs))
    _check_row(c.Transitions, c.Transitions.row(tr))
    _check_row(c.Faults, c.Faults.row(tr))
    timing = c.Timing.row(1e-3, stats, 250_000)
    _check_row(c.Timing, timing)
    assert timing[1:6] == pytest.approx((20e-6, 30e-6, 40e-6, 50e-6, 250e-6))  # last cycle
    assert math.isnan(c.Timing.row(1e-3, stats, -1)[5])  # no laser frame: NaN
    _check_row(c.LoopSummary, c.LoopSummary.row(summary))
    _check_row(c.BusHealth, c.BusHealth.row(health))
    _check_row(c.Operator, c.Operator.row("enable", "{}", True, "ok"))


def test_each_plant_row_has_one_value_of_its_type_per_field() -> None:
    import numpy as np

    stats = LoopStats(10, 10, 1e-3)
    stats.record(1_000_000, 20_000, 30_000, 40_000, 50_000, 0)
    c = sim_channels
    _check_row(c.ModelState, c.ModelState.row(0.5, 2.0, np.zeros(12)))
    _check_row(c.Torque, c.Torque.row((1.0, -1.0, 0.5, -0.5), [1.0, -1.0, 0.5, -0.5], 1.0,
                                      0.5, True, 3))
    _check_row(c.Laser, c.Laser.row([0.001, 0.0, 0.0, 0.0], [0, 0], True, False))
    _check_row(c.Timing, c.Timing.row(1e-3, stats, 0, 1, 2, 1, 7))
    _check_row(c.Faults, c.Faults.row("drop", "applied: drop LASER_F"))


def _topic_literals(path: Path, topics: set[str]) -> list[str]:
    """Every string constant of ``path`` (docstrings and f-string parts included) that
    is one of ``topics``."""
    tree = ast.parse(path.read_text(), str(path))
    return [
        f"{path.name}:{node.lineno}: {node.value!r}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
        and node.value in topics
    ]


def test_no_module_outside_the_catalogues_spells_a_topic() -> None:
    topics = _topics()
    assert "/meas/laser" in topics and "/plant/state" in topics  # the scan looks for these
    found = [
        hit
        for path in sorted((ROOT / "rig").rglob("*.py"))
        if path not in CATALOGUES and path not in RECORDER
        for hit in _topic_literals(path, topics)
    ]
    assert found == [], "topics spelled outside the catalogues:\n" + "\n".join(found)


def test_the_scan_finds_a_spelled_topic(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text('import x\nx.load_topic(path, "/cmd/torque")\n')
    assert _topic_literals(bad, _topics()) == ["bad.py:2: '/cmd/torque'"]


RENAMED = textwrap.dedent(
    """
    import dataclasses, json, sys
    from pathlib import Path

    # One edit per name, in the catalogue, before anything else reads it.
    from roller_rig.rig.daemon import channels as ch

    def rename(field, new):
        object.__setattr__(field, "name", new)  # as if edited in channels.py

    ch.Laser.topic = "/sensors/laser"
    ch.Torque.topic = "/out/torque"
    ch.Reference.topic = "/ref/lateral_renamed"
    ch.Safety.topic = "/rig/safety_renamed"
    ch.Cascade.topic = "/ctrl/internals"
    rename(ch.Laser.y_f, "y_front")
    rename(ch.Laser.y_r, "y_rear")
    rename(ch.Torque.tau_f, "tau_front")
    rename(ch.Torque.torque_limit, "tau_limit")
    rename(ch.Reference.y_ref_f, "yref_front")
    rename(ch.Safety.controller_active, "active")
    rename(ch.Cascade.valid_f, "ok_front")
    rename(ch.Cascade.integrator_r, "int_rear")

    sys.path.insert(0, sys.argv[2])  # tests/: the daemon tests' fake plant
    from test_daemon import Rig, _ready, make_config

    from roller_rig.rig.cli import main
    from roller_rig.rig.daemon.safety import Request
    from roller_rig.rig.recording import reader as logread
    from roller_rig.rig.tools.demo import DemoScenario, _summarise
    from roller_rig.rig.tools.replay import load_replay_log, replay

    work = Path(sys.argv[1])
    r = Rig(make_config(work, record=True))
    try:
        path = Path(r.daemon.recorder.status().path)
        _ready(r)
        r.request(Request.ENABLE)
        r.step(200)
        r.daemon.set_reference(0.002, 0.002)
        r.step(800)
    finally:
        r.close()
    info = logread.read_info(path)
    fields = {c.topic: list(c.fields) for c in info.channels}
    replayed = replay(load_replay_log(path))
    demo = _summarise(path, None, work, DemoScenario(step_y=0.002), (), lambda s: None)
    frf = main(["frf", "--log", str(path), "--json", str(work / "frf.json")])
    print(json.dumps({
        "fields": fields,
        "exact": replayed.exact,
        "compared": replayed.n_compared,
        "cycles": replayed.log.cycles,
        "max_tau": demo.max_tau,
        "plot": str(demo.plot),
        "frf": frf,
        "frf_bins": len(json.loads((work / "frf.json").read_text())["log"]["f"]),
    }))
    """
)


def test_renamed_channels_are_recorded_and_read_under_their_new_names(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", RENAMED, str(tmp_path), str(ROOT / "tests")],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    import json

    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    fields = doc["fields"]
    assert "/meas/laser" not in fields and "/cmd/torque" not in fields
    assert fields["/sensors/laser"][:4] == ["y_front", "psi_f", "y_rear", "psi_r"]
    assert fields["/out/torque"] == ["tau_front", "tau_r", "tau_limit"]
    assert "active" in fields["/rig/safety_renamed"]
    assert {"ok_front", "int_rear"} <= set(fields["/ctrl/internals"])
    assert doc["exact"] and doc["compared"] > 900
    assert doc["max_tau"] > 0.0 and Path(doc["plot"]).stat().st_size > 10_000
    assert doc["frf"] == 0 and doc["frf_bins"] > 10
