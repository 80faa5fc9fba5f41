"""The safety state machine: every transition, every watchdog's bound, the ramps."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import pytest

from roller_rig.rig.config import CONFIG_DIR, load_toml
from roller_rig.rig.daemon.safety import (
    RecentCount,
    Request,
    SafetyConfig,
    SafetyData,
    SafetyInputs,
    SafetyMachine,
    SafetyOutput,
    State,
    load_safety_config,
    safety_config_from_doc,
)
from roller_rig.rig.errors import ConfigError

PERIOD = 1e-3
TAU_MAX = 2.0  # [N m] actuator limit handed to the ramps

CFG = SafetyConfig(
    laser_timeout_cycles=10,
    e2e_failure_limit=3,
    e2e_window_cycles=100,
    y_limit_m=0.004,
    psi_limit_rad=0.020,
    range_debounce_cycles=3,
    plant_heartbeat_timeout_cycles=50,
    converter_heartbeat_timeout_cycles=40,
    overrun_limit=5,
    enable_ramp_s=0.010,  # 10 cycles
    quickstop_ramp_s=0.004,  # 4 cycles
)

OK = SafetyInputs(
    laser_age_f=0,
    laser_age_r=0,
    e2e_failures=0,
    y_f=0.001,
    psi_f=-0.002,
    y_r=-0.001,
    psi_r=0.002,
    bus_off=False,
    plant_heartbeat_age=3,
    converter_heartbeat_age=3,
    converter_fault=False,
    loop_overruns=0,
)


def bad(**changes: Any) -> SafetyInputs:
    return dataclasses.replace(OK, **changes)


def machine(cfg: SafetyConfig = CFG) -> SafetyMachine:
    return SafetyMachine(cfg, TAU_MAX, PERIOD)


def to_ready(m: SafetyMachine) -> SafetyOutput:
    out = m.step(OK)
    assert out.state == State.READY
    return out


def to_running(m: SafetyMachine, full: bool = True) -> SafetyOutput:
    to_ready(m)
    out = m.step(OK, Request.ENABLE)
    assert out.state == State.RUNNING
    if full:
        for _ in range(m.ramp_up_cycles):
            out = m.step(OK)
        assert out.torque_limit_Nm == TAU_MAX
    return out


# -- the enum the heartbeat frame carries ----------------------------------------


def test_state_values_match_the_heartbeat_encoding() -> None:
    assert [(s.name, s.value) for s in State] == [
        ("DISABLED", 0),
        ("READY", 1),
        ("RUNNING", 2),
        ("QUICKSTOP", 3),
        ("FAULT", 4),
        ("ESTOP", 5),
    ]


def test_requests_parse_from_the_operator_words() -> None:
    assert Request("enable") is Request.ENABLE
    assert Request("reset") is Request.RESET
    with pytest.raises(ValueError):
        Request("fly")


# -- transitions -----------------------------------------------------------------


def test_starts_disabled_and_becomes_ready_when_healthy() -> None:
    m = machine()
    assert m.data.state == State.DISABLED
    out = m.step(bad(laser_age_f=10**6))  # nothing received yet
    assert out.state == State.DISABLED
    assert out.transition is None
    assert out.torque_limit_Nm == 0.0 and not out.controller_active
    out = m.step(OK)
    assert out.state == State.READY
    assert out.transition is not None
    assert (out.transition.from_state, out.transition.to_state) == (State.DISABLED, State.READY)
    assert out.transition.reason == "all watchdogs healthy"
    assert out.torque_limit_Nm == 0.0 and not out.controller_active


def test_disabled_does_not_fault_on_watchdogs() -> None:
    m = machine()
    for _ in range(100):
        out = m.step(bad(bus_off=True, laser_age_r=10**6))
        assert out.state == State.DISABLED


def test_enable_refused_when_not_ready_names_the_cause() -> None:
    m = machine()
    out = m.step(bad(bus_off=True), Request.ENABLE)
    assert out.state == State.DISABLED
    assert out.request_result is not None
    assert not out.request_result.accepted
    assert str(out.request_result) == "refused: not ready: CAN bus-off"


def test_enable_in_the_cycle_disabled_becomes_ready_is_refused_with_retry() -> None:
    m = machine()
    out = m.step(OK, Request.ENABLE)
    assert out.state == State.READY
    assert out.request_result is not None and not out.request_result.accepted
    assert "retry" in out.request_result.reason


def test_enable_ramps_the_torque_limit_up_linearly() -> None:
    m = machine()
    to_ready(m)
    assert m.ramp_up_cycles == 10
    out = m.step(OK, Request.ENABLE)
    assert out.state == State.RUNNING
    assert out.transition is not None and out.transition.from_state == State.READY
    assert out.request_result is not None and out.request_result.accepted
    assert str(out.request_result) == "accepted"
    assert out.controller_active
    limits = [out.torque_limit_Nm]
    for _ in range(12):
        out = m.step(OK)
        limits.append(out.torque_limit_Nm)
        assert out.transition is None and out.controller_active
    expected = [TAU_MAX * min(k, 10) / 10 for k in range(13)]
    assert limits == pytest.approx(expected, abs=1e-15)
    assert limits[0] == 0.0 and limits[10] == TAU_MAX and limits[12] == TAU_MAX


def test_zero_enable_ramp_gives_full_limit_one_cycle_after_enable() -> None:
    m = machine(dataclasses.replace(CFG, enable_ramp_s=0.0))
    to_ready(m)
    assert m.step(OK, Request.ENABLE).torque_limit_Nm == 0.0
    assert m.step(OK).torque_limit_Nm == TAU_MAX


def test_disable_from_running_goes_to_ready_with_zero_torque() -> None:
    m = machine()
    to_running(m)
    out = m.step(OK, Request.DISABLE)
    assert out.state == State.READY
    assert out.torque_limit_Nm == 0.0 and not out.controller_active
    assert out.transition is not None and out.transition.to_state == State.READY
    assert out.request_result is not None and out.request_result.accepted


def test_running_at_full_limit_returns_a_steady_output() -> None:
    m = machine()
    to_running(m)
    a = m.step(OK)
    b = m.step(OK)
    assert a == b
    assert a.state == State.RUNNING and a.torque_limit_Nm == TAU_MAX
    assert a.transition is None and a.request_result is None


def test_quickstop_from_full_limit_ramps_down_then_disabled() -> None:
    m = machine()
    to_running(m)
    assert m.ramp_down_cycles == 4
    out = m.step(OK, Request.QUICKSTOP)
    assert out.state == State.QUICKSTOP and out.controller_active
    assert out.transition is not None and out.transition.from_state == State.RUNNING
    limits = [out.torque_limit_Nm]
    states: list[State] = [out.state]
    for _ in range(5):
        out = m.step(OK)
        limits.append(out.torque_limit_Nm)
        states.append(out.state)
    assert limits == pytest.approx([2.0, 1.5, 1.0, 0.5, 0.0, 0.0], abs=1e-15)
    assert states == [State.QUICKSTOP] * 4 + [State.DISABLED, State.READY]


def test_quickstop_from_part_of_the_ramp_keeps_the_rate() -> None:
    m = machine()
    to_running(m, full=False)  # limit 0 on the enable cycle
    for _ in range(5):
        out = m.step(OK)
    assert out.torque_limit_Nm == pytest.approx(1.0)  # half way
    out = m.step(OK, Request.QUICKSTOP)
    assert out.torque_limit_Nm == pytest.approx(1.0)
    # half the limit at the full-scale rate (0.5 N m per cycle): two cycles to zero
    out1 = m.step(OK)
    out2 = m.step(OK)
    assert out1.state == State.QUICKSTOP and out1.torque_limit_Nm == pytest.approx(0.5)
    assert out2.state == State.DISABLED and out2.torque_limit_Nm == 0.0
    assert out2.transition is not None
    assert out2.transition.reason == "quickstop complete: torque limit at zero"


def test_quickstop_on_the_enable_cycle_ends_next_cycle() -> None:
    m = machine()
    to_running(m, full=False)
    out = m.step(OK, Request.QUICKSTOP)
    assert out.state == State.QUICKSTOP and out.torque_limit_Nm == 0.0
    assert m.step(OK).state == State.DISABLED


def test_disable_during_quickstop_goes_to_disabled_at_once() -> None:
    m = machine()
    to_running(m)
    m.step(OK, Request.QUICKSTOP)
    out = m.step(OK, Request.DISABLE)
    assert out.state == State.DISABLED and out.torque_limit_Nm == 0.0
    assert out.request_result is not None and out.request_result.accepted


@pytest.mark.parametrize("start", ["DISABLED", "READY", "RUNNING", "QUICKSTOP", "FAULT"])
def test_estop_from_every_state(start: str) -> None:
    m = machine()
    if start == "DISABLED":
        m.step(bad(bus_off=True))
    elif start == "READY":
        to_ready(m)
    elif start == "RUNNING":
        to_running(m)
    elif start == "QUICKSTOP":
        to_running(m)
        m.step(OK, Request.QUICKSTOP)
    else:
        to_running(m)
        m.step(bad(bus_off=True))
    assert m.data.state == State[start]
    out = m.step(OK, Request.ESTOP)
    assert out.state == State.ESTOP
    assert out.torque_limit_Nm == 0.0 and not out.controller_active
    assert out.transition is not None and out.transition.from_state == State[start]
    assert out.transition.reason == "estop requested by the operator"
    assert out.request_result is not None and out.request_result.accepted
    # latched: stays ESTOP with healthy inputs, and a second estop changes nothing
    out = m.step(OK, Request.ESTOP)
    assert out.state == State.ESTOP and out.transition is None
    for req in (Request.ENABLE, Request.DISABLE, Request.QUICKSTOP):
        out = m.step(OK, req)
        assert out.state == State.ESTOP
        assert out.request_result is not None and not out.request_result.accepted


def test_estop_wins_over_a_watchdog_trip_in_the_same_cycle() -> None:
    m = machine()
    to_running(m)
    out = m.step(bad(bus_off=True), Request.ESTOP)
    assert out.state == State.ESTOP


def test_reset_from_estop_goes_to_disabled_then_ready() -> None:
    m = machine()
    to_running(m)
    m.step(OK, Request.ESTOP)
    out = m.step(OK, Request.RESET)
    assert out.state == State.DISABLED
    assert out.transition is not None and out.transition.from_state == State.ESTOP
    assert m.step(OK).state == State.READY


def test_reset_from_estop_while_unhealthy_stays_disabled() -> None:
    m = machine()
    to_running(m)
    m.step(OK, Request.ESTOP)
    assert m.step(bad(bus_off=True), Request.RESET).state == State.DISABLED
    assert m.step(bad(bus_off=True)).state == State.DISABLED


def test_fault_latches_until_reset_and_reset_is_refused_while_the_cause_persists() -> None:
    m = machine()
    to_running(m)
    out = m.step(bad(bus_off=True))
    assert out.state == State.FAULT and out.fault == "CAN bus-off"
    assert out.torque_limit_Nm == 0.0 and not out.controller_active
    assert out.transition is not None and out.transition.reason == "CAN bus-off"
    # healthy again: still FAULT, still zero torque
    for _ in range(20):
        out = m.step(OK)
        assert out.state == State.FAULT and out.torque_limit_Nm == 0.0
    # enable refused in FAULT
    out = m.step(OK, Request.ENABLE)
    assert out.request_result is not None and not out.request_result.accepted
    assert "reset the fault first" in out.request_result.reason
    # reset refused while a cause is present (any cause, named)
    out = m.step(bad(laser_age_r=99), Request.RESET)
    assert out.state == State.FAULT
    assert out.request_result is not None and not out.request_result.accepted
    assert out.request_result.reason.startswith(
        "fault persists: no valid laser frame from the rear"
    )
    out = m.step(OK, Request.RESET)
    assert out.state == State.DISABLED
    assert out.request_result is not None and out.request_result.accepted
    assert out.transition is not None
    assert out.transition.reason == "fault reset by the operator (was: CAN bus-off)"
    assert out.fault == ""
    assert m.step(OK).state == State.READY


def test_reset_is_refused_while_a_value_is_out_of_range_even_before_the_debounce() -> None:
    m = machine()
    to_running(m)
    m.step(bad(bus_off=True))
    out = m.step(bad(y_f=0.0041), Request.RESET)  # one sample: below the debounce
    assert out.state == State.FAULT
    assert out.request_result is not None
    assert out.request_result.reason.startswith(
        "fault persists: out of range for 1 cycle(s): |y_f|"
    )


def test_the_first_cause_is_kept_while_in_fault() -> None:
    m = machine()
    to_running(m)
    m.step(bad(converter_fault=True))
    out = m.step(bad(bus_off=True))
    assert out.fault == "converter fault"


@pytest.mark.parametrize(
    ("state", "request_", "reason_part"),
    [
        (State.DISABLED, Request.DISABLE, "not running (state DISABLED)"),
        (State.DISABLED, Request.QUICKSTOP, "not running (state DISABLED)"),
        (State.DISABLED, Request.RESET, "nothing to reset (state DISABLED)"),
        (State.READY, Request.DISABLE, "not running (state READY)"),
        (State.READY, Request.QUICKSTOP, "not running (state READY)"),
        (State.READY, Request.RESET, "nothing to reset (state READY)"),
        (State.RUNNING, Request.ENABLE, "already RUNNING"),
        (State.RUNNING, Request.RESET, "nothing to reset (state RUNNING)"),
        (State.QUICKSTOP, Request.ENABLE, "quickstop in progress"),
        (State.QUICKSTOP, Request.QUICKSTOP, "quickstop already in progress"),
        (State.QUICKSTOP, Request.RESET, "nothing to reset (state QUICKSTOP)"),
        (State.FAULT, Request.DISABLE, "not running (state FAULT)"),
        (State.FAULT, Request.QUICKSTOP, "not running (state FAULT)"),
        (State.ESTOP, Request.ENABLE, "in ESTOP; reset first"),
    ],
)
def test_requests_refused_in_the_wrong_state(
    state: State, request_: Request, reason_part: str
) -> None:
    start = SafetyData(
        state=state,
        ramp_k=10,
        qs_cycles=4,
        qs_from=1.0,
        fault="converter fault" if state == State.FAULT else "",
        limit_fraction=1.0 if state in (State.RUNNING, State.QUICKSTOP) else 0.0,
    )
    m, twin = machine(), machine()
    m.reset_machine(start)
    twin.reset_machine(start)
    out = m.step(OK, request_)
    assert out.request_result is not None
    assert not out.request_result.accepted
    assert reason_part in out.request_result.reason
    assert str(out.request_result).startswith("refused: ")
    # a refused request changes nothing: the same as a cycle without a request
    expected = twin.step(OK)
    assert dataclasses.replace(out, request_result=None) == expected
    assert m.data == twin.data


def test_a_request_in_the_cycle_of_a_trip_is_refused_with_the_fault() -> None:
    m = machine()
    to_running(m)
    out = m.step(bad(converter_fault=True), Request.QUICKSTOP)
    assert out.state == State.FAULT
    assert out.request_result is not None
    assert out.request_result.reason == "watchdog fault: converter fault"


# -- watchdog bounds, exactly ----------------------------------------------------


def _first_fault_cycle(m: SafetyMachine, seq: list[SafetyInputs]) -> int | None:
    for i, inp in enumerate(seq):
        if m.step(inp).state == State.FAULT:
            return i
    return None


@pytest.mark.parametrize("bridge", ["f", "r"])
def test_laser_timeout_faults_exactly_n_cycles_after_the_last_frame(bridge: str) -> None:
    n = CFG.laser_timeout_cycles
    m = machine()
    to_running(m)
    # cycle 0 had the last valid frame (age 0); the driver's age counts up from there
    seq = [bad(**{f"laser_age_{bridge}": age}) for age in range(0, n + 5)]
    assert _first_fault_cycle(m, seq) == n
    assert f"for {n} cycles (limit {n})" in m.data.fault


def test_laser_jitter_below_the_limit_never_faults() -> None:
    m = machine()
    to_running(m)
    n = CFG.laser_timeout_cycles
    seq = [bad(laser_age_f=age % n, laser_age_r=(age + 3) % n) for age in range(500)]
    assert _first_fault_cycle(m, seq) is None


def test_e2e_failures_fault_in_the_cycle_the_count_exceeds_the_limit() -> None:
    m = machine()
    to_running(m)
    seq = [bad(e2e_failures=k) for k in range(CFG.e2e_failure_limit + 3)]
    assert _first_fault_cycle(m, seq) == CFG.e2e_failure_limit + 1
    assert m.data.fault == "4 end-to-end check failures (more than 3)"


@pytest.mark.parametrize(
    ("name", "value"),
    [("y_f", 0.0041), ("y_r", -0.0041), ("psi_f", 0.0201), ("psi_r", -0.0201)],
)
def test_range_faults_on_the_debounce_th_consecutive_cycle(name: str, value: float) -> None:
    m = machine()
    to_running(m)
    seq = [bad(**{name: value})] * 10
    assert _first_fault_cycle(m, seq) == CFG.range_debounce_cycles - 1
    assert m.data.fault.startswith(f"out of range for 3 cycle(s): |{name}|")


def test_range_limit_itself_is_inside() -> None:
    m = machine()
    to_running(m)
    seq = [bad(y_f=0.004, y_r=-0.004, psi_f=0.020, psi_r=-0.020)] * 10
    assert _first_fault_cycle(m, seq) is None


def test_range_debounce_restarts_after_an_in_range_sample() -> None:
    m = machine()
    to_running(m)
    out_ = bad(y_f=0.005)
    seq = [out_, out_, OK, out_, out_, OK] * 10
    assert _first_fault_cycle(m, seq) is None
    assert _first_fault_cycle(m, [out_, out_, out_]) == 2


def test_nan_measurement_counts_as_out_of_range() -> None:
    m = machine()
    to_running(m)
    assert _first_fault_cycle(m, [bad(psi_r=math.nan)] * 5) == 2
    assert "psi_r" in m.data.fault


def test_range_debounce_of_one_faults_on_the_first_sample() -> None:
    m = machine(dataclasses.replace(CFG, range_debounce_cycles=1))
    to_running(m)
    assert _first_fault_cycle(m, [bad(y_r=0.01)]) == 0


def test_bus_off_faults_in_the_same_cycle() -> None:
    m = machine()
    to_running(m)
    assert _first_fault_cycle(m, [OK, OK, bad(bus_off=True)]) == 2


def test_plant_heartbeat_faults_when_its_age_reaches_the_timeout() -> None:
    n = CFG.plant_heartbeat_timeout_cycles
    m = machine()
    to_running(m)
    seq = [bad(plant_heartbeat_age=a) for a in range(n + 3)]
    assert _first_fault_cycle(m, seq) == n
    assert m.data.fault == f"plant heartbeat lost for {n} cycles (limit {n})"


def test_converter_heartbeat_faults_when_its_age_reaches_the_timeout() -> None:
    n = CFG.converter_heartbeat_timeout_cycles
    m = machine()
    to_running(m)
    seq = [bad(converter_heartbeat_age=a) for a in range(n + 3)]
    assert _first_fault_cycle(m, seq) == n


def test_converter_fault_faults_in_the_same_cycle() -> None:
    m = machine()
    to_running(m)
    assert _first_fault_cycle(m, [OK, bad(converter_fault=True)]) == 1


def test_loop_overruns_fault_when_above_the_limit() -> None:
    m = machine()
    to_running(m)
    seq = [bad(loop_overruns=k) for k in range(CFG.overrun_limit + 3)]
    assert _first_fault_cycle(m, seq) == CFG.overrun_limit + 1
    assert m.data.fault == "6 loop overruns in the overrun window (more than 5)"


@pytest.mark.parametrize("start", ["READY", "QUICKSTOP"])
def test_watchdogs_also_fault_from_ready_and_quickstop(start: str) -> None:
    m = machine()
    if start == "READY":
        to_ready(m)
    else:
        to_running(m)
        m.step(OK, Request.QUICKSTOP)
    out = m.step(bad(bus_off=True))
    assert out.state == State.FAULT and out.torque_limit_Nm == 0.0
    assert out.transition is not None and out.transition.from_state == State[start]


def test_the_machine_is_deterministic() -> None:
    seq: list[tuple[SafetyInputs, Request | None]] = [(OK, None), (OK, Request.ENABLE)]
    seq += [(OK, None)] * 12 + [(bad(y_f=0.01), None)] * 4 + [(OK, Request.RESET)]
    seq += [(OK, None), (OK, Request.ENABLE)] + [(OK, None)] * 3 + [(OK, Request.QUICKSTOP)]
    seq += [(OK, None)] * 6
    a, b = machine(), machine()
    assert [a.step(i, r) for i, r in seq] == [b.step(i, r) for i, r in seq]
    assert a.data == b.data


def test_bad_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="torque_limit_Nm"):
        SafetyMachine(CFG, 0.0, PERIOD)
    with pytest.raises(ValueError, match="period_s"):
        SafetyMachine(CFG, TAU_MAX, math.nan)


# -- configuration ---------------------------------------------------------------


def test_shipped_safety_config_loads_with_the_documented_values() -> None:
    cfg = load_safety_config()
    assert cfg.y_limit_m == 0.004
    assert cfg.psi_limit_rad == 0.020
    doc = load_toml(CONFIG_DIR / "safety.toml")
    assert set(doc["safety"]) == {f.name for f in dataclasses.fields(SafetyConfig)}


def test_every_shipped_safety_value_carries_a_comment() -> None:
    lines = (CONFIG_DIR / "safety.toml").read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert i > 0 and lines[i - 1].lstrip().startswith("#"), line


def test_unknown_missing_and_out_of_range_keys_are_refused(tmp_path: Path) -> None:
    good = load_toml(CONFIG_DIR / "safety.toml")
    doc = {"safety": dict(good["safety"], y_limt_m=1.0)}
    with pytest.raises(ConfigError, match=r"unknown key.*'y_limt_m'"):
        safety_config_from_doc(doc, "test [safety]")
    table = dict(good["safety"])
    del table["psi_limit_rad"]
    with pytest.raises(ConfigError, match="missing key 'psi_limit_rad'"):
        safety_config_from_doc({"safety": table}, "test [safety]")
    doc = {"safety": dict(good["safety"], y_limit_m=-0.001)}
    with pytest.raises(ConfigError, match=re.escape("'y_limit_m' = -0.001 m is out of range")):
        safety_config_from_doc(doc, "test [safety]")
    p = tmp_path / "s.toml"
    p.write_text("[safety]\nlaser_timeout_cycles = 0\n")
    with pytest.raises(ConfigError, match=r"s\.toml \[safety\]"):
        load_safety_config(p)


# -- the windowed count for the end-to-end failures -------------------------------


def test_recent_count_counts_the_growth_over_the_window() -> None:
    rc = RecentCount(3)
    totals = [5, 5, 6, 8, 8, 8, 8, 9, 9, 12]
    got = [rc.update(t) for t in totals]
    # the first total is the baseline; then per-cycle deltas 0,1,2,0,0,0,1,0,3
    assert got == [0, 0, 1, 3, 3, 2, 0, 1, 1, 4]
    assert rc.count == 4


def test_recent_count_survives_a_counter_restart() -> None:
    rc = RecentCount(4)
    assert [rc.update(t) for t in (10, 12, 0, 1)] == [0, 2, 2, 3]


def test_recent_count_drives_the_e2e_watchdog() -> None:
    m = machine()
    to_running(m)
    rc = RecentCount(CFG.e2e_window_cycles)
    total = 0
    for k in range(1000):
        if k % 40 == 0:  # one failure every 40 cycles: at most 3 in any 100
            total += 1
        out = m.step(bad(e2e_failures=rc.update(total)))
        assert out.state == State.RUNNING, k
    total += 10
    assert m.step(bad(e2e_failures=rc.update(total))).state == State.FAULT


def test_recent_count_refuses_an_empty_window() -> None:
    with pytest.raises(ValueError, match="window"):
        RecentCount(0)


def test_stuck_sensor_faults_at_exactly_n_repeated_frames() -> None:
    cfg = dataclasses.replace(CFG, laser_frozen_cycles=10)
    for field in ("laser_frozen_f", "laser_frozen_r"):
        m = machine(cfg)
        to_running(m)
        seq = [bad(**{field: k}) for k in range(1, 13)]
        assert _first_fault_cycle(m, seq) == 9  # the input reaching 10
        assert "stuck sensor" in (m.step(bad(**{field: 10})).fault or "")
    # 0 switches it off
    m = machine(dataclasses.replace(CFG, laser_frozen_cycles=0))
    to_running(m)
    assert _first_fault_cycle(m, [bad(laser_frozen_f=10_000)] * 5) is None


# -- a second controller on the bus ------------------------------------------------


def test_a_second_controller_faults_first_and_names_both_instances() -> None:
    m = machine()
    to_running(m)
    # also bus-off: the second controller is the cause named (it comes first)
    out = m.step(
        bad(foreign_controller_frames=3, foreign_instance=0xB0B0, own_instance=0xA11C, bus_off=True)
    )
    assert out.state == State.FAULT and out.torque_limit_Nm == 0.0
    assert out.fault == (
        "second controller on the bus: instance 0x0000B0B0 beside 0x0000A11C "
        f"(3 of its frames in the last {CFG.e2e_window_cycles} cycles)"
    )
    # a torque frame only (no readable heartbeat): no id, the count and our own id
    m2 = machine()
    to_ready(m2)
    out = m2.step(bad(foreign_controller_frames=1, own_instance=0xA11C))
    assert out.state == State.FAULT
    assert out.fault.startswith(
        "second controller on the bus: 1 TORQUE_CMD/CTRL_HEARTBEAT frame(s) that this "
        "controller (instance 0x0000A11C) did not send"
    )


def test_reset_is_refused_while_the_second_controller_sends() -> None:
    m = machine()
    to_ready(m)
    m.step(bad(foreign_controller_frames=1))
    out = m.step(bad(foreign_controller_frames=1), Request.RESET)
    assert out.state == State.FAULT and out.request_result is not None
    assert not out.request_result.accepted
    assert out.request_result.reason.startswith("fault persists: second controller on the bus")
    out = m.step(OK, Request.RESET)
    assert out.state == State.DISABLED and out.request_result is not None
    assert out.request_result.accepted
