"""The frames on vcan0, captured in candump's log format and decoded independently.

While ``rig plant`` and ``rig run`` run the closed loop on vcan0 and the reference
steps by 2 mm, python-can's ``can.Logger`` writes every frame on the bus to a ``.log``
file (candump -L format). The file is then parsed here with a regular expression and
decoded with cantools and config/rig.dbc only (not with drivers/codec.py or
drivers/e2e.py), and checked:

- ids: exactly the DBC's ten frames, each with its DBC length;
- periods: per id, the median gap within one loop period of the DBC cycle time divided
  by RIG_VCAN_RATE_SCALE (both processes run on a clock slowed by it, hil.py), the mean
  within 15 %;
- alive counters: +1 mod 16 from each frame of an id to the next, no gap;
- CRCs: every one recomputed with ``cantools.autosar.compute_profile2_crc`` and the
  frame's E2EDataIDList from the DBC;
- values: every signal inside its DBC range; the lasers' y near 0 before the
  reference command and within 5 % of 2 mm at the end; in every TORQUE_CMD the left
  wheel gets exactly minus the right wheel's raw torque; heartbeat RUNNING, converters
  ENABLED, roller AT_SPEED at the configured 2 m/s, plant RUNNING or DEGRADED.
"""

from __future__ import annotations

import itertools
import math
import re
import statistics
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import can
import cantools.autosar
import pytest

from .hil import (
    REPO,
    HilRig,
    HilSettings,
    hil_scale,
    load_dbc,
    report,
    socketcan_bus,
    start_running,
)

pytestmark = pytest.mark.vcan

STEP_M = 0.002
SAFETY = tomllib.loads((REPO / "config" / "safety.toml").read_text())["safety"]
PLANT_SIM = tomllib.loads((REPO / "config" / "plant-sim.toml").read_text())["plant_sim"]
LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3})#([0-9A-F]*)(?: [RT])?$")
"""candump -L: ``(seconds.micros) interface id#data``, standard ids and classic frames,
with the direction flag (R/T) that newer candump and python-can 4.6 append."""


@pytest.fixture(scope="module")
def capture(vcan_rate_scale: float, vcan_channel: str, pytestconfig: pytest.Config,
            tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, float, float]]:
    """(the .log file, the reference command's wall time, the clock scale)."""
    work = tmp_path_factory.mktemp("wire")
    scale = hil_scale(vcan_rate_scale)
    s = HilSettings(scale, socketcan_bus(vcan_channel), work)
    report(pytestconfig, f"plant and daemon at 1000 Hz of their clock, slowed to {scale:g}: "
           f"{s.rate_hz:g} Hz of wall-clock time")
    log = work / "capture.log"
    rig = HilRig(s)
    try:
        start_running(rig, s, float(SAFETY["enable_ramp_s"]))
        logger = can.Logger(str(log))
        with rig.capture((), extra=[logger], monitor=False):
            time.sleep(s.seconds(0.3))
            t_cmd = time.time()
            ans = rig.command("ref", {"y": STEP_M, "bridge": "both", "relative": False})
            assert ans["accepted"], ans
            time.sleep(s.seconds(1.0))  # the step settles in ~0.4 s
        logger.stop()
        tel = rig.fresh_telemetry()
        assert tel["state"] == "RUNNING", f"{tel}\n{rig.describe()}"
    finally:
        codes = rig.close()
    assert all(c == 0 for c in codes.values()), codes
    yield log, t_cmd, scale


def read_log(path: Path) -> list[tuple[float, int, bytes]]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        m = LINE.match(line)
        assert m, f"{path}:{n}: not candump log format: {line!r}"
        out.append((float(m[1]), int(m[3], 16), bytes.fromhex(m[4])))
    return out


def test_capture_decodes_with_cantools_and_the_dbc(capture: tuple[Path, float, float],
                                                   pytestconfig: pytest.Config) -> None:
    log, t_cmd, scale = capture
    frames = read_log(log)
    db = load_dbc()
    by_id: dict[int, list[tuple[float, bytes]]] = {}
    for t, fid, data in frames:
        by_id.setdefault(fid, []).append((t, data))
    names = {m.frame_id: m.name for m in db.messages}
    assert set(by_id) == set(names), (
        f"ids on the wire {sorted(map(hex, by_id))}, DBC {sorted(map(hex, names))}")
    period = 1e-3 / scale  # one loop cycle in wall-clock time
    periods: list[str] = []
    for fid, rows in sorted(by_id.items()):
        msg = db.get_message_by_frame_id(fid)
        ids = [int(x) for x in str(msg.dbc.attributes["E2EDataIDList"].value).split(",")]
        assert len(ids) == 16
        # ids and lengths
        assert all(len(d) == msg.length for _, d in rows), f"{msg.name}: wrong length"
        # periods
        expected = max(msg.cycle_time * 1e-3, 1e-3) / scale
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(rows)]
        assert len(gaps) >= 20, f"{msg.name}: only {len(gaps)} gaps captured"
        median = statistics.median(gaps)
        mean = (rows[-1][0] - rows[0][0]) / len(gaps)
        periods.append(f"{msg.name} median {median * 1e3:.2f} ms mean {mean * 1e3:.2f} ms "
                      f"(expected {expected * 1e3:.2f})")
        assert abs(median - expected) <= period + 1e-4, periods[-1]
        assert abs(mean - expected) <= 0.15 * expected, periods[-1]
        # counters +1 mod 16, CRCs by cantools.autosar
        counters = [d[1] & 0x0F for _, d in rows]
        jumps = [(k, a, b) for k, (a, b) in enumerate(itertools.pairwise(counters))
                 if b != (a + 1) % 16]
        assert not jumps, f"{msg.name}: counter jumps {jumps[:5]}"
        bad = [k for k, (_, d) in enumerate(rows)
               if cantools.autosar.compute_profile2_crc(d, ids[d[1] & 0x0F]) != d[0]]
        assert not bad, f"{msg.name}: {len(bad)} bad CRCs, first at frame {bad[0]}"
        # every signal inside its DBC range
        for _, d in rows:
            values = db.decode_message(fid, d, decode_choices=False)
            for sig in msg.signals:
                v = values[sig.name]
                assert sig.minimum <= v <= sig.maximum, f"{msg.name}.{sig.name} = {v}"
    report(pytestconfig, "; ".join(periods))

    def signal(name: str, sig: str, scaling: bool = True) -> list[tuple[float, float]]:
        fid = db.get_message_by_name(name).frame_id
        return [(t, db.decode_message(fid, d, decode_choices=False, scaling=scaling)[sig])
                for t, d in by_id[fid]]

    # the lasers follow the commanded step
    for name, sig in (("LASER_F", "y_f"), ("LASER_R", "y_r")):
        ys = signal(name, sig)
        before = [y for t, y in ys if t < t_cmd]
        end = [y for t, y in ys if t > ys[-1][0] - 0.3 / scale]
        assert before and max(abs(y) for y in before) < 0.1 * STEP_M, (sig, before[-5:])
        assert end and max(abs(y - STEP_M) for y in end) <= 0.05 * STEP_M, (sig, end[-5:])
    # right = -left on both bridges, in raw units (the 0.01 N m steps)
    torque = db.get_message_by_name("TORQUE_CMD")
    raw = [db.decode_message(torque.frame_id, d, scaling=False) for _, d in by_id[torque.frame_id]]
    asym = [r for r in raw if r["tau_fl"] != -r["tau_fr"] or r["tau_rl"] != -r["tau_rr"]]
    assert not asym, f"{len(asym)} of {len(raw)} TORQUE_CMD not equal and opposite: {asym[:3]}"
    assert any(r["tau_fr"] != 0 for r in raw), "the controller never commanded torque"
    # states and the roller
    assert {v for _, v in signal("CTRL_HEARTBEAT", "ctrl_state")} == {2}  # RUNNING
    for w in ("fr", "fl", "rr", "rl"):
        assert {v for _, v in signal(f"MOTOR_{w.upper()}", f"conv_state_{w}")} == {2}  # ENABLED
    assert {v for _, v in signal("ROLLER", "roller_state")} == {2}  # AT_SPEED
    v_R = float(PLANT_SIM["roller"]["v_R"])
    assert all(math.isclose(v, v_R, abs_tol=1e-3) for _, v in signal("ROLLER", "v_R"))
    assert {v for _, v in signal("PLANT_STATUS", "plant_state")} <= {1, 2}  # RUNNING/DEGRADED
