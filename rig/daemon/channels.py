"""The daemon's channel catalogue: every channel of its recording, declared once.

Each channel is a declaration (rig/recording/catalogue.py): topic, schema name, its
fields (name, JSON type, unit, description) in row order, and ``row``, the function the
control cycle calls to build the channel's value tuple from the cycle's data. The
daemon registers :data:`RECORDED` in that order; replay, the demo and ``rig frf`` read
the topics and field names from here (``Laser.topic``, ``Laser.y_f.name``), so renaming
a channel or a field is an edit in this file only. docs/logging.md describes the
channels.

The row builders run on the loop thread every cycle: they build one flat tuple of
floats, ints, bools and short strings each (no dicts, no JSON, no I/O).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from roller_rig.control.cascade import CascadeOutput
from roller_rig.drivers.can_rig import RigHealth
from roller_rig.rig.daemon.safety import SafetyInputs, SafetyOutput, Transition
from roller_rig.rig.recording.catalogue import (
    FaultChannel,
    FixedChannel,
    FrameChannel,
    RecordChannel,
    TransitionChannel,
)
from roller_rig.rig.recording.recorder import (
    RECORDER_STATUS_SCHEMA,
    RECORDER_STATUS_TOPIC,
    Field,
    Recorder,
)
from roller_rig.rig.runtime.stats import LoopStats, LoopStatsSummary
from roller_rig.rig.signals import LaserMeasurement, LateralReference, TorqueCommand

_NAN = float("nan")


class CanRx(FrameChannel):
    """Every raw frame the drivers read."""

    topic = "/can/rx"
    direction = "rx"


class CanTx(FrameChannel):
    """Every raw frame the drivers sent."""

    topic = "/can/tx"
    direction = "tx"


class Laser(RecordChannel):
    """The decoded laser measurement the controller used this cycle."""

    topic = "/meas/laser"
    schema = "rig.LaserMeasurement"
    description = "Decoded laser measurement used by the controller this cycle"
    y_f = Field("y_f", unit="m", description="lateral displacement, front bridge")
    psi_f = Field("psi_f", unit="rad", description="yaw angle, front bridge")
    y_r = Field("y_r", unit="m", description="lateral displacement, rear bridge")
    psi_r = Field("psi_r", unit="rad", description="yaw angle, rear bridge")
    laser_age_f = Field("laser_age_f", "integer", "cycles", "cycles since a valid LASER_F")
    laser_age_r = Field("laser_age_r", "integer", "cycles", "cycles since a valid LASER_R")
    valid = Field("valid", "boolean", description="both lasers have reported")

    @staticmethod
    def row(
        m: LaserMeasurement, inputs: SafetyInputs, valid: bool
    ) -> tuple[float, float, float, float, int, int, bool]:
        """The measurement ``m``, the laser ages of the watchdog ``inputs``, ``valid``."""
        return (m.y_f, m.psi_f, m.y_r, m.psi_r, inputs.laser_age_f, inputs.laser_age_r, valid)


class Reference(RecordChannel):
    """The lateral reference: after the slew limit and as the operator set it."""

    topic = "/ref/lateral"
    schema = "rig.LateralReference"
    description = "Lateral reference per bridge"
    y_ref_f = Field("y_ref_f", unit="m", description="reference after the slew limit")
    y_ref_r = Field("y_ref_r", unit="m", description="reference after the slew limit")
    y_target_f = Field("y_target_f", unit="m", description="operator's reference")
    y_target_r = Field("y_target_r", unit="m", description="operator's reference")

    @staticmethod
    def row(
        ref: LateralReference, target: tuple[float, float]
    ) -> tuple[float, float, float, float]:
        """``ref`` (after the slew limit) and the operator's ``target`` (f, r) [m]."""
        return (ref.y_ref_f, ref.y_ref_r, target[0], target[1])


class Cascade(RecordChannel):
    """The controller's internals per bridge (control/cascade.py BridgeOutput)."""

    topic = "/ctrl/cascade"
    schema = "rig.CascadeInternals"
    description = "Controller internals per bridge (control/cascade.py BridgeOutput)"
    e_y_f = Field("e_y_f", unit="m", description="lateral error y_ref - y")
    psi_ref_f = Field("psi_ref_f", unit="rad", description="yaw reference after its limit")
    e_psi_f = Field("e_psi_f", unit="rad", description="yaw error psi_ref - psi")
    integrator_f = Field("integrator_f", unit="rad", description="outer PI integrator")
    derivative_f = Field("derivative_f", unit="rad/s", description="filtered yaw rate")
    saturated_f = Field("saturated_f", "boolean", description="torque clipped")
    ref_limited_f = Field("ref_limited_f", "boolean", description="psi_ref clipped")
    valid_f = Field("valid_f", "boolean", description="inputs finite")
    e_y_r = Field("e_y_r", unit="m", description="lateral error y_ref - y")
    psi_ref_r = Field("psi_ref_r", unit="rad", description="yaw reference after its limit")
    e_psi_r = Field("e_psi_r", unit="rad", description="yaw error psi_ref - psi")
    integrator_r = Field("integrator_r", unit="rad", description="outer PI integrator")
    derivative_r = Field("derivative_r", unit="rad/s", description="filtered yaw rate")
    saturated_r = Field("saturated_r", "boolean", description="torque clipped")
    ref_limited_r = Field("ref_limited_r", "boolean", description="psi_ref clipped")
    valid_r = Field("valid_r", "boolean", description="inputs finite")

    @staticmethod
    def row(ctl: CascadeOutput) -> tuple[float | bool, ...]:
        """The front then the rear bridge's internals of the controller output ``ctl``."""
        f = ctl.front
        b = ctl.rear
        return (
            f.e_y,
            f.psi_ref,
            f.e_psi,
            f.integrator,
            f.derivative,
            f.saturated,
            f.ref_limited,
            f.valid,
            b.e_y,
            b.psi_ref,
            b.e_psi,
            b.integrator,
            b.derivative,
            b.saturated,
            b.ref_limited,
            b.valid,
        )


class Torque(RecordChannel):
    """The torque command sent this cycle and the safety limit."""

    topic = "/cmd/torque"
    schema = "rig.TorqueCommand"
    description = "Torque command sent this cycle (right wheel +tau, left -tau)"
    tau_f = Field("tau_f", unit="N m", description="torque sent, front bridge")
    tau_r = Field("tau_r", unit="N m", description="torque sent, rear bridge")
    torque_limit = Field("torque_limit", unit="N m", description="safety torque limit")

    @staticmethod
    def row(sent: TorqueCommand, out: SafetyOutput) -> tuple[float, float, float]:
        """The torque ``sent`` and the torque limit of the safety output ``out``."""
        return (sent.tau_f, sent.tau_r, out.torque_limit_Nm)


class Cycle(FixedChannel):
    """The controller's inputs and outputs of each cycle in one fixed-layout message:
    what replay reads (rig/tools/replay.py), one numpy call for the whole topic."""

    topic = "/ctrl/cycle"
    schema = "rig/msg/ControlCycle"
    description = "The controller's inputs and outputs of one cycle"
    y_f = Field("y_f", unit="m", description="lateral displacement given to the controller")
    psi_f = Field("psi_f", unit="rad", description="yaw angle given to the controller")
    y_r = Field("y_r", unit="m", description="lateral displacement given to the controller")
    psi_r = Field("psi_r", unit="rad", description="yaw angle given to the controller")
    y_ref_f = Field("y_ref_f", unit="m", description="reference after the slew limit")
    y_ref_r = Field("y_ref_r", unit="m", description="reference after the slew limit")
    tau_f = Field("tau_f", unit="N m", description="torque sent, front bridge")
    tau_r = Field("tau_r", unit="N m", description="torque sent, rear bridge")
    torque_limit = Field("torque_limit", unit="N m", description="safety torque limit")
    integrator_f = Field("integrator_f", unit="rad", description="outer PI integrator")
    derivative_f = Field("derivative_f", unit="rad/s", description="filtered yaw rate")
    integrator_r = Field("integrator_r", unit="rad", description="outer PI integrator")
    derivative_r = Field("derivative_r", unit="rad/s", description="filtered yaw rate")
    t_mono_ns = Field("t_mono_ns", "integer", "ns", "the cycle's deadline, monotonic clock")
    controller_active = Field("controller_active", "boolean", description="enable flag")
    valid_f = Field("valid_f", "boolean", description="controller inputs finite, front")
    valid_r = Field("valid_r", "boolean", description="controller inputs finite, rear")

    @staticmethod
    def row(
        m: LaserMeasurement,
        ref: LateralReference,
        sent: TorqueCommand,
        out: SafetyOutput,
        ctl: CascadeOutput,
        t_ns: int,
    ) -> tuple[float | int | bool, ...]:
        """The measurement ``m``, the reference ``ref`` after the slew limit, the torque
        ``sent``, the safety output ``out``, the controller output ``ctl`` and the
        cycle's deadline ``t_ns`` (monotonic clock [ns]), in field order."""
        f = ctl.front
        b = ctl.rear
        return (
            m.y_f,
            m.psi_f,
            m.y_r,
            m.psi_r,
            ref.y_ref_f,
            ref.y_ref_r,
            sent.tau_f,
            sent.tau_r,
            out.torque_limit_Nm,
            f.integrator,
            f.derivative,
            b.integrator,
            b.derivative,
            t_ns,
            out.controller_active,
            f.valid,
            b.valid,
        )


class Safety(RecordChannel):
    """The safety state machine's output and its watchdog inputs."""

    topic = "/rig/state"
    schema = "rig.SafetyState"
    description = "Safety state machine output and watchdog inputs"
    state = Field("state", "integer", description="0 DISABLED .. 5 ESTOP")
    state_name = Field("state_name", "string")
    controller_active = Field("controller_active", "boolean")
    fault = Field("fault", "string", description="cause of the current FAULT")
    e2e_failures = Field("e2e_failures", "integer", description="E2E failures in the window")
    plant_heartbeat_age = Field("plant_heartbeat_age", "integer", "cycles")
    converter_heartbeat_age = Field("converter_heartbeat_age", "integer", "cycles")

    @staticmethod
    def row(out: SafetyOutput, inputs: SafetyInputs) -> tuple[int, str, bool, str, int, int, int]:
        """The safety output ``out`` and the watchdog ``inputs`` it was stepped with."""
        return (
            int(out.state),
            out.state.name,
            out.controller_active,
            out.fault,
            inputs.e2e_failures,
            inputs.plant_heartbeat_age,
            inputs.converter_heartbeat_age,
        )


class Transitions(TransitionChannel):
    """Every transition of the safety state machine."""

    topic = "/rig/state/transitions"

    @staticmethod
    def row(tr: Transition) -> tuple[str, str, str]:
        return (tr.from_state.name, tr.to_state.name, tr.reason)


class Faults(FaultChannel):
    """Faults: a watchdog's transition to FAULT (code ``watchdog``)."""

    topic = "/rig/faults"

    @staticmethod
    def row(tr: Transition) -> tuple[str, str]:
        """The fault of a transition to FAULT: code ``watchdog`` and its reason."""
        return ("watchdog", tr.reason)


class Timing(RecordChannel):
    """The loop's timing, from its statistics (rig/runtime/stats.py)."""

    topic = "/loop/timing"
    schema = "rig.LoopTiming"
    description = "Per-cycle loop timing"
    dt = Field("dt", unit="s", description="actual period of this cycle")
    lateness = Field("lateness", unit="s", description="previous cycle's start lateness")
    read = Field("read", unit="s", description="previous cycle's read time")
    update = Field("update", unit="s", description="previous cycle's update time")
    write = Field("write", unit="s", description="previous cycle's write time")
    latency = Field(
        "latency", unit="s", description="previous cycle: laser frame read to torque frame sent"
    )
    last_skipped = Field("last_skipped", "integer", description="deadlines skipped")
    window_overruns = Field("window_overruns", "integer", description="overruns in the window")
    overruns_total = Field("overruns_total", "integer")

    @staticmethod
    def row(
        dt: float, stats: LoopStats, latency_ns: int
    ) -> tuple[float, float, float, float, float, float, int, int, int]:
        """This cycle's period ``dt`` [s], the previous cycle's phases and counts from
        ``stats`` and its laser-to-torque ``latency_ns`` (-1: none, recorded as NaN)."""
        lateness, read, update, write = stats.last_phases_ns()
        return (
            dt,
            lateness * 1e-9,
            read * 1e-9,
            update * 1e-9,
            write * 1e-9,
            latency_ns * 1e-9 if latency_ns >= 0 else _NAN,
            stats.last_skipped,
            stats.window_overruns,
            stats.overruns_total,
        )


class LoopSummary(RecordChannel):
    """The loop statistics summary (rig/runtime/stats.py LoopStatsSummary), pushed by
    the operator thread once per ``operator.loop_stats_period_s``."""

    topic = "/loop/stats"
    schema = "rig.LoopStatsSummary"
    description = "Loop statistics summary over the stats window (seconds, counts)"
    fields = tuple(
        Field(f.name, "integer" if f.type in ("int", int) else "number")
        for f in dataclasses.fields(LoopStatsSummary)
    )

    @staticmethod
    def row(summary: LoopStatsSummary) -> tuple[float | int, ...]:
        """The summary's values in its field order (off the loop thread)."""
        return tuple(getattr(summary, f.name) for f in dataclasses.fields(summary))


class BusHealth(RecordChannel):
    """A bus-health snapshot of the drivers, every ``daemon.health_decimation`` cycles."""

    topic = "/bus/health"
    schema = "rig.BusHealth"
    description = "Bus health snapshot (drivers/can_rig.py RigHealth)"
    e2e_errors = Field("e2e_errors", "integer")
    error_frames = Field("error_frames", "integer")
    bus_off = Field("bus_off", "boolean")
    tx_drops = Field("tx_drops", "integer")
    tx_errors = Field("tx_errors", "integer")
    rx_errors = Field("rx_errors", "integer")
    cmd_clamped = Field("cmd_clamped", "integer")
    cmd_invalid = Field("cmd_invalid", "integer")
    laser_stale = Field("laser_stale", "boolean")
    motor_stale = Field("motor_stale", "boolean")
    roller_stale = Field("roller_stale", "boolean")
    plant_state = Field("plant_state", "integer")
    plant_overruns = Field("plant_overruns", "integer")
    plant_heartbeat_age = Field("plant_heartbeat_age", unit="s")
    converter_heartbeat_age = Field("converter_heartbeat_age", unit="s")

    @staticmethod
    def row(h: RigHealth) -> tuple[float | int | bool, ...]:
        """The drivers' health snapshot ``h``."""
        return (
            h.e2e_errors,
            h.error_frames,
            h.bus_off,
            h.tx_drops,
            h.tx_errors,
            h.rx_errors,
            h.cmd_clamped,
            h.cmd_invalid,
            h.laser_stale,
            h.motor_stale,
            h.roller_stale,
            h.plant_state,
            h.plant_overruns,
            h.plant_heartbeat_age,
            h.converter_heartbeat_age,
        )


class Operator(RecordChannel):
    """Every operator command and its answer (pushed by the operator thread)."""

    topic = "/rig/operator"
    schema = "rig.OperatorCommand"
    description = "Operator commands and their answers"
    command = Field("command", "string")
    arguments = Field("arguments", "string")
    accepted = Field("accepted", "boolean")
    reason = Field("reason", "string")

    @staticmethod
    def row(
        command: str, arguments: str, accepted: bool, reason: str
    ) -> tuple[str, str, bool, str]:
        return (command, arguments, accepted, reason)


class Excitation(RecordChannel):
    """An excitation added to the torque command (e.g. a chirp on tau_f). The daemon
    does not record it; ``rig frf --log`` uses it when a recording has it."""

    topic = "/cmd/excitation"
    schema = "rig.Excitation"
    description = "Excitation torque added to the controller's command"
    tau_f = Field("tau_f", unit="N m", description="excitation added to tau_f")


class RecorderCounters:
    """The recorder's own status channel (written by the recorder, rig.RecorderStatus):
    written, dropped, invalid and queue_depth counts."""

    topic = RECORDER_STATUS_TOPIC
    schema = RECORDER_STATUS_SCHEMA


RECORDED: tuple[type[RecordChannel] | type[FrameChannel], ...] = (
    CanRx,
    CanTx,
    Laser,
    Reference,
    Cascade,
    Torque,
    Cycle,
    Safety,
    Transitions,
    Faults,
    Timing,
    LoopSummary,
    BusHealth,
    Operator,
)
"""The channels the daemon registers, in this order (the recorder adds its own status,
:class:`RecorderCounters`)."""


@dataclass(frozen=True, slots=True)
class ChannelIds:
    """The ids :func:`register` got for the channels of :data:`RECORDED`."""

    can_rx: int
    can_tx: int
    laser: int
    reference: int
    cascade: int
    torque: int
    cycle: int
    safety: int
    transitions: int
    faults: int
    timing: int
    loop_summary: int
    bus_health: int
    operator: int


def register(recorder: Recorder, bus: str) -> ChannelIds:
    """Register the channels of :data:`RECORDED` on ``recorder``, in that order; ``bus``
    is the CAN interface named in the frame channels' metadata (e.g. ``can0``)."""
    return ChannelIds(
        can_rx=CanRx.register(recorder, bus),
        can_tx=CanTx.register(recorder, bus),
        laser=Laser.register(recorder),
        reference=Reference.register(recorder),
        cascade=Cascade.register(recorder),
        torque=Torque.register(recorder),
        cycle=Cycle.register(recorder),
        safety=Safety.register(recorder),
        transitions=Transitions.register(recorder),
        faults=Faults.register(recorder),
        timing=Timing.register(recorder),
        loop_summary=LoopSummary.register(recorder),
        bus_health=BusHealth.register(recorder),
        operator=Operator.register(recorder),
    )
