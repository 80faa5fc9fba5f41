"""The rig daemon: the control cycle, its configuration and its lifecycle (docs/daemon.md).

One :class:`Daemon` owns the drivers (:class:`drivers.can_rig.RigCanInterface`), the
safety state machine, the controller state, the MCAP recorder and the fixed-rate loop
(:class:`rig.loop.Loop`) that runs :class:`DaemonCycle` on its own thread:

* ``read(t, dt)``: the drivers take the newest frames in (every raw frame in is pushed
  to the recorder through the driver's frame tap);
* ``update(t, dt)``: the operator's newest command and reference are taken from their
  lock-free handoffs, the watchdog inputs are read from the drivers, the safety machine
  steps, the controller steps (enabled and torque limit from the safety output), and the
  cycle's records are pushed to the recorder as tuples (``Recorder.push`` never blocks);
* ``write(t, dt)``: the torque command (zero unless the safety state lets the controller
  act) and the heartbeat go out.

The hot path does no I/O besides the bus, no logging, no zenoh, no JSON and builds only
small tuples and frozen records. Everything else runs beside the loop: the operator
interface (:mod:`rig.operator`) hands commands in through :meth:`Daemon.submit` (a
``collections.deque``: ``append``/``popleft`` are atomic in CPython) and
:meth:`Daemon.set_reference` (a single-slot latest value), and reads the loop's newest
outputs from plain attributes, each an immutable object replaced once per cycle. State
transitions come back as data in :attr:`Daemon.transitions` for the telemetry thread
to publish; the loop never logs them.

Configuration: ``config/rig.toml`` names the component files and holds the daemon's and
the operator interface's own tables; :func:`load_rig_config` loads all of it, applies
``section.key=value`` overrides and returns one frozen :class:`RigConfig`.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from roller_rig.control.cascade import (
    RESET_STATE,
    CascadeOutput,
    CascadeState,
    ControllerParams,
    params_from_document,
    step,
)
from roller_rig.drivers.can_link import BusFactory
from roller_rig.drivers.can_rig import RigCanInterface, RigHealth
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.registry import BusConfig
from roller_rig.drivers.zenoh_session import ZenohSessionConfig
from roller_rig.rig.config import CONFIG_DIR, apply_overrides, bounded, from_table, load_toml
from roller_rig.rig.daemon.safety import (
    RecentCount,
    Request,
    RequestResult,
    SafetyConfig,
    SafetyInputs,
    SafetyMachine,
    SafetyOutput,
    State,
    Transition,
    safety_config_from_doc,
)
from roller_rig.rig.errors import ConfigError, InitializationError, OperationError, RigError
from roller_rig.rig.recording.recorder import (
    Field,
    Recorder,
    RecorderConfig,
    RecorderStatus,
    shipper_rt,
)
from roller_rig.rig.runtime.loop import Loop, LoopResult
from roller_rig.rig.runtime.rt import LoopConfig, RtResult, describe, loop_config_from_doc
from roller_rig.rig.runtime.stats import LoopStats, LoopStatsSummary, check_warnings
from roller_rig.rig.signals import ZERO_TORQUE, LaserMeasurement, LateralReference, TorqueCommand

DEFAULT_RIG_TOML = CONFIG_DIR / "rig.toml"
"""The daemon's default top-level configuration file."""

RIG_SECTIONS = ("files", "daemon", "operator")
"""Tables of rig.toml itself."""
COMPONENT_SECTIONS = {
    "loop": "loop",
    "safety": "safety",
    "controller": "control",
    "bus": "bus",
    "recorder": "recorder",
}
"""Override section -> the [files] key of the component file whose table it is."""

# Topics of the recording (docs/logging.md, "The daemon's channels").
TOPIC_CYCLE = "/ctrl/cycle"
"""The controller's inputs and outputs of each cycle, one fixed-layout (CDR) message:
what replay reads (rig/tools/replay.py)."""
CYCLE_SCHEMA = "rig/msg/ControlCycle"
CYCLE_FIELDS: tuple[Field, ...] = (
    Field("y_f", unit="m", description="lateral displacement given to the controller, front"),
    Field("psi_f", unit="rad", description="yaw angle given to the controller, front"),
    Field("y_r", unit="m", description="lateral displacement given to the controller, rear"),
    Field("psi_r", unit="rad", description="yaw angle given to the controller, rear"),
    Field("y_ref_f", unit="m", description="reference after the slew limit, front"),
    Field("y_ref_r", unit="m", description="reference after the slew limit, rear"),
    Field("tau_f", unit="N m", description="torque sent, front"),
    Field("tau_r", unit="N m", description="torque sent, rear"),
    Field("torque_limit", unit="N m", description="safety torque limit"),
    Field("integrator_f", unit="rad", description="outer PI integrator, front"),
    Field("derivative_f", unit="rad/s", description="filtered yaw rate, front"),
    Field("integrator_r", unit="rad", description="outer PI integrator, rear"),
    Field("derivative_r", unit="rad/s", description="filtered yaw rate, rear"),
    Field("t_mono_ns", "integer", "ns", "the cycle's deadline on the monotonic clock"),
    Field("controller_active", "boolean", description="the controller's enable flag"),
    Field("valid_f", "boolean", description="controller inputs finite, front"),
    Field("valid_r", "boolean", description="controller inputs finite, rear"),
)
"""Fields of :data:`TOPIC_CYCLE`, in message order (float64, int64, bool: no padding)."""
TOPIC_CAN_RX = "/can/rx"
TOPIC_CAN_TX = "/can/tx"
TOPIC_LASER = "/meas/laser"
TOPIC_REFERENCE = "/ref/lateral"
TOPIC_CASCADE = "/ctrl/cascade"
TOPIC_TORQUE = "/cmd/torque"
TOPIC_STATE = "/rig/state"
TOPIC_TRANSITIONS = "/rig/state/transitions"
TOPIC_FAULTS = "/rig/faults"
TOPIC_TIMING = "/loop/timing"
TOPIC_LOOP_STATS = "/loop/stats"
TOPIC_BUS_HEALTH = "/bus/health"
TOPIC_OPERATOR = "/rig/operator"

_NAN = float("nan")
NO_MEASUREMENT = LaserMeasurement(_NAN, _NAN, _NAN, _NAN)
"""What the controller and the watchdogs see before both lasers have sent a valid frame
(NaN: out of range for the safety machine, zero torque from the controller)."""


# ---------------------------------------------------------------------------- config
@dataclass(frozen=True, slots=True)
class FilesConfig:
    """``[files]``: the component configuration files, relative to config/ unless absolute."""

    loop: str = bounded(default="loop.toml")
    safety: str = bounded(default="safety.toml")
    control: str = bounded(default="control.toml")
    bus: str = bounded(default="bus.toml")
    recorder: str = bounded(default="recorder.toml")

    def path(self, key: str, base: Path = CONFIG_DIR) -> Path:
        """The file of component ``key`` (a field name) as a path."""
        p = Path(getattr(self, key))
        return p if p.is_absolute() else base / p


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    """``[daemon]``: the cycle's own settings.

    health_decimation: cycles between bus-health snapshots on the loop thread [cycles].
    timing_decimation: cycles between /loop/timing records (1 = every cycle) [cycles].
    """

    health_decimation: int = bounded(ge=1, le=1_000_000, unit="cycles", default=100)
    timing_decimation: int = bounded(ge=1, le=1_000_000, unit="cycles", default=1)


@dataclass(frozen=True, slots=True)
class OperatorConfig:
    """``[operator]``: the zenoh operator interface (rig/operator.py, docs/operator.md).

    key_prefix: prefix of every operator key expression.
    telemetry_rate_hz: rate of the state/torque/reference telemetry [Hz].
    loop_stats_period_s: period of the loop statistics and warning checks [s].
    heartbeat_period_s: period of the application heartbeat [s].
    y_ref_limit_m: largest accepted |y_ref| per bridge [m].
    y_ref_rate_m_s: slew-rate limit of the reference applied in the loop [m/s].
    command_timeout_s: longest wait for the loop's decision on a command [s].
    poll_interval_s: the operator thread's poll period [s].
    zenoh: the operator interface's own zenoh session.
    """

    key_prefix: str = bounded(default="rig/daemon")
    telemetry_rate_hz: float = bounded(gt=0.0, le=1000.0, unit="Hz", default=20.0)
    loop_stats_period_s: float = bounded(gt=0.0, le=3600.0, unit="s", default=1.0)
    heartbeat_period_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.1)
    y_ref_limit_m: float = bounded(gt=0.0, le=0.032, unit="m", default=0.003)
    y_ref_rate_m_s: float = bounded(gt=0.0, le=10.0, unit="m/s", default=0.020)
    command_timeout_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.5)
    poll_interval_s: float = bounded(gt=0.0, le=0.1, unit="s", default=0.002)
    zenoh: ZenohSessionConfig = dataclasses.field(
        default_factory=lambda: ZenohSessionConfig(listen=("tcp/127.0.0.1:7470",))
    )

    def __post_init__(self) -> None:
        p = self.key_prefix
        if not p or p.startswith("/") or p.endswith("/") or any(c in p for c in "*$?#"):
            raise ValueError(
                f"key_prefix {p!r} must be a plain key expression like 'rig/daemon' "
                "(no leading or trailing '/', no wildcards)"
            )

    def key(self, suffix: str) -> str:
        """The key expression ``<key_prefix>/<suffix>``."""
        return f"{self.key_prefix}/{suffix}"


@dataclass(frozen=True)
class RigConfig:
    """Everything the daemon runs with, resolved once at start-up.

    path: the rig.toml read; sources: component name -> file read.
    """

    path: Path
    files: FilesConfig
    daemon: DaemonConfig
    operator: OperatorConfig
    loop: LoopConfig
    safety: SafetyConfig
    controller: ControllerParams
    bus: BusConfig
    recorder: RecorderConfig
    sources: Mapping[str, str]
    overrides: tuple[str, ...] = ()

    def document(self) -> dict[str, Any]:
        """The resolved configuration as one JSON-able document (for recordings, status)."""
        controller = {
            f.name: getattr(self.controller, f.name)
            for f in dataclasses.fields(self.controller)
            if f.init
        }
        return {
            "rig": {
                "path": str(self.path),
                "sources": dict(self.sources),
                "overrides": list(self.overrides),
                "files": dataclasses.asdict(self.files),
                "daemon": dataclasses.asdict(self.daemon),
                "operator": dataclasses.asdict(self.operator),
            },
            "loop": describe(self.loop),
            "safety": dataclasses.asdict(self.safety),
            "controller": controller,
            "bus": dataclasses.asdict(self.bus),
            "recorder": dataclasses.asdict(self.recorder),
        }


def load_rig_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> RigConfig:
    """Load rig.toml (default config/rig.toml), its component files and the overrides.

    ``overrides`` are ``section.key=value`` strings (values parsed as TOML); the section
    is one of rig.toml's tables (files, daemon, operator) or a component table (loop,
    safety, controller, bus, recorder). Overrides of [files] are applied before the
    component files are read. Every problem is a :class:`ConfigError` naming the file,
    the key and the value.
    """
    p = Path(path) if path is not None else DEFAULT_RIG_TOML
    doc = load_toml(p)
    unknown = sorted(set(doc) - set(RIG_SECTIONS))
    if unknown:
        raise ConfigError(
            f"{p}: unknown table(s) {', '.join(map(repr, unknown))}; "
            f"expected {', '.join(RIG_SECTIONS)}"
        )
    rig_over: list[str] = []
    comp_over: list[str] = []
    for item in overrides:
        section = item.split("=", 1)[0].strip().split(".", 1)[0]
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        if section in RIG_SECTIONS:
            rig_over.append(item)
        elif section in COMPONENT_SECTIONS:
            comp_over.append(item)
        else:
            known = ", ".join((*RIG_SECTIONS, *COMPONENT_SECTIONS))
            raise ConfigError(f"override {item!r}: unknown section {section!r}; known: {known}")
    doc = apply_overrides(doc, rig_over)
    where = str(p)
    files = from_table(FilesConfig, doc.get("files", {}), f"{where} [files]")
    daemon = from_table(DaemonConfig, doc.get("daemon", {}), f"{where} [daemon]")
    operator = from_table(OperatorConfig, doc.get("operator", {}), f"{where} [operator]")

    comp: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for section, key in COMPONENT_SECTIONS.items():
        fp = files.path(key)
        cdoc = load_toml(fp)
        if section not in cdoc:
            raise ConfigError(f"{fp}: missing table [{section}]")
        comp[section] = cdoc[section]
        sources[section] = str(fp)
    comp = apply_overrides(comp, comp_over)

    def src(section: str) -> str:
        return f"{sources[section]} [{section}]"

    loop = loop_config_from_doc(comp, src("loop"))
    safety = safety_config_from_doc(comp, src("safety"))
    controller = params_from_document({"controller": comp["controller"]}, sources["controller"])
    bus = from_table(BusConfig, comp["bus"], src("bus"))
    recorder = from_table(RecorderConfig, comp["recorder"], src("recorder"))
    if not math.isclose(controller.f_s, loop.rate_hz, rel_tol=1e-9):
        raise ConfigError(
            f"controller.f_s = {controller.f_s!r} Hz ({sources['controller']}) differs from "
            f"loop.rate_hz = {loop.rate_hz!r} Hz ({sources['loop']}): the discrete controller "
            "must run at the loop's rate"
        )
    return RigConfig(
        path=p,
        files=files,
        daemon=daemon,
        operator=operator,
        loop=loop,
        safety=safety,
        controller=controller,
        bus=bus,
        recorder=recorder,
        sources=sources,
        overrides=tuple(overrides),
    )


def load_operator_config(
    path: str | Path | None = None, overrides: Sequence[str] = ()
) -> OperatorConfig:
    """Only the ``[operator]`` table of rig.toml (for ``rig ctl``), with ``operator.*``
    overrides; other overrides are refused."""
    p = Path(path) if path is not None else DEFAULT_RIG_TOML
    bad = [o for o in overrides if not o.strip().startswith("operator.")]
    if bad:
        raise ConfigError(f"override(s) {', '.join(map(repr, bad))}: only operator.* applies here")
    doc = apply_overrides(load_toml(p), overrides)
    return from_table(OperatorConfig, doc.get("operator", {}), f"{p} [operator]")


# ---------------------------------------------------------------------------- handoff
class LoopCommand:
    """A discrete operator command on its way to the loop, and the loop's answer.

    The operator thread creates it and appends it to :attr:`Daemon.commands`; the loop
    pops one per cycle, steps the safety machine with ``request`` and sets ``state`` and
    then ``result`` (plain attribute stores, atomic in CPython). ``cancelled`` (set by
    the operator thread after its timeout) makes the loop skip a command it has not
    taken yet.
    """

    __slots__ = ("cancelled", "request", "result", "state")

    def __init__(self, request: Request) -> None:
        self.request = request
        self.result: RequestResult | None = None
        self.state: State | None = None
        self.cancelled = False


# ---------------------------------------------------------------------------- cycle
class DaemonCycle:
    """The daemon's :class:`rig.loop.Cycle` (read, update, write); see the module doc.

    Built by :class:`Daemon`; its public attributes are the loop's newest outputs, each
    replaced (never mutated) once per cycle so other threads may read them:
    ``safety_out`` (:class:`SafetyOutput`), ``ctrl_out`` (:class:`CascadeOutput`),
    ``measurement`` (:class:`LaserMeasurement`), ``reference``
    (:class:`LateralReference`, after the slew limit), ``command`` (the torque sent),
    ``health`` (the newest :class:`RigHealth` snapshot), ``cycles``.
    """

    def __init__(self, daemon: Daemon, sim: Callable[[float, float], None] | None) -> None:
        cfg = daemon.config
        self.d = daemon
        self.iface = daemon.iface
        self.safety = daemon.safety
        self.params = cfg.controller
        self.stats = daemon.stats
        self.rec = daemon.recorder
        self.sim = sim
        period = cfg.loop.period_s
        self.period_ns = cfg.loop.period_ns
        self.inv_period = 1.0 / period
        self.ref_step = cfg.operator.y_ref_rate_m_s * period
        """Largest change of y_ref per cycle [m] (slew limit x period)."""
        self.health_every = cfg.daemon.health_decimation
        self.timing_every = cfg.daemon.timing_decimation
        self.recent = RecentCount(cfg.safety.e2e_window_cycles)
        iface = self.iface
        codec = iface.codec
        rx = iface.link.receivers
        self._rx = tuple(rx.values())
        self._motor_rx = tuple(
            rx[codec.frame(f"MOTOR_{w}").frame_id] for w in ("FR", "FL", "RR", "RL")
        )
        self._laser_ids = (codec.frame("LASER_F").frame_id, codec.frame("LASER_R").frame_id)
        self._torque_id = codec.frame("TORQUE_CMD").frame_id
        self.ctrl_state: CascadeState = RESET_STATE
        self.reference = LateralReference(0.0, 0.0)
        self.measurement = NO_MEASUREMENT
        self.safety_out: SafetyOutput | None = None
        # stuck-sensor watchdog input: repeated laser values per bridge (update())
        self.frozen_f = 0
        self.frozen_r = 0
        self.last_y_f = self.last_psi_f = self.last_y_r = self.last_psi_r = _NAN
        self.ctrl_out: CascadeOutput | None = None
        self.command: TorqueCommand = ZERO_TORQUE
        self.health: RigHealth | None = None
        self.cycles = 0
        self.t = 0.0
        """Loop time of the newest cycle [s]."""
        self.t_ns = 0
        """Monotonic time of the newest cycle's deadline [ns] (the recording's log time)."""
        self.laser_rx_ns = 0
        """perf_counter_ns of the newest laser frame read this cycle (0: none)."""
        self.torque_tx_ns = 0
        """perf_counter_ns of this cycle's TORQUE_CMD departure."""
        self.latency_ns = -1
        """Newest laser frame read -> torque frame sent, in the last cycle [ns] (-1: no
        laser frame that cycle)."""

    # The frame tap (drivers/can_rig.py FrameTap): called inside iface.read/write.
    def on_frame(self, msg: can.Message, sent: bool) -> None:
        """Record a raw frame (loop thread, inside read/write)."""
        arb = msg.arbitration_id
        if sent:
            if arb == self._torque_id:
                self.torque_tx_ns = time.perf_counter_ns()
            ch = self.d.ch_can_tx
        else:
            if arb == self._laser_ids[0] or arb == self._laser_ids[1]:
                self.laser_rx_ns = time.perf_counter_ns()
            ch = self.d.ch_can_rx
        self.rec.push_frame(
            ch,
            self.t_ns,
            arb,
            msg.is_fd,
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            msg.data,
            msg.bitrate_switch,
            msg.error_state_indicator,
        )

    def read(self, t: float, dt: float) -> None:
        """Drivers read (and the in-process simulated rig first, if any)."""
        self.t = t
        self.t_ns = self.d.loop.t0_ns + round(t * 1e9)
        self.laser_rx_ns = 0
        if self.sim is not None:
            self.sim(t, dt)
        self.iface.read(t, dt)

    def update(self, t: float, dt: float) -> None:
        """Commands in, watchdog inputs, safety step, controller step, records out."""
        d = self.d
        iface = self.iface
        # 1. The operator's newest command (one per cycle) and reference.
        cmd: LoopCommand | None = None
        request: Request | None = None
        commands = d.commands
        while commands:
            head = commands.popleft()
            if not head.cancelled:
                cmd = head
                request = head.request
                break
        target = d.reference_target
        ref = self.reference
        y_f = ref.y_ref_f
        y_r = ref.y_ref_r
        if y_f != target[0] or y_r != target[1]:
            s = self.ref_step
            gf = target[0]
            gr = target[1]
            y_f = (
                (y_f + s if y_f + s < gf else gf) if y_f < gf else (y_f - s if y_f - s > gf else gf)
            )
            y_r = (
                (y_r + s if y_r + s < gr else gr) if y_r < gr else (y_r - s if y_r - s > gr else gr)
            )
            ref = LateralReference(y_f, y_r)
            self.reference = ref

        # 2. Watchdog inputs, straight from the driver (docs/safety.md table).
        laser = iface.laser
        m = laser if laser is not None else NO_MEASUREMENT
        self.measurement = m
        total = 0
        for r in self._rx:
            total += r.n_crc + r.n_length + r.n_repeated + r.n_sequence + r.n_timeout
        e2e = self.recent.update(total)
        motor_t = t
        for r in self._motor_rx:
            if r.last_ok_t < motor_t:
                motor_t = r.last_ok_t
        inv = self.inv_period
        stats = self.stats
        # stuck-sensor counts: fresh frames repeating the previous frame's y and psi
        # exactly, while the controller acts (docs/safety.md)
        prev = self.safety_out
        acting = prev is not None and prev.controller_active
        if iface.laser_cycles_f == 0:
            same = m.y_f == self.last_y_f and m.psi_f == self.last_psi_f
            self.frozen_f = self.frozen_f + 1 if (same and acting) else 0
            self.last_y_f = m.y_f
            self.last_psi_f = m.psi_f
        if iface.laser_cycles_r == 0:
            same = m.y_r == self.last_y_r and m.psi_r == self.last_psi_r
            self.frozen_r = self.frozen_r + 1 if (same and acting) else 0
            self.last_y_r = m.y_r
            self.last_psi_r = m.psi_r
        if not acting:
            self.frozen_f = self.frozen_r = 0
        inputs = SafetyInputs(
            iface.laser_cycles_f,
            iface.laser_cycles_r,
            e2e,
            m.y_f,
            m.psi_f,
            m.y_r,
            m.psi_r,
            iface.link.bus_off,
            int((t - iface.plant_t) * inv + 1e-6),
            int((t - motor_t) * inv + 1e-6),
            4 in iface.conv_state,
            stats.window_overruns,
            self.frozen_f,
            self.frozen_r,
        )

        # 3. Safety, then the controller (enabled and limit from the safety output).
        out = self.safety.step(inputs, request)
        if cmd is not None:
            cmd.state = out.state
            cmd.result = out.request_result
        state, ctl = step(
            self.params, self.ctrl_state, m, ref, out.torque_limit_Nm, out.controller_active
        )
        self.ctrl_state = state
        self.ctrl_out = ctl
        self.safety_out = out
        self.command = ctl.command if out.controller_active else ZERO_TORQUE
        tr = out.transition
        if tr is not None:
            d.transitions.append((self.t_ns, tr))
        k = self.cycles
        self.cycles = k + 1
        if k % self.health_every == 0:
            self.health = iface.health(t)

        # 4. Records (tuples only; push never blocks, never raises).
        rec = self.rec
        if not rec.recording:
            return
        t_ns = self.t_ns
        push = rec.push
        if tr is not None:
            push(d.ch_transitions, t_ns, (tr.from_state.name, tr.to_state.name, tr.reason))
            if tr.to_state is State.FAULT:
                push(d.ch_faults, t_ns, ("watchdog", tr.reason))
        push(
            d.ch_laser,
            t_ns,
            (
                m.y_f,
                m.psi_f,
                m.y_r,
                m.psi_r,
                inputs.laser_age_f,
                inputs.laser_age_r,
                laser is not None,
            ),
        )
        push(d.ch_reference, t_ns, (y_f, y_r, target[0], target[1]))
        f = ctl.front
        b = ctl.rear
        push(
            d.ch_cascade,
            t_ns,
            (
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
            ),
        )
        sent = self.command
        push(d.ch_torque, t_ns, (sent.tau_f, sent.tau_r, out.torque_limit_Nm))
        push(
            d.ch_cycle,
            t_ns,
            (
                m.y_f,
                m.psi_f,
                m.y_r,
                m.psi_r,
                y_f,
                y_r,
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
            ),
        )
        push(
            d.ch_state,
            t_ns,
            (
                int(out.state),
                out.state.name,
                out.controller_active,
                out.fault,
                e2e,
                inputs.plant_heartbeat_age,
                inputs.converter_heartbeat_age,
            ),
        )
        if k % self.timing_every == 0:
            j = stats._i - 1
            if j < 0:
                j = stats.stats_window - 1
            push(
                d.ch_timing,
                t_ns,
                (
                    dt,
                    stats._lateness[j] * 1e-9,
                    stats._read[j] * 1e-9,
                    stats._update[j] * 1e-9,
                    stats._write[j] * 1e-9,
                    self.latency_ns * 1e-9 if self.latency_ns >= 0 else _NAN,
                    stats.last_skipped,
                    stats.window_overruns,
                    stats.overruns_total,
                ),
            )
        if k % self.health_every == 0:
            h = self.health
            if h is not None:
                push(
                    d.ch_bus,
                    t_ns,
                    (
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
                    ),
                )

    def write(self, t: float, dt: float) -> None:
        """Torque command (zero unless the controller is active) and heartbeat out."""
        iface = self.iface
        out = self.safety_out
        state = out.state if out is not None else State.DISABLED
        iface.set_heartbeat(state, self.stats.overruns_total)
        iface.write(t, dt, self.command)
        rx = self.laser_rx_ns
        self.latency_ns = self.torque_tx_ns - rx if rx else -1


# ---------------------------------------------------------------------------- daemon
class Daemon:
    """The rig daemon: drivers, safety, controller, recorder and loop, wired once.

    config: the resolved configuration (:func:`load_rig_config`).
    bus_factory: builds the CAN bus instead of the configured transport (tests).
    sim: an in-process simulated rig, called as ``sim(t, dt)`` at the start of every
        cycle's read (tests and benchmarks; None on a real rig).
    apply_rt: apply the loop's real-time options (off in tests).

    :meth:`start` brings it up, :meth:`stop` brings it down with zero torque; both are
    called from the main thread. Others talk to the running loop only through
    :meth:`submit`, :meth:`set_reference` and the read-only views.
    """

    def __init__(
        self,
        config: RigConfig,
        *,
        bus_factory: BusFactory | None = None,
        sim: Callable[[float, float], None] | None = None,
        apply_rt: bool = True,
    ) -> None:
        self.config = config
        try:
            self.dbc_text = config.bus.dbc_path.read_text()
        except OSError as exc:
            raise InitializationError(f"cannot read the DBC {config.bus.dbc_path}: {exc}") from exc
        self.codec = Codec.from_file(config.bus.dbc_path)
        self.iface = RigCanInterface(config.bus, self.codec, bus_factory)
        self.safety = SafetyMachine(config.safety, config.controller.tau_max, config.loop.period_s)
        lc = config.loop
        self.stats = LoopStats(lc.stats_window, lc.overrun_window, lc.period_s)
        self.recorder = Recorder(
            config.recorder, dbc_text=self.dbc_text, resolved_config=config.document()
        )
        self._register_channels()
        self.commands: collections.deque[LoopCommand] = collections.deque()
        """Discrete commands for the loop (append here via :meth:`submit`)."""
        self.reference_target: tuple[float, float] = (0.0, 0.0)
        """The operator's reference (y_ref_f, y_ref_r) [m], a single-slot latest value;
        the loop slews towards it."""
        self.transitions: collections.deque[tuple[int, Transition]] = collections.deque(
            maxlen=10_000
        )
        """(t_ns, transition) appended by the loop, popped by the telemetry thread."""
        self.events: collections.deque[str] = collections.deque(maxlen=10_000)
        """Human-readable events (transitions, warnings, recorder problems) for the
        process's front end (``rig run`` prints them from its main thread)."""
        self.cycle = DaemonCycle(self, sim)
        self.iface.frame_tap = self.cycle.on_frame
        self.loop = Loop(self.cycle, lc, stats=self.stats, apply_rt=apply_rt)
        loop = self.loop
        # the recorder's thread works between the cycles, not during them, and with the
        # RT options on the loop's core beneath the loop (rig/recorder.py, align_to_loop)
        prio, cpus = shipper_rt(lc, apply_rt)
        self.recorder.align_to_loop(
            lambda: loop.t0_ns if loop.running else 0,  # 0: no loop, no gap to wait for
            lc.period_ns,
            sched_fifo_priority=prio,
            cpu_affinity=cpus,
            cycle_end_ns=lambda: loop.cycle_end_ns,
        )
        self._thread: threading.Thread | None = None
        self.loop_result: LoopResult | None = None
        self.loop_error = ""
        """Why the loop thread ended, if it ended by an exception."""
        self.recorder_start_error = ""
        self._configured = False

    # -- recording channels -----------------------------------------------------------
    def _register_channels(self) -> None:
        rec = self.recorder
        bus = self.config.bus.channel
        self.ch_can_rx = rec.register_frame_channel(TOPIC_CAN_RX, bus=bus, direction="rx")
        self.ch_can_tx = rec.register_frame_channel(TOPIC_CAN_TX, bus=bus, direction="tx")
        self.ch_laser = rec.register_channel(
            TOPIC_LASER,
            "rig.LaserMeasurement",
            [
                Field("y_f", unit="m", description="lateral displacement, front bridge"),
                Field("psi_f", unit="rad", description="yaw angle, front bridge"),
                Field("y_r", unit="m", description="lateral displacement, rear bridge"),
                Field("psi_r", unit="rad", description="yaw angle, rear bridge"),
                Field("laser_age_f", "integer", "cycles", "cycles since a valid LASER_F"),
                Field("laser_age_r", "integer", "cycles", "cycles since a valid LASER_R"),
                Field("valid", "boolean", description="both lasers have reported"),
            ],
            description="Decoded laser measurement used by the controller this cycle",
        )
        self.ch_reference = rec.register_channel(
            TOPIC_REFERENCE,
            "rig.LateralReference",
            [
                Field("y_ref_f", unit="m", description="reference after the slew limit"),
                Field("y_ref_r", unit="m", description="reference after the slew limit"),
                Field("y_target_f", unit="m", description="operator's reference"),
                Field("y_target_r", unit="m", description="operator's reference"),
            ],
            description="Lateral reference per bridge",
        )
        fields: list[Field] = []
        for i in ("f", "r"):
            fields += [
                Field(f"e_y_{i}", unit="m", description="lateral error y_ref - y"),
                Field(f"psi_ref_{i}", unit="rad", description="yaw reference after its limit"),
                Field(f"e_psi_{i}", unit="rad", description="yaw error psi_ref - psi"),
                Field(f"integrator_{i}", unit="rad", description="outer PI integrator"),
                Field(f"derivative_{i}", unit="rad/s", description="filtered yaw rate"),
                Field(f"saturated_{i}", "boolean", description="torque clipped"),
                Field(f"ref_limited_{i}", "boolean", description="psi_ref clipped"),
                Field(f"valid_{i}", "boolean", description="inputs finite"),
            ]
        self.ch_cascade = rec.register_channel(
            TOPIC_CASCADE,
            "rig.CascadeInternals",
            fields,
            description="Controller internals per bridge (control/cascade.py BridgeOutput)",
        )
        self.ch_torque = rec.register_channel(
            TOPIC_TORQUE,
            "rig.TorqueCommand",
            [
                Field("tau_f", unit="N m", description="torque sent, front bridge"),
                Field("tau_r", unit="N m", description="torque sent, rear bridge"),
                Field("torque_limit", unit="N m", description="safety torque limit"),
            ],
            description="Torque command sent this cycle (right wheel +tau, left -tau)",
        )
        self.ch_state = rec.register_channel(
            TOPIC_STATE,
            "rig.SafetyState",
            [
                Field("state", "integer", description="0 DISABLED .. 5 ESTOP"),
                Field("state_name", "string"),
                Field("controller_active", "boolean"),
                Field("fault", "string", description="cause of the current FAULT"),
                Field("e2e_failures", "integer", description="E2E failures in the window"),
                Field("plant_heartbeat_age", "integer", "cycles"),
                Field("converter_heartbeat_age", "integer", "cycles"),
            ],
            description="Safety state machine output and watchdog inputs",
        )
        self.ch_cycle = rec.register_fixed_channel(TOPIC_CYCLE, CYCLE_SCHEMA, CYCLE_FIELDS)
        self.ch_transitions = rec.register_transition_channel(TOPIC_TRANSITIONS)
        self.ch_faults = rec.register_fault_channel(TOPIC_FAULTS)
        self.ch_timing = rec.register_channel(
            TOPIC_TIMING,
            "rig.LoopTiming",
            [
                Field("dt", unit="s", description="actual period of this cycle"),
                Field("lateness", unit="s", description="previous cycle's start lateness"),
                Field("read", unit="s", description="previous cycle's read time"),
                Field("update", unit="s", description="previous cycle's update time"),
                Field("write", unit="s", description="previous cycle's write time"),
                Field(
                    "latency",
                    unit="s",
                    description="previous cycle: laser frame read to torque frame sent",
                ),
                Field("last_skipped", "integer", description="deadlines skipped"),
                Field("window_overruns", "integer", description="overruns in the window"),
                Field("overruns_total", "integer"),
            ],
            description="Per-cycle loop timing",
        )
        summary_fields = [
            Field(f.name, "integer" if f.type in ("int", int) else "number")
            for f in dataclasses.fields(LoopStatsSummary)
        ]
        self.ch_loop_stats = rec.register_channel(
            TOPIC_LOOP_STATS,
            "rig.LoopStatsSummary",
            summary_fields,
            description="rig.loopstats summary over the stats window (seconds, counts)",
        )
        self.ch_bus = rec.register_channel(
            TOPIC_BUS_HEALTH,
            "rig.BusHealth",
            [
                Field("e2e_errors", "integer"),
                Field("error_frames", "integer"),
                Field("bus_off", "boolean"),
                Field("tx_drops", "integer"),
                Field("tx_errors", "integer"),
                Field("rx_errors", "integer"),
                Field("cmd_clamped", "integer"),
                Field("cmd_invalid", "integer"),
                Field("laser_stale", "boolean"),
                Field("motor_stale", "boolean"),
                Field("roller_stale", "boolean"),
                Field("plant_state", "integer"),
                Field("plant_overruns", "integer"),
                Field("plant_heartbeat_age", unit="s"),
                Field("converter_heartbeat_age", unit="s"),
            ],
            description="Bus health snapshot (drivers/can_rig.py RigHealth)",
        )
        self.ch_operator = rec.register_channel(
            TOPIC_OPERATOR,
            "rig.OperatorCommand",
            [
                Field("command", "string"),
                Field("arguments", "string"),
                Field("accepted", "boolean"),
                Field("reason", "string"),
            ],
            description="Operator commands and their answers",
        )

    # -- lifecycle ----------------------------------------------------------------------
    def start(self, *, run_loop: bool = True) -> None:
        """Open the bus, start recording (if enabled) and start the loop thread.

        Raises :class:`InitializationError` when the bus cannot be opened. A recording
        that cannot start is reported (status, :attr:`events`) and the rig runs on.
        ``run_loop=False`` leaves the loop thread out: the caller then drives
        ``cycle.read/update/write`` itself (deterministic tests, benchmarks).
        """
        if self._thread is not None:
            raise OperationError("the daemon is already started")
        self.iface.configure()
        self._configured = True
        self.iface.activate(0.0)
        if self.config.recorder.enabled:
            try:
                self.recorder.start()
            except RigError as exc:
                self.recorder_start_error = str(exc)
                self.events.append(f"recording not started: {exc}")
        if not run_loop:
            return
        self._thread = threading.Thread(target=self._run_loop, name="rig-loop", daemon=True)
        self._thread.start()

    def _run_loop(self) -> None:
        try:
            self.loop_result = self.loop.run()
        except Exception as exc:  # reported to the front end; stop() still zeroes torque
            self.loop_error = f"{type(exc).__name__}: {exc}"
            self.events.append(f"control loop ended by an error: {self.loop_error}")

    @property
    def loop_alive(self) -> bool:
        """True while the loop thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def wait_running(self, timeout_s: float = 5.0) -> bool:
        """Wait until the loop has run its first cycle; False on timeout or loop death."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.cycle.cycles > 0:
                return True
            if self._thread is not None and not self._thread.is_alive():
                return False
            time.sleep(0.005)
        return False

    @property
    def rt_results(self) -> tuple[RtResult, ...]:
        """What the real-time set-up reported (after the loop started)."""
        return self.loop.rt_results + self.recorder.ship_rt_results

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop, send zero torque and a DISABLED heartbeat, close the bus and
        finish the recording. Safe to call more than once and after a failed start."""
        self.loop.request_stop()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                self.events.append(f"control loop did not stop within {timeout_s} s")
        if self._configured:
            # deactivate (ACTIVE only) sends zero torque and the DISABLED heartbeat.
            try:
                self.iface.cleanup()
            finally:
                self._configured = False
        self.recorder.close()

    # -- the handoff (any thread but the loop) ------------------------------------------
    def submit(self, request: Request) -> LoopCommand:
        """Queue a request for the loop; its answer appears in the returned command."""
        cmd = LoopCommand(request)
        self.commands.append(cmd)
        return cmd

    def set_reference(self, y_ref_f: float, y_ref_r: float) -> None:
        """Set the operator's reference [m] (the caller has checked the range)."""
        self.reference_target = (float(y_ref_f), float(y_ref_r))

    # -- views (any thread) ----------------------------------------------------------------
    def stats_summary(self) -> LoopStatsSummary | None:
        """The loop statistics (None before the first cycle)."""
        return self.stats.summary() if self.stats.cycles else None

    def loop_warnings(self, summary: LoopStatsSummary | None = None) -> list[str]:
        """Loop warnings past the configured thresholds (docs/loop.md)."""
        s = summary if summary is not None else self.stats_summary()
        if s is None:
            return []
        lc = self.config.loop
        return list(check_warnings(s, lc.warn_lateness_p99_s, lc.warn_overruns))

    def record_loop_stats(self, summary: LoopStatsSummary) -> None:
        """Push a loop summary to the recording (operator thread, off the loop)."""
        values = tuple(getattr(summary, f.name) for f in dataclasses.fields(summary))
        self.recorder.push(self.ch_loop_stats, time.monotonic_ns(), values)

    def record_operator(self, command: str, arguments: str, accepted: bool, reason: str) -> None:
        """Push an operator command and its answer to the recording (off the loop)."""
        self.recorder.push(
            self.ch_operator, time.monotonic_ns(), (command, arguments, accepted, reason)
        )

    def recorder_status(self) -> RecorderStatus:
        """The recorder's status snapshot."""
        return self.recorder.status()

    def state(self) -> State:
        """The safety state after the newest cycle (DISABLED before the first)."""
        out = self.cycle.safety_out
        return out.state if out is not None else State.DISABLED

    def telemetry(self) -> dict[str, Any]:
        """State, torques, references and measurement of the newest cycle (JSON-able)."""
        c = self.cycle
        out = c.safety_out
        m = c.measurement
        ref = c.reference
        cmd = c.command
        tgt = self.reference_target
        return {
            "t": c.t,
            "cycles": c.cycles,
            "state": out.state.name if out is not None else State.DISABLED.name,
            "fault": out.fault if out is not None else "",
            "controller_active": out.controller_active if out is not None else False,
            "torque_limit_Nm": out.torque_limit_Nm if out is not None else 0.0,
            "tau_f": cmd.tau_f,
            "tau_r": cmd.tau_r,
            "y_ref_f": ref.y_ref_f,
            "y_ref_r": ref.y_ref_r,
            "y_target_f": tgt[0],
            "y_target_r": tgt[1],
            "y_f": _finite_or_none(m.y_f),
            "psi_f": _finite_or_none(m.psi_f),
            "y_r": _finite_or_none(m.y_r),
            "psi_r": _finite_or_none(m.psi_r),
        }

    def bus_health(self) -> dict[str, Any] | None:
        """The newest bus-health snapshot as a dict (None before the first)."""
        h = self.cycle.health
        if h is None:
            return None
        out = dataclasses.asdict(h)
        out["e2e"] = {name: dataclasses.asdict(c) for name, c in h.e2e}
        return out

    def status(self) -> dict[str, Any]:
        """Everything an operator asks for in one JSON-able document."""
        summary = self.stats_summary()
        rec = dataclasses.asdict(self.recorder_status())
        if self.recorder_start_error and rec["state"] in ("idle", "failed"):
            rec["error"] = rec["error"] or self.recorder_start_error
        return {
            "telemetry": self.telemetry(),
            "loop": summary.as_dict() if summary is not None else None,
            "loop_running": self.loop_alive,
            "loop_error": self.loop_error,
            "loop_warnings": self.loop_warnings(summary),
            "rt": [str(r) for r in self.rt_results],
            "recorder": rec,
            "bus": self.bus_health(),
            "config": str(self.config.path),
            "limits": {
                "y_ref_limit_m": self.config.operator.y_ref_limit_m,
                "y_ref_rate_m_s": self.config.operator.y_ref_rate_m_s,
                "tau_max_Nm": self.config.controller.tau_max,
            },
        }


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
