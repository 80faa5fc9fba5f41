"""The plant simulator and the daemon as separate processes on vcan0.

``rig plant`` and ``rig run`` talk over python-can's socketcan interface on vcan0; the
test drives the daemon through its zenoh operator interface and the plant through its
zenoh fault commands, and reads the bus itself with a third socket (tests/vcan/hil.py).

- The closed loop tracks the 2 mm lateral step: both y (the LASER_F/LASER_R frames on
  the wire, decoded with cantools) inside 5 % of the step for HOLD_S, reached within the
  scaled settling bound.
- Each injected fault (dropped laser frames, corrupted CRC, frozen counter, stuck
  sensor) drives the daemon to FAULT within its bound of docs/safety.md, counted in
  daemon cycles on the wire (one TORQUE_CMD per cycle), with zero torque in every
  TORQUE_CMD frame from the FAULT cycle on.

Both processes run their nominal 1 kHz configuration on a clock slowed by
RIG_VCAN_RATE_SCALE (hil.py: 150 Hz of wall-clock time in the VM, 1 kHz natively); every
wall-clock bound here is the nominal one divided by the scale. After a FAULT the
uncontrolled plant leaves the 4 mm range within a few tenths of a second and the
simulator has no way to put it back, so a FAULT ends a pair: each FAULT case after the
step starts a fresh one.
"""

from __future__ import annotations

import itertools
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from .hil import (
    REPO,
    Frame,
    HilRig,
    HilSettings,
    analyse_fault,
    crc_ok,
    data_ids,
    decode,
    hil_scale,
    load_dbc,
    report,
    socketcan_bus,
    start_running,
)

pytestmark = pytest.mark.vcan

STEP_M = 0.002
"""The reference step [m] (the paper's Figures 8 and 9)."""
BAND = 0.05
"""Tracking tolerance: 5 % of the step."""
SETTLE_S = 1.0
"""Nominal bound [s]: inside the band this long after the reference command."""
HOLD_S = 0.5
"""... and staying inside it this long [s] (physical time: the plant is real time)."""
SAFETY = tomllib.loads((REPO / "config" / "safety.toml").read_text())["safety"]


class Pairs:
    """One plant+daemon pair at a time; a FAULT makes it unusable (``dirty``)."""

    def __init__(self, settings: HilSettings, config: Any) -> None:
        self.settings = settings
        self.config = config
        self.rig: HilRig | None = None
        self.dirty = False
        self.started = 0

    def get(self) -> HilRig:
        if self.rig is not None and self.dirty:
            self.close()
        if self.rig is None:
            t0 = time.monotonic()
            self.rig = HilRig(self.settings)
            self.dirty = False
            self.started += 1
            report(self.config, f"pair {self.started} up in {time.monotonic() - t0:.1f} s")
        return self.rig

    def close(self) -> None:
        rig, self.rig = self.rig, None
        if rig is not None:
            codes = rig.close()
            assert all(c == 0 for c in codes.values()), f"exit statuses {codes}\n" + (
                rig.describe())


@pytest.fixture(scope="module")
def settings(vcan_rate_scale: float, vcan_channel: str, pytestconfig: pytest.Config,
             tmp_path_factory: pytest.TempPathFactory) -> HilSettings:
    scale = hil_scale(vcan_rate_scale)
    s = HilSettings(scale, socketcan_bus(vcan_channel), tmp_path_factory.mktemp("hil"))
    report(pytestconfig, f"plant and daemon at 1000 Hz of their clock, slowed to {scale:g}: "
           f"{s.rate_hz:g} Hz of wall-clock time, time bounds x{1 / scale:.3g}")
    return s


@pytest.fixture(scope="module")
def pairs(settings: HilSettings, pytestconfig: pytest.Config) -> Iterator[Pairs]:
    p = Pairs(settings, pytestconfig)
    try:
        yield p
    finally:
        p.close()


def laser_y(db: Any, frames: list[Frame]) -> list[tuple[float, str, float]]:
    """(kernel time [s], bridge, y [m]) of every LASER_F/LASER_R frame."""
    out = []
    for f in frames:
        if f.id in (288, 289):
            v = decode(db, f)
            out.append((f.t, "f", v["y_f"]) if f.id == 288 else (f.t, "r", v["y_r"]))
    return out


def test_closed_loop_tracks_a_2mm_step(pairs: Pairs, settings: HilSettings) -> None:
    rig = pairs.get()
    start_running(rig, settings, float(SAFETY["enable_ramp_s"]))
    db = rig.db
    k = settings.scale  # child (nominal) seconds per wall-clock second
    hold_wall = settings.seconds(HOLD_S)
    with rig.capture(("LASER_F", "LASER_R", "TORQUE_CMD")) as mon:
        time.sleep(settings.seconds(0.1))
        t_cmd = time.time()  # the kernel stamps frames with the wall clock (SO_TIMESTAMPNS)
        ans = rig.command("ref", {"y": STEP_M, "bridge": "both", "relative": False})
        assert ans["accepted"], ans
        settled_at: float | None = None
        deadline = time.monotonic() + settings.seconds(SETTLE_S + HOLD_S) + 1.0
        while time.monotonic() < deadline:
            time.sleep(0.2)
            ys = laser_y(db, mon.since(0))
            # the last sample outside the band after the command
            out = [t for t, _, y in ys if t > t_cmd and abs(y - STEP_M) > BAND * STEP_M]
            last_out = max(out) if out else t_cmd
            if ys and ys[-1][0] - last_out >= hold_wall:
                settled_at = (last_out - t_cmd) * k
                break
        frames = mon.since(0)
    tel = rig.fresh_telemetry()
    ys = [((t - t_cmd) * k, b, y) for t, b, y in laser_y(db, frames) if t > t_cmd]
    late = [(t, b, y) for t, b, y in ys if settled_at is not None and t > settled_at]
    worst = max((abs(y - STEP_M) for _, _, y in late), default=float("nan"))
    torques = [decode(db, f) for f in frames if f.id == 256]
    at_limit = sum(1 for v in torques if abs(v["tau_fr"]) >= 4.99 or abs(v["tau_rr"]) >= 4.99)
    summary = (f"loop 1000 Hz on a clock at {k:g}x ({settings.rate_hz:g} Hz wall): settled "
               f"(inside +-{BAND * STEP_M * 1e6:.0f} um for {HOLD_S} s) "
               f"{settled_at if settled_at is None else round(settled_at, 3)} s after the "
               f"command (bound {SETTLE_S:g} s; times of the plant's clock); worst |y - 2 mm| "
               f"after that {worst * 1e6:.1f} um over {len(late)} laser frames; torque at its "
               f"limit in {at_limit} of {len(torques)} TORQUE_CMD frames; state {tel['state']}")
    report(pairs.config, summary)
    assert tel["state"] == "RUNNING", f"{summary}\n{rig.describe()}"
    assert settled_at is not None and settled_at <= SETTLE_S, f"{summary}\n{rig.describe()}"
    assert len(late) >= HOLD_S * 1000.0, summary  # both lasers, 1 ms each, half of them
    bridges = {b for _, b, _ in late}
    assert bridges == {"f", "r"}, summary


# (fault, frame, nominal duration [s], bound [cycles], cause in the FAULT reason)
CASES = {
    "drop": ("drop", "LASER_F", 0.03, int(SAFETY["laser_timeout_cycles"]),
             "no valid laser frame from the front bridge"),
    "corrupt_crc": ("corrupt_crc", "LASER_R", 0.02, 0, "end-to-end check failures"),
    "freeze_counter": ("freeze_counter", "LASER_F", 0.02, 0, "end-to-end check failures"),
}


def event_frame(kind: str, db: Any, frames: list[Frame], frame_id: int) -> tuple[int, int]:
    """(index of the frame the bound counts from, index of the first faulty frame) in
    the capture, read off the wire with cantools (see each case)."""
    ids = data_ids(db)
    own = [i for i, f in enumerate(frames) if f.id == frame_id]
    limit = int(SAFETY["e2e_failure_limit"])
    if kind == "drop":
        # the last valid frame before the longest gap; the bound: N cycles after it
        gaps = [(frames[b].t - frames[a].t, a, b) for a, b in itertools.pairwise(own)]
        assert gaps, "no laser frames captured"
        _, a, _ = max(gaps)
        assert crc_ok(frames[a].data, ids[frame_id])
        return a, a
    if kind == "corrupt_crc":
        bad = [i for i in own if not crc_ok(frames[i].data, ids[frame_id])]
        assert len(bad) > limit, f"only {len(bad)} frames with a bad CRC on the wire"
        return bad[limit], bad[0]  # the failure that takes the count over the limit
    if kind == "freeze_counter":
        rep = [b for a, b in itertools.pairwise(own)
               if frames[a].data[1] & 0x0F == frames[b].data[1] & 0x0F]
        assert all(crc_ok(frames[i].data, ids[frame_id]) for i in rep)
        assert len(rep) > limit, f"only {len(rep)} repeated counters on the wire"
        return rep[limit], rep[0]
    raise AssertionError(f"unknown case {kind}")


def test_stuck_sensor_drives_the_daemon_to_fault(pairs: Pairs, settings: HilSettings) -> None:
    """A laser that repeats its value ends in FAULT within the stuck-sensor watchdog's
    bound (laser_frozen_cycles repeated frames, docs/safety.md), with zero torque."""
    rig = pairs.get()
    start_running(rig, settings, float(SAFETY["enable_ramp_s"]))
    db = rig.db
    n_bound = int(SAFETY["laser_frozen_cycles"])
    fid = rig.ids["LASER_F"]
    try:
        with rig.capture(("LASER_F", "TORQUE_CMD", "CTRL_HEARTBEAT")) as mon:
            time.sleep(settings.period_s * 20)
            start = mon.mark()
            answer = rig.fault("stuck_sensor", "LASER_F", 0.1)
            time.sleep(settings.seconds(0.1))
            frames = mon.since(0)
        rig.fault("clear")
    finally:
        pairs.dirty = rig.fresh_telemetry()["state"] != "RUNNING"
    own = [i for i, f in enumerate(frames) if f.id == fid and i >= start]
    # the first frame of a run of 5 identical payloads (y, psi, state) is the stuck one
    stuck = next((own[k] for k in range(len(own) - 4)
                  if len({(frames[i].data[1] >> 4, frames[i].data[2:])
                          for i in own[k:k + 5]}) == 1), None)
    assert stuck is not None, f"{answer}: no stuck LASER_F values on the wire"
    wf = analyse_fault(db, frames)
    assert wf.fault_cycle is not None, f"{answer}: no FAULT heartbeat on the wire"
    n = wf.fault_cycle - wf.cycle_after(stuck)
    # The watchdog counts the cycles that bring a fresh LASER_F repeating the previous
    # one (docs/safety.md); at one frame per cycle that is N frames. A guest stalled by
    # the emulating host delivers frames late and in bunches (CI runs: 12 and 15 cycles,
    # 13 frames), and frames read in the same cycle count once: so count those cycles.
    # The wire does not show when a cycle reads: a frame sent before cycle c's TORQUE_CMD
    # (c = cycle_after) is read in c, or in c + 1 when it came after c's read, so this
    # count can differ from the daemon's by the frames that arrived between a read and
    # its cycle's torque, both ways. Natively that is the +-1; in the emulated VM, whose
    # host stalls the guest and bunches frames, CI runs counted 13 and 8 (bound 10):
    # slack 4 there.
    fresh = {wf.cycle_after(j) for j in own if j > stuck}
    seen = sum(1 for c in fresh if c <= wf.fault_cycle)
    slack = 1 if settings.scale >= 1.0 else 4
    assert seen <= n_bound + slack, (
        f"{answer}: FAULT after {seen} cycles with a fresh repeated frame, {n} cycles after "
        f"the first stuck frame (bound {n_bound} + {slack})")
    assert seen >= n_bound - slack, (
        f"{answer}: FAULT after only {seen} fresh repeated cycles (bound {n_bound} - {slack})")
    assert not any(any(tau) for _, tau in wf.cycles[wf.fault_cycle:])


@pytest.mark.parametrize("case", list(CASES))
def test_fault_drives_the_daemon_to_fault_with_zero_torque(
    case: str, pairs: Pairs, settings: HilSettings
) -> None:
    kind, frame, nominal_s, bound, cause = CASES[case]
    rig = pairs.get()
    start_running(rig, settings, float(SAFETY["enable_ramp_s"]))
    db = rig.db
    hold_cycles = 20
    with rig.capture(("LASER_F", "LASER_R", "TORQUE_CMD", "CTRL_HEARTBEAT")) as mon:
        time.sleep(settings.period_s * 20)
        answer = rig.fault(kind, frame, nominal_s)
        pairs.dirty = True  # the plant leaves its range once the torque is zero
        tel = rig.wait("FAULT", lambda t: t["state"] == "FAULT",
                       settings.seconds(nominal_s + 0.5))
        time.sleep(settings.period_s * (hold_cycles + 5))
        frames = mon.since(0)
    wf = analyse_fault(db, frames)
    assert wf.fault_cycle is not None, "no FAULT heartbeat on the wire"
    ev, first_bad = event_frame(kind, db, frames, rig.ids[frame])
    e = wf.cycle_after(ev)
    n = wf.fault_cycle - e
    summary = (f"{case} ({answer}): FAULT '{tel['fault']}' {n} daemon cycle(s) after the "
               f"cycle that could first see the {'last valid' if kind == 'drop' else 'decisive'}"
               f" frame; bound {bound} (+1 for a frame arriving just after read), at "
               f"1 kHz of the daemon's clock = {bound + 1} ms)")
    report(pairs.config, summary)
    assert cause in tel["fault"], summary
    assert n <= bound + 1, summary
    if kind == "drop":  # not early either (-1: delivery order across CPUs)
        assert n >= bound - 1, summary
    else:
        assert wf.fault_cycle >= wf.cycle_after(first_bad), f"FAULT before the fault; {summary}"
    after = wf.cycles[wf.fault_cycle:]
    assert len(after) >= hold_cycles, f"only {len(after)} cycles captured after FAULT"
    nonzero = [tau for _, tau in after if any(tau)]
    assert not nonzero, f"non-zero TORQUE_CMD in FAULT: {nonzero[:5]}; {summary}"


def test_bounds_are_the_documented_ones() -> None:
    """The bounds above are docs/safety.md's defaults, read from config/safety.toml."""
    doc = (Path(REPO) / "docs" / "safety.md").read_text()
    assert f"N = {SAFETY['laser_timeout_cycles']}" in doc
    assert f"M = {SAFETY['range_debounce_cycles']}" in doc
    assert f"{SAFETY['e2e_failure_limit']} per {SAFETY['e2e_window_cycles']} cycles" in doc
    dbc = load_dbc()
    assert dbc.get_message_by_name("LASER_F").cycle_time == 1
