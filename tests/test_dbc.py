"""Loading the DBC: the project's file, and clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import pytest

from roller_rig.drivers.codec import Codec
from roller_rig.drivers.dbc import DEFAULT_DBC, load_dbc
from roller_rig.rig.errors import ConfigError

GOOD_FRAME = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 16 F: 2 A
 SG_ s : {start}|8@{order}+ (1,0) [0|255] "" A
"""


def test_project_dbc_loads_with_expected_frames() -> None:
    db = load_dbc()
    names = {m.name for m in db.messages}
    assert {
        "TORQUE_CMD",
        "LASER_F",
        "LASER_R",
        "MOTOR_FR",
        "MOTOR_FL",
        "MOTOR_RR",
        "MOTOR_RL",
        "ROLLER",
        "CTRL_HEARTBEAT",
        "PLANT_STATUS",
    } == names


def test_cycle_times_and_e2e_on_every_frame() -> None:
    codec = Codec.from_file(DEFAULT_DBC)
    periods = {f.name: f.cycle_time for f in codec.frames}
    assert periods["TORQUE_CMD"] == periods["LASER_F"] == periods["LASER_R"] == 1e-3
    for name in ("MOTOR_FR", "ROLLER", "CTRL_HEARTBEAT", "PLANT_STATUS"):
        assert periods[name] == 10e-3
    ids = [f.data_ids for f in codec.frames]
    assert all(d is not None and len(d) == 16 for d in ids)
    flat = [i for d in ids if d is not None for i in d]
    assert len(set(flat)) == len(flat), "DataIDs must be unique across frames"


def test_resolutions_and_ranges_fit_the_physics() -> None:
    codec = Codec.from_file()
    sig = {s.name: s for f in codec.frames for s in f.signals}
    for b in "fr":
        assert sig[f"y_{b}"].scale <= 1e-6 and sig[f"y_{b}"].maximum >= 0.01
        assert sig[f"y_{b}"].minimum <= -0.01
        assert sig[f"psi_{b}"].scale <= 1e-5 and sig[f"psi_{b}"].maximum >= 0.05
    for w in ("fr", "fl", "rr", "rl"):
        assert sig[f"tau_{w}"].scale <= 0.01 and sig[f"tau_{w}"].minimum <= -20
        assert sig[f"omega_{w}"].minimum <= -600 and sig[f"omega_{w}"].maximum >= 600
    assert sig["v_R"].scale <= 1e-3 and sig["v_R"].maximum >= 60 and sig["v_R"].minimum == 0
    states = dict(sig["ctrl_state"].choices)
    assert states == {
        0: "DISABLED",
        1: "READY",
        2: "RUNNING",
        3: "QUICKSTOP",
        4: "FAULT",
        5: "ESTOP",
    }


def test_missing_file_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.dbc"
    with pytest.raises(ConfigError, match=r"nope\.dbc: DBC file not found"):
        load_dbc(missing)


def test_malformed_file_names_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc {{{\n")
    with pytest.raises(ConfigError, match=r"bad\.dbc: not a valid DBC"):
        load_dbc(bad)


def test_big_endian_signal_is_refused_by_codec(tmp_path: Path) -> None:
    f = tmp_path / "be.dbc"
    f.write_text(GOOD_FRAME.format(start=7, order=0))
    with pytest.raises(ConfigError, match="big-endian"):
        Codec.from_file(f)


def test_unknown_frame_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match="known frames: CTRL_HEARTBEAT"):
        Codec.from_file().frame("NOPE")
