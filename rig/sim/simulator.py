"""The plant simulator: the nonlinear running-gear model behind the rig's CAN protocol.

:class:`PlantSimulator` is a :class:`rig.loop.Cycle` run by the project's fixed-rate
loop (:class:`rig.loop.Loop`) at its own rate (``[loop]`` of config/plant-sim.toml,
1 kHz). Each cycle:

- ``read(t, dt)``: take in the torque frames and controller heartbeats
  (:class:`drivers.can_plant.PlantCanInterface`), fault commands that arrived over zenoh,
  and the scenario's faults that are due; notice skipped periods (an overrun);
- ``update(t, dt)``: the four converters (each with its own command timeout, an optional
  rate limit and first-order lag), then one period of the nonlinear model
  (:func:`plant.nonlinear.make_rhs`, :class:`plant.integrate.Ros2`) with
  tau_i = (tau_ir - tau_il) / 2, then the laser sensors (noise, latency, quantisation,
  range);
- ``write(t, dt)``: send LASER_F/R, MOTOR_xx, ROLLER and PLANT_STATUS when due by their
  DBC periods (``PlantCanInterface.due``), minus the frames a fault drops.

Recording: like the daemon, the simulator records to MCAP (:class:`rig.recorder.Recorder`,
``[recorder]`` settings from config/recorder.toml with the plant's own keys of
config/plant-sim.toml over them): the true model state, the applied torques, the
lasers as sent, its loop timing, fault events and every raw CAN frame in and out (a
frame tap on :class:`drivers.can_plant.PlantCanInterface`). The loop only pushes tuples
(``Recorder.push`` never blocks); the channels and their row builders are declared in
rig/sim/channels.py (docs/plant-sim.md lists them).

Time: ``t`` is the loop's time (deadline index times the period, so it jumps over
skipped deadlines). The simulated time advances by exactly one nominal period per
cycle; a period the loop skipped is not simulated but counted as lost real time
(:attr:`PlantSimulator.lost_periods`), the overrun is counted
(:attr:`PlantSimulator.overruns`, sent in PLANT_STATUS) and the plant state is
DEGRADED for ``degraded_hold_s`` after it.

Threads: the loop thread runs the cycle; zenoh callbacks only append to a deque that
the loop drains; :meth:`PlantSimulator.status` may be called from any thread.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import math
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from roller_rig.drivers.can_link import BusFactory, error_frame
from roller_rig.drivers.can_plant import (
    ACTIVE_STATES,
    TX_FRAMES,
    ControllerWatch,
    PlantCanInterface,
)
from roller_rig.drivers.can_rig import ConverterState, LaserState, PlantState, RollerState
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.registry import DEFAULT_BUS_TOML, BusConfig, bus_config_from_table
from roller_rig.drivers.zenoh_session import ZenohSessionConfig, open_session
from roller_rig.plant.integrate import Ros2
from roller_rig.plant.nonlinear import make_rhs
from roller_rig.plant.params import PlantParams, load_plant_params
from roller_rig.rig.config import (
    CONFIG_DIR,
    apply_overrides,
    bounded,
    config_file,
    from_table,
    load_toml,
)
from roller_rig.rig.errors import ConfigError, InitializationError, RigError
from roller_rig.rig.recording.recorder import (
    Recorder,
    RecorderConfig,
    RecorderStatus,
    shipper_rt,
)
from roller_rig.rig.runtime.loop import Loop, LoopResult
from roller_rig.rig.runtime.rt import LoopConfig, describe, loop_config_from_doc
from roller_rig.rig.runtime.stats import LoopStats
from roller_rig.rig.sim import channels
from roller_rig.rig.sim.channels import Faults, Laser, ModelState, Timing, Torque
from roller_rig.rig.sim.faults import (
    LASER_FRAMES,
    Fault,
    FaultKind,
    command_grants,
    fault_from_json,
    fault_key,
    status_key,
)

DEFAULT_PLANT_SIM_TOML = CONFIG_DIR / "plant-sim.toml"

PLANT_SIM_TABLES = ("plant_sim", "loop", "files", "recorder")
"""Tables of config/plant-sim.toml."""
OVERRIDE_SECTIONS = (*PLANT_SIM_TABLES, "bus")
"""Sections a ``section.key=value`` override of :func:`load_setup` may name."""

RECORDING_LINE = "plant: recording to "
"""The line `rig plant` prints on stdout, followed by the recording's path, when it
records: a parent process (the demo) reads the path from it."""

_I_LASER_F = TX_FRAMES.index("LASER_F")
_I_LASER_R = TX_FRAMES.index("LASER_R")
_I_MOTOR = tuple(TX_FRAMES.index(f"MOTOR_{w}") for w in ("FR", "FL", "RR", "RL"))
_I_ROLLER = TX_FRAMES.index("ROLLER")
_I_STATUS = TX_FRAMES.index("PLANT_STATUS")
_INF = math.inf
_EPS = 1e-9
"""Time tolerance [s]: loop times are k * period in floats (0.1 + 0.02 > 0.12)."""


# -- configuration ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ConverterConfig:
    """The four wheel-motor converters (identical).

    cmd_timeout_s: a converter that has had no valid torque frame for this long sets its
    torque to zero and reports CMD_TIMEOUT [s].
    lag_s: time constant of the first-order lag from command to torque [s] (0 = none).
    rate_limit: largest torque slew rate [N m/s] (0 = none).
    asymmetry_tol: the right and left commands of a bridge count as asymmetric when
    |tau_ir + tau_il| exceeds this [N m].
    heartbeat_timeout_s: the converters obey the controller while its newest valid
    CTRL_HEARTBEAT is at most this old and says RUNNING or QUICKSTOP [s]; otherwise
    their torque is zero at once.
    counter_error_limit, counter_error_window_s: this many REPEATED/SEQUENCE/SYNC results of
    TORQUE_CMD and CTRL_HEARTBEAT within the window [s] mean two interleaved senders: a
    second controller (FAULT).
    second_controller_clear_s: that fault clears after this long without a sign of a
    second controller, once the controller's heartbeat says it is not active [s].
    """

    cmd_timeout_s: float = bounded(gt=0.0, le=10.0, unit="s", default=0.02)
    lag_s: float = bounded(ge=0.0, le=10.0, unit="s", default=0.0)
    rate_limit: float = bounded(ge=0.0, le=1e6, unit="N m/s", default=0.0)
    asymmetry_tol: float = bounded(ge=0.0, le=40.0, unit="N m", default=0.015)
    heartbeat_timeout_s: float = bounded(gt=0.0, le=10.0, unit="s", default=0.05)
    counter_error_limit: int = bounded(ge=1, le=10_000, default=10)
    counter_error_window_s: float = bounded(gt=0.0, le=10.0, unit="s", default=0.1)
    second_controller_clear_s: float = bounded(gt=0.0, le=3600.0, unit="s", default=1.0)

    def watch(self) -> ControllerWatch:
        """The driver's view of these limits (:class:`drivers.can_plant.ControllerWatch`)."""
        return ControllerWatch(
            heartbeat_timeout_s=self.heartbeat_timeout_s,
            counter_error_limit=self.counter_error_limit,
            counter_error_window_s=self.counter_error_window_s,
            clear_s=self.second_controller_clear_s,
        )


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """The two laser sensors (one per axle bridge).

    noise_y, noise_psi: white Gaussian noise, standard deviation [m], [rad].
    quant_y, quant_psi: quantisation step [m], [rad]; 0 = the DBC resolution, which is
    also the floor (a finer step is refused: the frame cannot carry it).
    latency_samples: the laser values are delayed by this many plant periods.
    seed: of the noise generator (reproducible runs).
    """

    noise_y: float = bounded(ge=0.0, le=1e-3, unit="m", default=1e-6)
    noise_psi: float = bounded(ge=0.0, le=1e-2, unit="rad", default=10e-6)
    quant_y: float = bounded(ge=0.0, le=1e-3, unit="m", default=0.0)
    quant_psi: float = bounded(ge=0.0, le=1e-2, unit="rad", default=0.0)
    latency_samples: int = bounded(ge=0, le=1000, default=0)
    seed: int = bounded(ge=0, default=1)


@dataclass(frozen=True, slots=True)
class RollerConfig:
    """The roller drive.

    v_R: roller surface speed [m/s] (after the ramp).
    v_R_start: speed at start [m/s] when ramping (ramp_s > 0); the model needs v_R > 0.
    ramp_s: duration of the linear ramp from v_R_start to v_R [s] (0 = no ramp).
    ramp_step: the ramp is a staircase of this step [m/s]; each level's integrator is
    built at start-up (a new Jacobian per level), none in the loop.
    """

    v_R: float = bounded(gt=0.0, le=60.0, unit="m/s", default=2.0)
    v_R_start: float = bounded(gt=0.0, le=60.0, unit="m/s", default=0.5)
    ramp_s: float = bounded(ge=0.0, le=3600.0, unit="s", default=0.0)
    ramp_step: float = bounded(gt=0.0, le=60.0, unit="m/s", default=0.05)

    def levels(self) -> tuple[float, ...]:
        """The speeds of the staircase [m/s], first to last (one level without a ramp)."""
        if self.ramp_s <= 0.0 or self.v_R_start == self.v_R:
            return (self.v_R,)
        n = max(1, math.ceil(abs(self.v_R - self.v_R_start) / self.ramp_step - 1e-9))
        return tuple(self.v_R_start + (self.v_R - self.v_R_start) * k / n for k in range(n + 1))


@dataclass(frozen=True, slots=True)
class CommandConfig:
    """The zenoh session on which the plant takes fault commands and answers status.

    enabled: open it (off by default: it lets a peer falsify the plant's sensors).
    zenoh: the session (a commander connects to its listen endpoint); it always runs
    with the plant's role, "gateway" (its ``role`` key is ignored). Keys:
    rig/plant/<channel>/fault (put or get with a JSON fault; only a peer of role
    "fault"), rig/plant/<channel>/status (get: JSON status; roles "fault" and
    "observer"). Any other peer gets nothing (docs/security.md).
    """

    enabled: bool = bounded(default=False)
    zenoh: ZenohSessionConfig = dataclasses.field(
        default_factory=lambda: ZenohSessionConfig(
            listen=("tls/127.0.0.1:7461",), role="gateway"
        )
    )


@dataclass(frozen=True, slots=True)
class PlantSimConfig:
    """The ``[plant_sim]`` table of config/plant-sim.toml.

    plant: the plant parameter file, relative to the folder of the plant-sim.toml that
    names it unless absolute (:func:`load_setup` makes it absolute; a PlantSimConfig
    built in code: the package's config/).
    n_sub: integrator sub-steps per period. y_bound_m, psi_bound_rad: the model's
    physical bounds on |y_i| [m] and |psi_i| [rad]; a state beyond them, or not finite,
    is a diverged model: reported, the converters off, the model held (docs/plant-sim.md).
    degraded_hold_s: PLANT_STATUS shows DEGRADED
    for this long after an overrun [s]. report_interval_s: how often ``rig plant``
    prints its timing report and warnings [s].
    """

    plant: str = bounded(default="plant.toml")
    n_sub: int = bounded(ge=1, le=100, default=1)
    y_bound_m: float = bounded(gt=0.0, le=0.032, unit="m", default=0.01)
    psi_bound_rad: float = bounded(gt=0.0, le=0.065, unit="rad", default=0.05)
    degraded_hold_s: float = bounded(gt=0.0, le=3600.0, unit="s", default=1.0)
    report_interval_s: float = bounded(gt=0.0, le=3600.0, unit="s", default=1.0)
    converter: ConverterConfig = dataclasses.field(default_factory=ConverterConfig)
    sensor: SensorConfig = dataclasses.field(default_factory=SensorConfig)
    roller: RollerConfig = dataclasses.field(default_factory=RollerConfig)
    command: CommandConfig = dataclasses.field(default_factory=CommandConfig)

    @property
    def plant_path(self) -> Path:
        """The plant parameter file as a path (a missing file is a ConfigError)."""
        return config_file(self.plant, DEFAULT_PLANT_SIM_TOML, "[plant_sim] plant")


@dataclass(frozen=True, slots=True)
class PlantFilesConfig:
    """``[files]`` of config/plant-sim.toml: other configuration files the plant reads,
    relative to the folder of the plant-sim.toml that names them unless absolute (as
    rig.toml's ``[files]`` for the daemon).

    recorder: the shared recorder settings (table ``[recorder]``); the keys of
    plant-sim.toml's own ``[recorder]`` table replace that file's.
    """

    recorder: str = bounded(default="recorder.toml")

    def path(self, key: str, source: Path = DEFAULT_PLANT_SIM_TOML) -> Path:
        """The file of ``key`` (a field name) named in plant-sim.toml ``source``
        (:func:`rig.config.config_file`: a missing file is a ConfigError)."""
        return config_file(getattr(self, key), source, f"[files] {key}")


@dataclass(frozen=True, slots=True)
class PlantSimSetup:
    """Everything ``rig plant`` runs with: the simulator, its loop, its side of the bus,
    its recorder settings, and where they came from (``path``, ``sources``,
    ``overrides``; for the recording's resolved configuration)."""

    sim: PlantSimConfig
    loop: LoopConfig
    bus: BusConfig
    recorder: RecorderConfig
    files: PlantFilesConfig = dataclasses.field(default_factory=PlantFilesConfig)
    path: str = ""
    sources: dict[str, str] = dataclasses.field(default_factory=dict)
    overrides: tuple[str, ...] = ()

    def document(self, params: PlantParams | None = None) -> dict[str, Any]:
        """The resolved configuration as one JSON-able document (for recordings): the
        setup's sources and overrides, ``plant_sim``, ``loop``, ``bus`` (the plant's
        mirrored side), ``recorder`` and, if given, the plant parameters."""
        doc: dict[str, Any] = {
            "setup": {
                "path": self.path,
                "sources": dict(self.sources),
                "overrides": list(self.overrides),
                "files": dataclasses.asdict(self.files),
            },
            "plant_sim": dataclasses.asdict(self.sim),
            "loop": describe(self.loop),
            "bus": dataclasses.asdict(self.bus),
            "recorder": dataclasses.asdict(self.recorder),
        }
        if params is not None:
            doc["plant"] = dataclasses.asdict(params)
        return doc


def load_setup(
    path: str | Path | None = None,
    overrides: Sequence[str] = (),
    bus_path: str | Path | None = None,
) -> PlantSimSetup:
    """Load config/plant-sim.toml (``[plant_sim]``, ``[loop]``, ``[files]``,
    ``[recorder]``), the ``[bus]`` table of ``bus_path`` (default config/bus.toml) and the
    ``[recorder]`` table of ``[files] recorder`` (default config/recorder.toml), with
    plant-sim.toml's ``[recorder]`` keys over it; apply ``section.key=value`` overrides
    (``plant_sim.*``, ``loop.*``, ``bus.*``, ``files.*`` before the files are read,
    ``recorder.*``), and mirror the bus for the plant side. Every problem is a
    :class:`ConfigError` naming the file, the table and the key."""
    p = Path(path) if path is not None else DEFAULT_PLANT_SIM_TOML
    doc = load_toml(p)
    unknown = sorted(set(doc) - set(PLANT_SIM_TABLES))
    if unknown:
        raise ConfigError(
            f"{p}: unknown table(s) {', '.join(map(repr, unknown))}; expected "
            f"{', '.join(f'[{t}]' for t in PLANT_SIM_TABLES)} (the bus comes "
            "from the bus file)"
        )
    for item in overrides:
        head = item.split("=", 1)[0].strip().split(".", 1)[0]
        if head not in OVERRIDE_SECTIONS:
            raise ConfigError(
                f"override {item!r}: section must be "
                f"{', '.join(OVERRIDE_SECTIONS[:-1])} or {OVERRIDE_SECTIONS[-1]}"
            )
    mark = " (with overrides)" if overrides else ""
    files_doc = apply_overrides(
        {"files": doc.get("files", {})}, [o for o in overrides if o.strip().startswith("files.")]
    )
    files = from_table(PlantFilesConfig, files_doc["files"], f"{p}{mark} [files]")
    own_rec = doc.get("recorder", {})
    # the plant's own [recorder] keys, checked against their own file first
    from_table(RecorderConfig, own_rec, f"{p} [recorder]")
    rp = files.path("recorder", p)
    rec_doc = load_toml(rp)
    if "recorder" not in rec_doc or not isinstance(rec_doc["recorder"], dict):
        raise ConfigError(f"{rp}: missing table [recorder]")
    bp = Path(bus_path) if bus_path is not None else DEFAULT_BUS_TOML
    bus_doc = load_toml(bp)
    if "bus" not in bus_doc:
        raise ConfigError(f"{bp}: missing table [bus]")
    doc = {
        "plant_sim": doc.get("plant_sim", {}),
        "loop": doc.get("loop", {}),
        "bus": bus_doc["bus"],
        "recorder": {**rec_doc["recorder"], **own_rec},
    }
    doc = apply_overrides(doc, [o for o in overrides if not o.strip().startswith("files.")])
    where = f"{p}{mark}"
    sim = from_table(PlantSimConfig, doc["plant_sim"], f"{where} [plant_sim]")
    sim = dataclasses.replace(sim, plant=str(config_file(sim.plant, p, "[plant_sim] plant")))
    loop = loop_config_from_doc(doc, f"{where} [loop]")
    bus = bus_config_from_table(doc["bus"], bp, f"{bp} [bus]").for_plant()
    recorder = from_table(
        RecorderConfig, doc["recorder"], f"{rp} [recorder] with {p} [recorder]{mark}"
    )
    return PlantSimSetup(
        sim=sim,
        loop=loop,
        bus=bus,
        recorder=recorder,
        files=files,
        path=str(p),
        sources={"bus": str(bp), "recorder": str(rp)},
        overrides=tuple(overrides),
    )


# -- status ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlantSimStatus:
    """A snapshot of the simulator (any thread; fields may be one cycle apart).

    t: loop time [s]; sim_time: simulated time [s]; cycles; overruns: cycles that
    overran; lost_periods / lost_time_s: periods skipped, not simulated [count, s];
    plant_state: PlantState value; v_R [m/s]; x: the model state (12, plant/nonlinear.py
    order); tau_applied: (tau_f, tau_r) into the model [N m]; conv_state: per wheel;
    torque_frames: valid torque frames; asymmetric_cycles: cycles whose commands were
    not equal and opposite on a bridge; fault_active; faults_applied; command_errors;
    jacobian_refreshes: how often the integrator rebuilt its Jacobian because a wheel's
    contact regime changed (each costs about 0.7 ms inside a cycle, plant/integrate.py);
    recorder: the recorder's status (state, path, counts, error).
    fault: the plant's own fault while it holds the converters off ("" when none): a
    second controller on the bus, or a diverged model state. controller_instance: the
    instance id of the controller obeyed (-1: none yet); controller_obeyed: its torque
    is applied now.
    """

    t: float
    sim_time: float
    cycles: int
    overruns: int
    lost_periods: int
    lost_time_s: float
    plant_state: int
    v_R: float
    x: tuple[float, ...]
    tau_applied: tuple[float, float]
    conv_state: tuple[int, int, int, int]
    torque_frames: int
    asymmetric_cycles: int
    fault_active: bool
    faults_applied: int
    command_errors: int
    jacobian_refreshes: int
    recorder: RecorderStatus
    fault: str = ""
    controller_instance: int = -1
    controller_obeyed: bool = False

    def as_dict(self) -> dict[str, Any]:
        """The snapshot as JSON-ready data."""
        return dataclasses.asdict(self)


# -- the simulator ---------------------------------------------------------------------


class PlantSimulator:
    """The simulated rig: a :class:`rig.loop.Cycle` (read / update / write).

    setup: configuration; params: plant parameters (default: ``setup.sim.plant_path``);
    scenario: faults to inject at their times; codec, bus_factory: as for
    :class:`drivers.can_plant.PlantCanInterface` (tests). Call :meth:`open` first and
    :meth:`close` last; :meth:`run` runs the fixed-rate loop in the calling thread, or
    call the three cycle methods yourself (tests) with ``t = k * period``.
    """

    def __init__(
        self,
        setup: PlantSimSetup,
        *,
        params: PlantParams | None = None,
        scenario: Sequence[Fault] = (),
        codec: Codec | None = None,
        bus_factory: BusFactory | None = None,
    ) -> None:
        cfg = setup.sim
        self.setup = setup
        self.cfg = cfg
        self.period = setup.loop.period_s
        """Nominal period [s]."""
        self.params = params if params is not None else load_plant_params(cfg.plant_path)
        self.iface = PlantCanInterface(setup.bus, codec, bus_factory, cfg.converter.watch())
        codec = self.iface.codec
        # model: one integrator per v_R level, built now (0.7 ms each), none in the loop
        self.levels = cfg.roller.levels()
        self._steppers = [
            Ros2.about_equilibrium(make_rhs(self.params, v), self.period, cfg.n_sub)
            for v in self.levels
        ]
        self._level = 0
        self._stepper = self._steppers[0]
        self.v_R = self.levels[0]
        """Current roller speed of the model [m/s]."""
        self._ramp_dt = cfg.roller.ramp_s / (len(self.levels) - 1) if len(self.levels) > 1 else _INF
        self.x: NDArray[np.float64] = np.zeros(12)
        """Model state (plant/nonlinear.py order): dOmega relative to -v_R / r0."""
        # sensors
        lf = codec.frame("LASER_F")
        sy = lf.signals[lf.index("y_f")]
        spsi = lf.signals[lf.index("psi_f")]
        s = cfg.sensor
        for name, q, res in (
            ("quant_y", s.quant_y, sy.scale),
            ("quant_psi", s.quant_psi, spsi.scale),
        ):
            if 0.0 < q < res * (1.0 - 1e-9):
                raise ConfigError(
                    f"[plant_sim.sensor] {name} = {q!r} is finer than the DBC "
                    f"resolution {res!r} (the floor)"
                )
        self.q_y = s.quant_y if s.quant_y > 0.0 else sy.scale
        """Quantisation step of y [m]."""
        self.q_psi = s.quant_psi if s.quant_psi > 0.0 else spsi.scale
        """Quantisation step of psi [rad]."""
        self.y_max = min(sy.maximum, -sy.minimum)
        """Laser range in y (the DBC range) [m]."""
        self.psi_max = min(spsi.maximum, -spsi.minimum)
        """Laser range in psi [rad]."""
        self._rng = random.Random(s.seed)
        n_delay = s.latency_samples + 1
        self._delay = [[0.0, 0.0, 0.0, 0.0] for _ in range(n_delay)]
        self._delay_i = 0
        self.laser_out = [0.0, 0.0, 0.0, 0.0]
        """The laser values last formed (y_f, psi_f, y_r, psi_r) [m, rad], as sent."""
        self.laser_state = [0, 0]
        """LaserState of the front and rear laser."""
        # converters
        self.tau_act = [0.0, 0.0, 0.0, 0.0]
        """Actual motor torques per wheel [N m] (WHEELS order)."""
        self.conv_state = [int(ConverterState.READY)] * 4
        c = cfg.converter
        # 1 ns of slack: loop times are k * period in floats (49 ms + 20 ms > 69 ms)
        self._cmd_timeout = c.cmd_timeout_s + 1e-9
        self._lag_a = 1.0 - math.exp(-self.period / c.lag_s) if c.lag_s > 0.0 else 1.0
        self._rate_step = c.rate_limit * self.period if c.rate_limit > 0.0 else _INF
        self.tau_applied = (0.0, 0.0)
        self.obeyed = False
        """The controller's torque was applied in the newest cycle."""
        # the plant's own faults (second controller, diverged model)
        self.model_fault = ""
        """Why the model is held ("" while it runs): a state not finite or beyond
        ``y_bound_m`` / ``psi_bound_rad``."""
        self.model_faults = 0
        """Divergences since start."""
        self._ctrl_fault_shown = ""
        self.alarms: collections.deque[str] = collections.deque(maxlen=100)
        """The plant's own faults and their ends, newest last (``rig plant`` prints
        them as warnings, also with --quiet)."""
        self.n_alarms = 0
        # faults
        self.scenario = tuple(sorted(scenario, key=lambda f: f.at if f.at is not None else 0.0))
        self._sched: list[Fault] = list(self.scenario)
        self._sched_i = 0
        self._commands: collections.deque[Fault] = collections.deque()
        n = len(TX_FRAMES)
        self._drop_until = [-_INF] * n
        self._crc_until = [-_INF] * n
        self._freeze_until = [-_INF] * n
        self._stuck_until = [-_INF, -_INF]
        self._stuck_val = [[0.0, 0.0], [0.0, 0.0]]
        self._bus_off_until = -_INF
        self._active_until = -_INF
        self._next_expiry = _INF
        self._pending_errors = 0
        self._pending_bus_off = False
        self._pending_stall = 0.0
        self.events: collections.deque[tuple[float, str]] = collections.deque(maxlen=1000)
        """(loop time, description) of the latest faults applied or ended (read off the loop)."""
        self.n_events = 0
        """Events appended to :attr:`events` so far (the deque keeps the last 1000)."""
        self.faults_applied = 0
        self.command_errors: collections.deque[str] = collections.deque(maxlen=100)
        """Refused fault commands (messages), newest last."""
        self.n_command_errors = 0
        # time keeping
        self.sim_time = 0.0
        """Simulated time [s]: one nominal period per cycle."""
        self.cycles = 0
        self.overruns = 0
        """Cycles after which the loop skipped deadlines."""
        self.lost_periods = 0
        """Periods skipped by the loop: real time not simulated."""
        self._t_prev = math.nan  # no previous cycle: the gap test below is False
        self._last_overrun_t = -_INF
        self.asymmetric_cycles = 0
        self._t = 0.0
        self._t_end = _INF
        self.plant_state = int(PlantState.RUNNING)
        self.stats = LoopStats(setup.loop.stats_window, setup.loop.overrun_window, self.period)
        self.loop: Loop | None = None
        self._session: Any = None
        self._decls: list[Any] = []
        self._lock = threading.Lock()
        # recording (docs/plant-sim.md "Recording")
        self._t_ns = 0
        """Log time of the current cycle [ns]: the loop's deadline on the monotonic clock
        (``Loop.t0_ns + t``; just ``t`` when the cycle is stepped by hand)."""
        self._skipped = 0
        """Periods skipped just before the current cycle."""
        self._refreshes_before = 0
        """Jacobian refreshes of the integrators of the v_R levels already left."""
        try:
            dbc_text = setup.bus.dbc_path.read_text()
        except OSError as exc:
            raise InitializationError(f"cannot read the DBC {setup.bus.dbc_path}: {exc}") from exc
        self.recorder = Recorder(
            setup.recorder, dbc_text=dbc_text, resolved_config=setup.document(self.params)
        )
        """The plant's MCAP recorder; started by :meth:`open` when ``[recorder] enabled``."""
        self.recorder_start_error = ""
        """Why the recording did not start ("" if it did or was not asked for)."""
        self._ch = channels.register(self.recorder, setup.bus.channel)
        # the writer works between the plant's cycles, not during them, and with the RT
        # options on the loop's core beneath the loop (rig/recorder.py, align_to_loop)
        prio, cpus = shipper_rt(setup.loop)
        self.recorder.align_to_loop(
            self._loop_t0_ns,
            setup.loop.period_ns,
            sched_fifo_priority=prio,
            cpu_affinity=cpus,
            cycle_end_ns=self._loop_cycle_end_ns,
        )
        if setup.recorder.enabled:
            self.iface.frame_tap = self._on_frame

    def _loop_cycle_end_ns(self) -> int:
        loop = self.loop
        return loop.cycle_end_ns if loop is not None else 0

    def _loop_t0_ns(self) -> int:
        loop = self.loop
        return loop.t0_ns if loop is not None and loop.running else 0

    # The frame tap (drivers/can_interface.py FrameTap): called inside iface.read/write.
    def _on_frame(self, msg: can.Message, sent: bool) -> None:
        self.recorder.push_frame(
            self._ch.can_tx if sent else self._ch.can_rx,
            self._t_ns,
            msg.arbitration_id,
            msg.is_fd,
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            msg.data,
            msg.bitrate_switch,
            msg.error_state_indicator,
        )

    # -- lifecycle -----------------------------------------------------------------------

    def open(self, t: float = 0.0) -> None:
        """Open the bus (and the command session if enabled); raises InitializationError."""
        self.iface.configure()
        try:
            self.iface.activate(t)
            if self.cfg.command.enabled:
                self._open_commands()
        except BaseException:
            self.close()
            raise
        if self.setup.recorder.enabled:
            try:
                self.recorder.start()
            except RigError as exc:  # the plant runs on without a recording, and says so
                self.recorder_start_error = str(exc)

    def close(self) -> None:
        """Close the command session and the bus, finish the recording (idempotent)."""
        try:
            for d in self._decls:
                with contextlib.suppress(Exception):  # already gone with the session
                    d.undeclare()
            self._decls = []
            session, self._session = self._session, None
            if session is not None:
                session.close()
            self.iface.cleanup()
        finally:
            self.recorder.close()

    def _open_commands(self) -> None:
        ch = self.setup.bus.channel
        # the plant's identity is the gateway role whatever the table says
        zcfg = dataclasses.replace(self.cfg.command.zenoh, role="gateway")
        self._session = open_session(zcfg, command_grants(ch))
        s = self._session
        self._decls.append(s.declare_subscriber(fault_key(ch), self._on_fault_sample))
        self._decls.append(s.declare_queryable(fault_key(ch), self._on_fault_query))
        self._decls.append(s.declare_queryable(status_key(ch), self._on_status_query))

    def _command(self, payload: bytes) -> str:
        where = f"fault command on {fault_key(self.setup.bus.channel)}"
        try:
            fault = fault_from_json(payload, where)
        except RigError as exc:
            with self._lock:
                self.command_errors.append(str(exc))
                self.n_command_errors += 1
            # the command thread, not the loop: log time is the monotonic clock now
            row = Faults.row("refused", str(exc))
            self.recorder.push(self._ch.faults, time.monotonic_ns(), row)
            raise
        self.inject(fault)
        return fault.describe()

    def _on_fault_sample(self, sample: Any) -> None:
        # a refused put is recorded in command_errors: there is no one to answer
        with contextlib.suppress(RigError):
            self._command(bytes(sample.payload.to_bytes()))

    def _on_fault_query(self, query: Any) -> None:
        payload = query.payload
        try:
            if payload is None:
                raise ConfigError("fault command without a payload (a JSON fault object)")
            answer = {"ok": self._command(bytes(payload.to_bytes()))}
        except RigError as exc:
            answer = {"error": str(exc)}
        query.reply(query.key_expr, json.dumps(answer))

    def _on_status_query(self, query: Any) -> None:
        query.reply(query.key_expr, json.dumps(self.status().as_dict()))

    def inject(self, fault: Fault) -> None:
        """Queue ``fault`` (any thread); the loop applies it at its ``at`` or next cycle."""
        self._commands.append(fault)

    # -- running -------------------------------------------------------------------------

    def run(self, duration_s: float | None = None, max_cycles: int | None = None) -> LoopResult:
        """Run the fixed-rate loop in this thread until :meth:`request_stop`, ``duration_s``
        of loop time [s] or ``max_cycles``. Call :meth:`open` first."""
        self._t_end = _INF if duration_s is None else duration_s
        self.loop = Loop(self, self.setup.loop, max_cycles=max_cycles, stats=self.stats)
        return self.loop.run()

    def request_stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (any thread)."""
        self._t_end = -_INF
        loop = self.loop
        if loop is not None:
            loop.request_stop()

    # -- the cycle -----------------------------------------------------------------------

    def read(self, t: float, dt: float) -> None:
        """Take in frames and faults at loop time ``t`` [s]; count skipped periods."""
        self._t = t
        loop = self.loop
        self._t_ns = (loop.t0_ns if loop is not None else 0) + round(t * 1e9)
        gap = t - self._t_prev
        skipped = 0
        if gap > 1.5 * self.period:
            skipped = round(gap / self.period) - 1
            self.overruns += 1
            self.lost_periods += skipped
            self._last_overrun_t = t
        self._skipped = skipped
        self._t_prev = t
        self.iface.read(t, dt)
        commands = self._commands
        while commands:
            f = commands.popleft()
            if f.at is None or f.at <= t + _EPS:
                self._apply(f, t)
            else:
                self._schedule(f)
        sched = self._sched
        while self._sched_i < len(sched) and sched[self._sched_i].at <= t + _EPS:  # type: ignore[operator]
            self._apply(sched[self._sched_i], t)
            self._sched_i += 1
        if t >= self._next_expiry:
            self._expire(t)

    def update(self, t: float, dt: float) -> None:
        """Converters, one period of the model, the lasers."""
        if self._pending_stall > 0.0:
            time.sleep(self._pending_stall)  # an injected stall: the point is to overrun
            self._pending_stall = 0.0
        iface = self.iface
        cmd = iface.tau
        c = self.cfg.converter
        if iface.controller_fault != self._ctrl_fault_shown:  # rare: a fault, its end
            self._controller_fault_changed(t)
        faulted = bool(self.model_fault or iface.controller_fault)
        obeyed = not faulted and iface.obeyed(t)
        self.obeyed = obeyed
        fresh = obeyed and iface.torque_t is not None and t - iface.torque_t <= self._cmd_timeout
        act = self.tau_act
        off = False  # the converters disabled: torque zero at once, not through the lag
        if faulted:
            state = int(ConverterState.FAULT)
            off = True
        elif not obeyed:
            # a controller that acted and went silent: its command timed out
            silent = iface.armed and iface.ctrl_state in ACTIVE_STATES
            state = int(ConverterState.CMD_TIMEOUT if silent else ConverterState.READY)
            off = True
        elif fresh:
            state = int(ConverterState.ENABLED)
            tol = c.asymmetry_tol
            if abs(cmd[0] + cmd[1]) > tol or abs(cmd[2] + cmd[3]) > tol:
                self.asymmetric_cycles += 1
        else:
            state = int(
                ConverterState.READY if iface.torque_t is None else ConverterState.CMD_TIMEOUT
            )
        a = self._lag_a
        rs = self._rate_step
        cs = self.conv_state
        for k in range(4):
            if off:
                act[k] = 0.0
            else:
                target = cmd[k] if fresh else 0.0
                step = a * (target - act[k])
                if step > rs:
                    step = rs
                elif step < -rs:
                    step = -rs
                act[k] += step
            cs[k] = state
        tau_f = 0.5 * (act[0] - act[1])
        tau_r = 0.5 * (act[2] - act[3])
        self.tau_applied = (tau_f, tau_r)
        self.cycles += 1
        self.sim_time = self.cycles * self.period
        if not self.model_fault:  # a diverged model is held until cleared
            x = self._step_model(t)
            if x is not None:
                if self.sim_time >= (self._level + 1) * self._ramp_dt and self._level + 1 < len(
                    self.levels
                ):
                    self._next_level(x)
                else:
                    self.x = x
        self._sense(t)
        rec = self.recorder
        if rec.recording:  # tuples of floats, ints and bools only; push never blocks
            t_ns = self._t_ns
            push = rec.push
            ch = self._ch
            push(ch.state, t_ns, ModelState.row(self.sim_time, self.v_R, self.x))
            push(ch.torque, t_ns, Torque.row(cmd, act, tau_f, tau_r, fresh, state))

    def _step_model(self, t: float) -> NDArray[np.float64] | None:
        """One period of the model; None (and the model held, reported) if the new
        state is not finite or beyond its physical bounds, or the step failed."""
        try:
            x = self._stepper.step(self.x, self.tau_applied)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            self._diverged(t, f"the model step failed ({type(exc).__name__}: {exc})")
            return None
        total = float(x.sum())  # NaN or inf anywhere makes the sum so
        yb = self.cfg.y_bound_m
        pb = self.cfg.psi_bound_rad
        if (
            total - total == 0.0
            and abs(x[0]) <= yb
            and abs(x[1]) <= yb
            and abs(x[2]) <= pb
            and abs(x[3]) <= pb
        ):
            return x
        self._diverged(t, self._divergence_text(x))
        return None

    def _divergence_text(self, x: NDArray[np.float64]) -> str:
        names = ("y_f", "y_r", "psi_f", "psi_r", "dy_f", "dy_r", "dpsi_f", "dpsi_r")
        bad = [n for n, v in zip(names, x[:8], strict=True) if not math.isfinite(float(v))]
        bad += [
            f"dOmega_{w}"
            for w, v in zip(("fr", "fl", "rr", "rl"), x[8:12], strict=True)
            if not math.isfinite(float(v))
        ]
        if bad:
            return f"the model state is not finite ({', '.join(bad)})"
        yb, pb = self.cfg.y_bound_m, self.cfg.psi_bound_rad
        out = [
            f"|{n}| = {abs(float(v)) * 1e3:.2f} {u} > {b * 1e3:.2f} {u}"
            for n, v, b, u in (
                ("y_f", x[0], yb, "mm"),
                ("y_r", x[1], yb, "mm"),
                ("psi_f", x[2], pb, "mrad"),
                ("psi_r", x[3], pb, "mrad"),
            )
            if not abs(float(v)) <= b
        ]
        return f"the model state is beyond its physical bounds ({', '.join(out)})"

    def _diverged(self, t: float, why: str) -> None:
        """The model diverged: hold it (at the last good state; at equilibrium if that
        is not finite either), converters off from the next cycle on, report."""
        if not math.isfinite(float(self.x.sum())):
            self.x = np.zeros(12)
            why += "; model reset to equilibrium"
        else:
            why += "; model held at its last state"
        text = f"plant model diverged at t = {self.sim_time:.3f} s: {why}; converters off"
        self.model_fault = text
        self.model_faults += 1
        self._alarm(t, "diverged", text)

    def _controller_fault_changed(self, t: float) -> None:
        iface = self.iface
        text = iface.controller_fault
        if text and text != self._ctrl_fault_shown:
            self._alarm(t, "second_controller", f"{text}; converters off")
        elif not text and self._ctrl_fault_shown:
            self._alarm(
                t,
                "second_controller_ended",
                f"ended: second controller (instance 0x{iface.ctrl_instance:08X} alone "
                "and not active)",
            )
        self._ctrl_fault_shown = text

    def _alarm(self, t: float, code: str, text: str) -> None:
        """A plant fault or its end: an event (recorded), and a warning for the log."""
        self._event(t, code, text)
        self.alarms.append(text)
        self.n_alarms += 1

    def _next_level(self, x: NDArray[np.float64]) -> None:
        """Switch to the next v_R level: omega_ij is kept, so dOmega is re-based."""
        v_old = self.v_R
        self._level += 1
        v_new = self.levels[self._level]
        self._refreshes_before += self._stepper.refreshes
        x = x.copy()
        x[8:12] += (v_new - v_old) / self.params.r0
        self.x = x
        self.v_R = v_new
        self._stepper = self._steppers[self._level]

    def _sense(self, t: float) -> None:
        xl = self.x
        s = self.cfg.sensor
        gauss = self._rng.gauss
        ny, npsi = s.noise_y, s.noise_psi
        slot = self._delay[self._delay_i]
        slot[0] = float(xl[0]) + (gauss(0.0, ny) if ny > 0.0 else 0.0)
        slot[1] = float(xl[2]) + (gauss(0.0, npsi) if npsi > 0.0 else 0.0)
        slot[2] = float(xl[1]) + (gauss(0.0, ny) if ny > 0.0 else 0.0)
        slot[3] = float(xl[3]) + (gauss(0.0, npsi) if npsi > 0.0 else 0.0)
        self._delay_i = (self._delay_i + 1) % len(self._delay)
        old = self._delay[self._delay_i]  # the oldest: latency_samples periods ago
        out = self.laser_out
        qy, qp = self.q_y, self.q_psi
        for b in (0, 1):
            y = old[2 * b]
            psi = old[2 * b + 1]
            if self._stuck_until[b] > t:
                y, psi = self._stuck_val[b]
            # never round a NaN or inf (the model is held finite; this is the last guard)
            if not abs(y) <= 1.0:
                y = 1.0 if y > 0.0 else -1.0
            if not abs(psi) <= 1.0:
                psi = 1.0 if psi > 0.0 else -1.0
            y = round(y / qy) * qy
            psi = round(psi / qp) * qp
            out[2 * b] = y
            out[2 * b + 1] = psi
            self.laser_state[b] = int(
                LaserState.OUT_OF_RANGE
                if abs(y) > self.y_max or abs(psi) > self.psi_max
                else LaserState.OK
            )

    def write(self, t: float, dt: float) -> None:
        """Send the frames due at loop time ``t`` [s], minus the dropped ones."""
        iface = self.iface
        due = iface.due
        drop = self._drop_until
        out = self.laser_out
        ls = self.laser_state
        sent_f = sent_r = False
        link = iface.link
        link.begin_batch()  # one zenoh message for the cycle's frames (drivers/can_link.py)
        if due("LASER_F", t, dt) and drop[_I_LASER_F] <= t:
            sent_f = iface.send_laser("f", out[0], out[1], ls[0])
        if due("LASER_R", t, dt) and drop[_I_LASER_R] <= t:
            sent_r = iface.send_laser("r", out[2], out[3], ls[1])
        omega0 = -self.v_R / self.params.r0
        x = self.x
        for k in range(4):
            i = _I_MOTOR[k]
            if due(TX_FRAMES[i], t, dt) and drop[i] <= t:
                iface.send_motor(k, omega0 + float(x[8 + k]), self.tau_act[k], self.conv_state[k])
        if due("ROLLER", t, dt) and drop[_I_ROLLER] <= t:
            ramping = self._level + 1 < len(self.levels)
            iface.send_roller(
                self.v_R, int(RollerState.RAMPING if ramping else RollerState.AT_SPEED)
            )
        degraded = t - self._last_overrun_t < self.cfg.degraded_hold_s
        self.plant_state = int(
            PlantState.FAULT
            if self.model_fault or iface.controller_fault
            else (PlantState.DEGRADED if degraded else PlantState.RUNNING)
        )
        if due("PLANT_STATUS", t, dt) and drop[_I_STATUS] <= t:
            iface.send_status(self.plant_state, self.overruns, self._active_until > t)
        if self._pending_errors:
            for _ in range(self._pending_errors):
                iface.send_error_frame()
            self._pending_errors = 0
        if self._pending_bus_off:
            iface.send_error_frame(bus_off=True)
            self._pending_bus_off = False
        link.end_batch()
        rec = self.recorder
        if rec.recording:
            t_ns = self._t_ns
            push = rec.push
            ch = self._ch
            push(ch.laser, t_ns, Laser.row(out, ls, sent_f, sent_r))
            refreshes = self._refreshes_before + self._stepper.refreshes
            push(
                ch.timing,
                t_ns,
                Timing.row(
                    dt,
                    self.stats,  # the previous cycle's phases (this one is not stored yet)
                    self._skipped,
                    self.overruns,
                    self.lost_periods,
                    self.plant_state,
                    refreshes,
                ),
            )
        if t >= self._t_end:
            self.request_stop()

    # -- faults (loop thread) ------------------------------------------------------------

    def _event(self, t: float, code: str, text: str) -> None:
        self.events.append((t, text))
        self.n_events += 1
        # rare (a fault applied or ended): two short strings are fine in the loop
        self.recorder.push(self._ch.faults, self._t_ns, Faults.row(code, text))

    def _schedule(self, fault: Fault) -> None:
        at = fault.at if fault.at is not None else 0.0
        sched = self._sched
        i = self._sched_i
        while i < len(sched) and (sched[i].at or 0.0) <= at:
            i += 1
        sched.insert(i, fault)

    def _until(self, t: float, fault: Fault) -> float:
        end = t + fault.duration - _EPS  # active for t in [at, at + duration)
        if end > self._active_until:
            self._active_until = end
        if end < self._next_expiry:
            self._next_expiry = end
        return end

    def _apply(self, fault: Fault, t: float) -> None:
        kind = fault.kind
        self.faults_applied += 1
        self._event(t, kind.value, f"applied: {fault.describe()}")
        i = TX_FRAMES.index(fault.frame) if fault.frame is not None else -1
        if kind is FaultKind.DROP:
            self._drop_until[i] = max(self._drop_until[i], self._until(t, fault))
        elif kind is FaultKind.CORRUPT_CRC:
            self._crc_until[i] = max(self._crc_until[i], self._until(t, fault))
            self.iface.sender(TX_FRAMES[i]).corrupt_crc = True
        elif kind is FaultKind.FREEZE_COUNTER:
            self._freeze_until[i] = max(self._freeze_until[i], self._until(t, fault))
            self.iface.sender(TX_FRAMES[i]).frozen = True
        elif kind is FaultKind.STUCK_SENSOR:
            b = 0 if fault.frame == "LASER_F" else 1
            if self._stuck_until[b] <= t:  # hold the value it shows now
                self._stuck_val[b][0] = self.laser_out[2 * b]
                self._stuck_val[b][1] = self.laser_out[2 * b + 1]
            self._stuck_until[b] = max(self._stuck_until[b], self._until(t, fault))
        elif kind is FaultKind.ERROR_BURST:
            self._pending_errors += fault.count
            self._until(t, dataclasses.replace(fault, duration=self.period))
        elif kind is FaultKind.BUS_OFF:
            self._pending_bus_off = True
            dur = fault.duration if fault.duration > 0.0 else self.period
            self._bus_off_until = self._until(t, dataclasses.replace(fault, duration=dur))
            if fault.duration <= 0.0:
                self._bus_off_until = -_INF  # no recovery frame
        elif kind is FaultKind.STALL:
            self._pending_stall = fault.duration
            self._until(t, fault)
        elif kind is FaultKind.CLEAR:
            self._clear(t)

    def _clear(self, t: float) -> None:
        n = len(TX_FRAMES)
        for lst in (self._drop_until, self._crc_until, self._freeze_until):
            for i in range(n):
                if lst[i] > t:
                    lst[i] = t
        for b in (0, 1):
            if self._stuck_until[b] > t:
                self._stuck_until[b] = t
        if self._bus_off_until > t:
            self._bus_off_until = t
        self._active_until = t
        self._next_expiry = t
        self._expire(t)
        if self.model_fault:
            self.x = np.zeros(12)
            self.model_fault = ""
            self._alarm(t, "diverged_ended", "ended: diverged model (reset to equilibrium)")

    def _expire(self, t: float) -> None:
        """End the faults whose time is up; find the next expiry."""
        nxt = _INF
        for i, name in enumerate(TX_FRAMES):
            sender = self.iface.sender(name)
            u = self._crc_until[i]
            if u > t:
                nxt = min(nxt, u)
            elif sender.corrupt_crc:
                sender.corrupt_crc = False
                self._event(t, "corrupt_crc_ended", f"ended: corrupt_crc {name}")
            u = self._freeze_until[i]
            if u > t:
                nxt = min(nxt, u)
            elif sender.frozen:
                sender.frozen = False
                self._event(t, "freeze_counter_ended", f"ended: freeze_counter {name}")
            u = self._drop_until[i]
            if u > t:
                nxt = min(nxt, u)
            elif u > -_INF:
                self._drop_until[i] = -_INF
                self._event(t, "drop_ended", f"ended: drop {name}")
        for b, u in enumerate(self._stuck_until):
            if u > t:
                nxt = min(nxt, u)
            elif u > -_INF:
                self._stuck_until[b] = -_INF
                self._event(t, "stuck_sensor_ended", f"ended: stuck_sensor {LASER_FRAMES[b]}")
        if self._bus_off_until > t:
            nxt = min(nxt, self._bus_off_until)
        elif self._bus_off_until > -_INF:
            self._bus_off_until = -_INF
            self.iface.link.send(error_frame(restarted=True))
            self._event(t, "bus_off_ended", "ended: bus_off (restarted error frame sent)")
        if self._active_until > t:
            nxt = min(nxt, self._active_until)
        self._next_expiry = nxt

    # -- monitoring ----------------------------------------------------------------------

    @property
    def fault_active(self) -> bool:
        """Some fault injection is active (PLANT_STATUS.fault_injection_active)."""
        return self._active_until > self._t

    def status(self) -> PlantSimStatus:
        """A snapshot of the simulator (any thread)."""
        x = self.x
        cs = self.conv_state
        return PlantSimStatus(
            t=self._t,
            sim_time=self.sim_time,
            cycles=self.cycles,
            overruns=self.overruns,
            lost_periods=self.lost_periods,
            lost_time_s=self.lost_periods * self.period,
            plant_state=self.plant_state,
            v_R=self.v_R,
            x=tuple(float(v) for v in x),
            tau_applied=self.tau_applied,
            conv_state=(cs[0], cs[1], cs[2], cs[3]),
            torque_frames=self.iface.torque_frames,
            asymmetric_cycles=self.asymmetric_cycles,
            fault_active=self.fault_active,
            faults_applied=self.faults_applied,
            command_errors=self.n_command_errors,
            jacobian_refreshes=sum(st.refreshes for st in self._steppers),
            recorder=self.recorder.status(),
            fault=self.model_fault or self.iface.controller_fault,
            controller_instance=self.iface.ctrl_instance,
            controller_obeyed=self.obeyed,
        )
