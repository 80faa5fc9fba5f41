"""The safety state machine, in the spirit of CiA 402 (see docs/safety.md).

States (values are what the controller's heartbeat frame carries)::

    DISABLED  0  torque zero; becomes READY by itself when every watchdog is healthy
    READY     1  torque zero, healthy, waiting for "enable"
    RUNNING   2  controller active; torque limit ramps from 0 to the actuator limit
    QUICKSTOP 3  controller active; torque limit ramps down to 0, then DISABLED
    FAULT     4  torque zero until "reset" is accepted (refused while the cause persists)
    ESTOP     5  torque zero until "reset"

:class:`SafetyMachine` is deterministic and does no I/O and reads no clock: each
cycle the loop calls :meth:`SafetyMachine.step` with the watchdog inputs and the
operator's request (or None) and gets a :class:`SafetyOutput`: the state, the torque
limit for this cycle [N m], whether the controller is active, the transition if one
happened (at most one per cycle) and the answer to the request. Transitions are
returned as data; nothing here logs. The machine's memory is a frozen
:class:`SafetyData` (``machine.data``), so it can be inspected, recorded and restored.

Time is counted in cycles: the ramps take a whole number of cycles computed once from
the loop period, and every watchdog bound is a number of cycles (docs/safety.md).
"""

from __future__ import annotations

import array
import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml


class State(enum.IntEnum):
    """Safety states; the values 0..5 are sent in the CAN heartbeat frame."""

    DISABLED = 0
    READY = 1
    RUNNING = 2
    QUICKSTOP = 3
    FAULT = 4
    ESTOP = 5


class Request(enum.StrEnum):
    """Operator requests; the values are the operator interface's command words."""

    ENABLE = "enable"
    DISABLE = "disable"
    QUICKSTOP = "quickstop"
    RESET = "reset"
    ESTOP = "estop"


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Watchdog thresholds and ramp times (``config/safety.toml``, table ``[safety]``).

    laser_timeout_cycles: FAULT when a bridge has had no valid laser frame for this
        many cycles [cycles].
    e2e_failure_limit: FAULT when the end-to-end failures within the last
        ``e2e_window_cycles`` cycles are more than this.
    e2e_window_cycles: the window the end-to-end failures are counted over [cycles]
        (:class:`RecentCount` turns the drivers' running total into that count).
    y_limit_m: flange-contact limit on |y_f|, |y_r| [m].
    psi_limit_rad: limit on |psi_f|, |psi_r| [rad].
    range_debounce_cycles: FAULT when a value is out of range on this many consecutive
        cycles [cycles] (1 = on the first sample).
    plant_heartbeat_timeout_cycles: FAULT when the plant's heartbeat is this old [cycles].
    converter_heartbeat_timeout_cycles: FAULT when the oldest converter heartbeat is
        this old [cycles].
    overrun_limit: FAULT when the loop's overruns in its overrun window are above this.
    laser_frozen_cycles: FAULT when a bridge's laser frames have repeated the same y and
        psi this many times in a row while the controller acts (a stuck sensor sends
        valid frames with no new information); 0 switches the check off [frames].
    enable_ramp_s: time of the torque-limit ramp from 0 to the actuator limit [s].
    quickstop_ramp_s: time the quickstop ramp takes from the full actuator limit to
        0 [s]; a lower limit ramps down at the same rate, so in proportionally less time.
    """

    laser_timeout_cycles: int = bounded(ge=1, le=100_000, unit="cycles")
    e2e_failure_limit: int = bounded(ge=0)
    e2e_window_cycles: int = bounded(ge=1, le=10_000_000, unit="cycles")
    y_limit_m: float = bounded(gt=0.0, le=0.05, unit="m")
    psi_limit_rad: float = bounded(gt=0.0, le=0.5, unit="rad")
    range_debounce_cycles: int = bounded(ge=1, le=100_000, unit="cycles")
    plant_heartbeat_timeout_cycles: int = bounded(ge=1, le=1_000_000, unit="cycles")
    converter_heartbeat_timeout_cycles: int = bounded(ge=1, le=1_000_000, unit="cycles")
    overrun_limit: int = bounded(ge=0)
    enable_ramp_s: float = bounded(ge=0.0, le=60.0, unit="s")
    quickstop_ramp_s: float = bounded(ge=0.0, le=60.0, unit="s")
    laser_frozen_cycles: int = bounded(ge=0, le=100_000, unit="frames", default=0)


def load_safety_config(path: str | Path | None = None, table: str = "safety") -> SafetyConfig:
    """Load :class:`SafetyConfig` from ``[table]`` of a TOML file (default config/safety.toml)."""
    p = Path(path) if path is not None else CONFIG_DIR / "safety.toml"
    return safety_config_from_doc(load_toml(p), f"{p} [{table}]", table)


def safety_config_from_doc(doc: dict[str, Any], where: str, table: str = "safety") -> SafetyConfig:
    """Build :class:`SafetyConfig` from an already loaded document (e.g. after overrides)."""
    return from_table(SafetyConfig, doc.get(table, {}), where)


@dataclass(frozen=True, slots=True)
class SafetyInputs:
    """What the watchdogs need each cycle, assembled by the caller from the drivers.

    laser_age_f, laser_age_r: cycles since the last valid laser frame of each bridge
        (0 = a valid frame was read this cycle) [cycles].
    e2e_failures: end-to-end check failures (CRC, counter, timeout) within the last
        ``e2e_window_cycles`` cycles (from :meth:`RecentCount.update`).
    y_f, y_r: measured lateral displacements [m]; psi_f, psi_r: measured yaw [rad].
    bus_off: the CAN controller is bus-off.
    plant_heartbeat_age: cycles since the plant's last heartbeat [cycles].
    converter_heartbeat_age: cycles since the oldest of the converters' last
        heartbeats [cycles].
    converter_fault: a converter reports a fault state.
    loop_overruns: loop overruns in the loop's overrun window
        (:attr:`rig.loopstats.LoopStats.window_overruns`).
    laser_frozen_f, laser_frozen_r: consecutive valid laser frames of each bridge whose
        y and psi repeated the previous frame's exactly, counted while the controller
        acts (0 otherwise) [frames].
    foreign_controller_frames: controller frames (TORQUE_CMD, CTRL_HEARTBEAT) another
        controller sent, within the last ``e2e_window_cycles`` cycles [frames].
    foreign_instance: that controller's instance id, when one of its heartbeats was
        readable (-1: unknown); own_instance: this controller's.
    """

    laser_age_f: int
    laser_age_r: int
    e2e_failures: int
    y_f: float
    psi_f: float
    y_r: float
    psi_r: float
    bus_off: bool
    plant_heartbeat_age: int
    converter_heartbeat_age: int
    converter_fault: bool
    loop_overruns: int
    laser_frozen_f: int = 0
    laser_frozen_r: int = 0
    foreign_controller_frames: int = 0
    foreign_instance: int = -1
    own_instance: int = 0


@dataclass(frozen=True, slots=True)
class Transition:
    """A change of state in one cycle, with its reason (for logs and telemetry)."""

    from_state: State
    to_state: State
    reason: str


@dataclass(frozen=True, slots=True)
class RequestResult:
    """The answer to an operator request: accepted or refused, and why."""

    request: Request
    accepted: bool
    reason: str

    def __str__(self) -> str:
        return "accepted" if self.accepted else f"refused: {self.reason}"


@dataclass(frozen=True, slots=True)
class SafetyOutput:
    """The safety machine's decision for one cycle.

    state: the state after this cycle's step.
    torque_limit_Nm: the bound on |tau_i| to apply this cycle [N m] (0 when disabled).
    controller_active: the controller runs (RUNNING, QUICKSTOP); for bumpless switching
        the caller resets or holds the controller when this changes.
    transition: the transition that happened this cycle, or None.
    request_result: the answer to this cycle's request, or None if there was none.
    fault: the cause of the current FAULT ("" outside FAULT).
    """

    state: State
    torque_limit_Nm: float
    controller_active: bool
    transition: Transition | None
    request_result: RequestResult | None
    fault: str


@dataclass(frozen=True, slots=True)
class SafetyData:
    """The safety machine's memory (state as data: inspect, record, restore).

    state: current state.
    ramp_k: cycles since enable, capped at the ramp length (RUNNING).
    qs_k: cycles since the quickstop began; qs_cycles: its length; qs_from: the torque
        limit fraction (0..1) it started from (QUICKSTOP).
    range_count: consecutive cycles with a value out of range (every state).
    fault: cause of the current FAULT ("" otherwise).
    limit_fraction: the torque limit of the last cycle as a fraction of the actuator limit.
    """

    state: State = State.DISABLED
    ramp_k: int = 0
    qs_k: int = 0
    qs_cycles: int = 0
    qs_from: float = 0.0
    range_count: int = 0
    fault: str = ""
    limit_fraction: float = 0.0


class RecentCount:
    """Events in the last ``window`` cycles, from a running total (O(1), no allocation).

    Feed it a monotonically non-decreasing total once per cycle (e.g. the drivers'
    ``RigHealth.e2e_errors``); :meth:`update` returns how much the total grew over the
    last ``window`` cycles, this cycle included. A total that goes down (a driver
    restarted its counters) counts as a fresh start from that value.
    """

    __slots__ = ("_i", "_last", "_ring", "count", "window")

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1 cycle, got {window}")
        self.window = window
        self._ring = array.array("q", bytes(8 * window))
        self._i = 0
        self._last: int | None = None
        self.count = 0
        """Events in the window after the last :meth:`update`."""

    def update(self, total: int) -> int:
        """Take this cycle's running total; return the events in the window."""
        last = self._last
        delta = 0 if last is None else total - last
        if delta < 0:
            delta = 0
        self._last = total
        i = self._i
        self.count += delta - self._ring[i]
        self._ring[i] = delta
        i += 1
        self._i = 0 if i == self.window else i
        return self.count


_ACTIVE = (State.RUNNING, State.QUICKSTOP)
_ARMED = (State.READY, State.RUNNING, State.QUICKSTOP)


class SafetyMachine:
    """The safety state machine for one rig.

    config: watchdog thresholds and ramp times.
    torque_limit_Nm: the actuator torque limit the ramps go to [N m] (from the
        controller's configuration).
    period_s: the loop period [s], to turn the ramp times into whole cycles.
    """

    def __init__(self, config: SafetyConfig, torque_limit_Nm: float, period_s: float) -> None:
        if not (math.isfinite(torque_limit_Nm) and torque_limit_Nm > 0.0):
            raise ValueError(f"torque_limit_Nm must be > 0, got {torque_limit_Nm!r}")
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.config = config
        self.torque_limit_Nm = torque_limit_Nm
        self.period_s = period_s
        self.ramp_up_cycles = max(1, round(config.enable_ramp_s / period_s))
        """Cycles from enable (limit 0) to the full limit."""
        self.ramp_down_cycles = max(1, round(config.quickstop_ramp_s / period_s))
        """Cycles a quickstop from the full limit takes to reach 0."""
        self._data = SafetyData()
        self._last: SafetyOutput | None = None

    @property
    def data(self) -> SafetyData:
        """The machine's memory after the last step (assign to restore a recorded one)."""
        return self._data

    @data.setter
    def data(self, value: SafetyData) -> None:
        self._data = value
        self._last = None

    def reset_machine(self, data: SafetyData | None = None) -> None:
        """Start over from ``data`` (default: DISABLED), e.g. for replay."""
        self.data = data if data is not None else SafetyData()

    # -- watchdogs ---------------------------------------------------------------

    def cause(self, inputs: SafetyInputs, range_count: int, range_cycles: int) -> str | None:
        """The first watchdog condition present, or None when all are healthy.

        The range condition counts when ``range_count >= range_cycles``.
        """
        c = self.config
        if inputs.foreign_controller_frames > 0:
            return self._second_controller_text(inputs)
        if inputs.bus_off:
            return "CAN bus-off"
        if inputs.laser_age_f >= c.laser_timeout_cycles:
            return (
                f"no valid laser frame from the front bridge for {inputs.laser_age_f} "
                f"cycles (limit {c.laser_timeout_cycles})"
            )
        if inputs.laser_age_r >= c.laser_timeout_cycles:
            return (
                f"no valid laser frame from the rear bridge for {inputs.laser_age_r} "
                f"cycles (limit {c.laser_timeout_cycles})"
            )
        n = c.laser_frozen_cycles
        if n and (inputs.laser_frozen_f >= n or inputs.laser_frozen_r >= n):
            which = "front" if inputs.laser_frozen_f >= n else "rear"
            count = max(inputs.laser_frozen_f, inputs.laser_frozen_r)
            return (
                f"laser values of the {which} bridge repeated in {count} frames in a row "
                f"(limit {n}): stuck sensor"
            )
        if inputs.e2e_failures > c.e2e_failure_limit:
            return (
                f"{inputs.e2e_failures} end-to-end check failures "
                f"(more than {c.e2e_failure_limit})"
            )
        if inputs.plant_heartbeat_age >= c.plant_heartbeat_timeout_cycles:
            return (
                f"plant heartbeat lost for {inputs.plant_heartbeat_age} cycles "
                f"(limit {c.plant_heartbeat_timeout_cycles})"
            )
        if inputs.converter_fault:
            return "converter fault"
        if inputs.converter_heartbeat_age >= c.converter_heartbeat_timeout_cycles:
            return (
                f"converter heartbeat lost for {inputs.converter_heartbeat_age} cycles "
                f"(limit {c.converter_heartbeat_timeout_cycles})"
            )
        if inputs.loop_overruns > c.overrun_limit:
            return (
                f"{inputs.loop_overruns} loop overruns in the overrun window "
                f"(more than {c.overrun_limit})"
            )
        if range_count >= range_cycles:
            return self._range_text(inputs, range_count)
        return None

    def _second_controller_text(self, i: SafetyInputs) -> str:
        n = i.foreign_controller_frames
        w = self.config.e2e_window_cycles
        if i.foreign_instance >= 0:
            return (
                f"second controller on the bus: instance 0x{i.foreign_instance:08X} beside "
                f"0x{i.own_instance:08X} ({n} of its frames in the last {w} cycles)"
            )
        return (
            f"second controller on the bus: {n} TORQUE_CMD/CTRL_HEARTBEAT frame(s) that "
            f"this controller (instance 0x{i.own_instance:08X}) did not send, in the last "
            f"{w} cycles"
        )

    def _out_of_range(self, i: SafetyInputs) -> bool:
        y = self.config.y_limit_m
        p = self.config.psi_limit_rad
        # Written as "not within" so that NaN counts as out of range.
        return not (
            abs(i.y_f) <= y and abs(i.y_r) <= y and abs(i.psi_f) <= p and abs(i.psi_r) <= p
        )

    def _range_text(self, i: SafetyInputs, count: int) -> str:
        y = self.config.y_limit_m
        p = self.config.psi_limit_rad
        bad = [
            f"|{name}| = {abs(v) * scale:.3f} {unit} (limit {lim * scale:.3f} {unit})"
            for name, v, lim, scale, unit in (
                ("y_f", i.y_f, y, 1e3, "mm"),
                ("y_r", i.y_r, y, 1e3, "mm"),
                ("psi_f", i.psi_f, p, 1e3, "mrad"),
                ("psi_r", i.psi_r, p, 1e3, "mrad"),
            )
            if not abs(v) <= lim
        ]
        return f"out of range for {count} cycle(s): {', '.join(bad)}"

    # -- the step ----------------------------------------------------------------

    def step(self, inputs: SafetyInputs, request: Request | None = None) -> SafetyOutput:
        """Advance one cycle: watchdogs, then the request, then the ramps.

        Priority: an "estop" request first; then a watchdog trip (FAULT from READY,
        RUNNING or QUICKSTOP); then the request; then automatic progress (DISABLED to
        READY when healthy, the ramps, QUICKSTOP to DISABLED at zero). At most one
        transition per cycle.
        """
        d = self._data
        state = d.state
        out_now = self._out_of_range(inputs)
        range_count = d.range_count + 1 if out_now else 0
        trip = self.cause(inputs, range_count, self.config.range_debounce_cycles)

        # Fast path: running at the full limit, healthy, nothing asked.
        if (
            request is None
            and trip is None
            and state == State.RUNNING
            and d.ramp_k == self.ramp_up_cycles
            and range_count == d.range_count
            and self._last is not None
            and self._last.state is State.RUNNING
            and self._last.transition is None
            and self._last.request_result is None
        ):
            return self._last

        new_state = state
        reason = ""
        answer: RequestResult | None = None
        ramp_k = d.ramp_k
        qs_k = d.qs_k
        qs_cycles = d.qs_cycles
        qs_from = d.qs_from
        fault = d.fault
        fraction = d.limit_fraction

        if request is Request.ESTOP:
            if state != State.ESTOP:
                new_state, reason = State.ESTOP, "estop requested by the operator"
                answer = RequestResult(request, True, "estop")
            else:
                answer = RequestResult(request, True, "already in ESTOP")
        elif trip is not None and state in _ARMED:
            new_state, reason, fault = State.FAULT, trip, trip
            if request is not None:
                answer = RequestResult(request, False, f"watchdog fault: {trip}")
        elif request is not None:
            new_state, reason, answer = self._request(request, state, inputs, range_count, fault)

        if new_state != state:
            # Entering a state: set up its ramp.
            if new_state == State.RUNNING:
                ramp_k = 0
                fraction = 0.0
            elif new_state == State.QUICKSTOP:
                qs_from = fraction
                qs_k = 0
                qs_cycles = max(1, math.ceil(qs_from * self.ramp_down_cycles - 1e-9))
            else:
                fraction = 0.0
            if new_state != State.FAULT:
                fault = ""
        else:
            # No transition yet this cycle: automatic progress.
            if state == State.DISABLED:
                if self.cause(inputs, range_count, 1) is None:
                    new_state, reason = State.READY, "all watchdogs healthy"
            elif state == State.RUNNING:
                if ramp_k < self.ramp_up_cycles:
                    ramp_k += 1
                fraction = ramp_k / self.ramp_up_cycles
            elif state == State.QUICKSTOP:
                qs_k += 1
                if qs_k >= qs_cycles:
                    new_state, reason = State.DISABLED, "quickstop complete: torque limit at zero"
                    fraction = 0.0
                else:
                    fraction = qs_from * (qs_cycles - qs_k) / qs_cycles

        data = SafetyData(
            state=new_state,
            ramp_k=ramp_k,
            qs_k=qs_k,
            qs_cycles=qs_cycles,
            qs_from=qs_from,
            range_count=range_count,
            fault=fault,
            limit_fraction=fraction,
        )
        self._data = data
        output = SafetyOutput(
            state=new_state,
            torque_limit_Nm=fraction * self.torque_limit_Nm,
            controller_active=new_state in _ACTIVE,
            transition=Transition(state, new_state, reason) if new_state != state else None,
            request_result=answer,
            fault=fault,
        )
        self._last = output
        return output

    def _request(
        self,
        request: Request,
        state: State,
        inputs: SafetyInputs,
        range_count: int,
        fault: str,
    ) -> tuple[State, str, RequestResult]:
        """Validate a request (not estop) against the state: (new state, reason, answer)."""

        def refuse(why: str) -> tuple[State, str, RequestResult]:
            return state, "", RequestResult(request, False, why)

        def accept(to: State, why: str) -> tuple[State, str, RequestResult]:
            return to, why, RequestResult(request, True, why)

        if request is Request.ENABLE:
            if state == State.READY:
                return accept(State.RUNNING, "enable requested by the operator")
            if state == State.DISABLED:
                now = self.cause(inputs, range_count, 1)
                if now is not None:
                    return refuse(f"not ready: {now}")
                return refuse("not ready yet (DISABLED becomes READY this cycle); retry")
            if state == State.RUNNING:
                return refuse("already RUNNING")
            if state == State.QUICKSTOP:
                return refuse("quickstop in progress; enable again once READY")
            if state == State.FAULT:
                return refuse(f"in FAULT ({fault}); reset the fault first")
            return refuse("in ESTOP; reset first")
        if request is Request.DISABLE:
            if state == State.RUNNING:
                return accept(State.READY, "disable requested by the operator")
            if state == State.QUICKSTOP:
                return accept(State.DISABLED, "disable requested during quickstop")
            return refuse(f"not running (state {state.name}); torque is already zero")
        if request is Request.QUICKSTOP:
            if state == State.RUNNING:
                return accept(State.QUICKSTOP, "quickstop requested by the operator")
            if state == State.QUICKSTOP:
                return refuse("quickstop already in progress")
            return refuse(f"not running (state {state.name}); torque is already zero")
        if request is Request.RESET:
            if state == State.FAULT:
                now = self.cause(inputs, range_count, 1)
                if now is not None:
                    return refuse(f"fault persists: {now}")
                return accept(State.DISABLED, f"fault reset by the operator (was: {fault})")
            if state == State.ESTOP:
                return accept(State.DISABLED, "estop reset by the operator")
            return refuse(f"nothing to reset (state {state.name})")
        raise ValueError(f"unknown request {request!r}")  # pragma: no cover - enum exhausted
