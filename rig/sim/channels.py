"""The plant simulator's channel catalogue: every channel of its recording, declared once.

Each channel is a declaration (rig/recording/catalogue.py): topic, schema name, fields
(name, JSON type, unit, description) in row order and ``row``, the function the
simulator's cycle calls to build the value tuple. :class:`rig.sim.simulator.
PlantSimulator` registers :data:`RECORDED` in that order; docs/plant-sim.md describes
the channels. The row builders run on the loop thread every cycle: one flat tuple of
floats, ints and bools each (no dicts, no JSON, no I/O).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roller_rig.drivers.can_rig import WHEELS
from roller_rig.plant.linear import STATE_NAMES
from roller_rig.rig.recording.catalogue import FaultChannel, FrameChannel, RecordChannel
from roller_rig.rig.recording.recorder import Field, Recorder
from roller_rig.rig.runtime.stats import LoopStats

_STATE_UNITS = ("m", "m", "rad", "rad", "m/s", "m/s", "rad/s", "rad/s") + ("rad/s",) * 4
"""Units of :data:`plant.linear.STATE_NAMES`, in that order."""


class CanRx(FrameChannel):
    """Every raw frame the plant read (torque commands, controller heartbeats)."""

    topic = "/can/rx"
    direction = "rx"


class CanTx(FrameChannel):
    """Every raw frame the plant sent (lasers, motors, roller, status, error frames)."""

    topic = "/can/tx"
    direction = "tx"


class ModelState(RecordChannel):
    """The true state of the nonlinear model after this cycle's step."""

    topic = "/plant/state"
    schema = "rig.PlantModelState"
    description = (
        "True state of the nonlinear model after this cycle's step; "
        "wheel speed omega_ij = -v_R / r0 + dOmega_ij"
    )
    fields = (
        Field("t_sim", unit="s", description="simulated time (cycles x period)"),
        Field("v_R", unit="m/s", description="roller surface speed"),
        *(
            Field(n, unit=u, description="model state (plant/nonlinear.py)")
            for n, u in zip(STATE_NAMES, _STATE_UNITS, strict=True)
        ),
    )

    @staticmethod
    def row(sim_time: float, v_R: float, x: NDArray[np.float64]) -> tuple[float, ...]:
        """Simulated time [s], roller speed [m/s] and the model state ``x``."""
        return (sim_time, v_R, *x.tolist())


class Torque(RecordChannel):
    """The four converters' commands and outputs and the bridge torques applied."""

    topic = "/plant/torque"
    schema = "rig.PlantTorque"
    description = "Torques of the four converters and the bridge torques applied"
    fields = (
        *(Field(f"cmd_{w}", unit="N m", description="newest valid TORQUE_CMD") for w in WHEELS),
        *(Field(f"tau_{w}", unit="N m", description="converter output") for w in WHEELS),
        Field("tau_f", unit="N m", description="into the model: (tau_fr - tau_fl) / 2"),
        Field("tau_r", unit="N m", description="into the model: (tau_rr - tau_rl) / 2"),
        Field(
            "fresh",
            "boolean",
            description="applied: a torque frame within cmd_timeout_s from the obeyed "
            "controller, its heartbeat live and active",
        ),
        Field("conv_state", "integer", description="ConverterState of all four"),
    )

    @staticmethod
    def row(
        cmd: Sequence[float],
        act: Sequence[float],
        tau_f: float,
        tau_r: float,
        fresh: bool,
        conv_state: int,
    ) -> tuple[float | bool | int, ...]:
        """Commands and outputs per wheel (WHEELS order), bridge torques, freshness and
        the converters' state."""
        return (
            cmd[0],
            cmd[1],
            cmd[2],
            cmd[3],
            act[0],
            act[1],
            act[2],
            act[3],
            tau_f,
            tau_r,
            fresh,
            conv_state,
        )


class Laser(RecordChannel):
    """The laser readings as the plant sends them."""

    topic = "/plant/laser"
    schema = "rig.PlantLaser"
    description = (
        "Laser readings as the plant sends them (the frame clamps values beyond the DBC range)"
    )
    y_f = Field("y_f", unit="m", description="LASER_F value (noise, latency, quantised)")
    psi_f = Field("psi_f", unit="rad", description="LASER_F value")
    y_r = Field("y_r", unit="m", description="LASER_R value")
    psi_r = Field("psi_r", unit="rad", description="LASER_R value")
    laser_state_f = Field("laser_state_f", "integer", description="LaserState (1 out of range)")
    laser_state_r = Field("laser_state_r", "integer", description="LaserState")
    sent_f = Field("sent_f", "boolean", description="LASER_F sent this cycle")
    sent_r = Field("sent_r", "boolean", description="LASER_R sent this cycle")

    @staticmethod
    def row(
        out: Sequence[float], state: Sequence[int], sent_f: bool, sent_r: bool
    ) -> tuple[float, float, float, float, int, int, bool, bool]:
        """Values ``out`` (y_f, psi_f, y_r, psi_r), laser states (f, r), what was sent."""
        return (out[0], out[1], out[2], out[3], state[0], state[1], sent_f, sent_r)


class Timing(RecordChannel):
    """The plant's own loop timing and lost real time."""

    topic = "/plant/timing"
    schema = "rig.PlantTiming"
    description = "The plant's own loop timing and lost real time"
    dt = Field("dt", unit="s", description="actual period of this cycle")
    lateness = Field("lateness", unit="s", description="previous cycle's start lateness")
    read = Field("read", unit="s", description="previous cycle's read time")
    update = Field("update", unit="s", description="previous cycle's update time")
    write = Field("write", unit="s", description="previous cycle's write time")
    skipped = Field("skipped", "integer", description="periods lost just before this cycle")
    overruns = Field("overruns", "integer", description="overruns so far")
    lost_periods = Field("lost_periods", "integer", description="periods lost so far")
    plant_state = Field("plant_state", "integer", description="PlantState (2 DEGRADED)")
    jacobian_refreshes = Field("jacobian_refreshes", "integer", description="so far")

    @staticmethod
    def row(
        dt: float,
        stats: LoopStats,
        skipped: int,
        overruns: int,
        lost_periods: int,
        plant_state: int,
        jacobian_refreshes: int,
    ) -> tuple[float, float, float, float, float, int, int, int, int, int]:
        """This cycle's period ``dt`` [s], the previous cycle's phases from ``stats``
        (this one is not stored yet) and the plant's counts."""
        lateness, read, update, write = stats.last_phases_ns()
        return (
            dt,
            lateness * 1e-9,
            read * 1e-9,
            update * 1e-9,
            write * 1e-9,
            skipped,
            overruns,
            lost_periods,
            plant_state,
            jacobian_refreshes,
        )


class Faults(FaultChannel):
    """Faults applied and ended, refused fault commands, and the plant's own faults
    (a second controller on the bus, a diverging model state) and their ends."""

    topic = "/plant/faults"

    @staticmethod
    def row(code: str, message: str) -> tuple[str, str]:
        return (code, message)


RECORDED: tuple[type[RecordChannel] | type[FrameChannel], ...] = (
    CanRx,
    CanTx,
    ModelState,
    Torque,
    Laser,
    Timing,
    Faults,
)
"""The channels the simulator registers, in this order (the recorder adds its own
status)."""


@dataclass(frozen=True, slots=True)
class ChannelIds:
    """The ids :func:`register` got for the channels of :data:`RECORDED`."""

    can_rx: int
    can_tx: int
    state: int
    torque: int
    laser: int
    timing: int
    faults: int


def register(recorder: Recorder, bus: str) -> ChannelIds:
    """Register the channels of :data:`RECORDED` on ``recorder``, in that order; ``bus``
    is the CAN interface named in the frame channels' metadata."""
    return ChannelIds(
        can_rx=CanRx.register(recorder, bus),
        can_tx=CanTx.register(recorder, bus),
        state=ModelState.register(recorder),
        torque=Torque.register(recorder),
        laser=Laser.register(recorder),
        timing=Timing.register(recorder),
        faults=Faults.register(recorder),
    )
