"""The controller's hardware interface to the rig over CAN (any python-can transport).

Consumes LASER_F, LASER_R, MOTOR_FR/FL/RR/RL, ROLLER and PLANT_STATUS (receive filters
for exactly these ids); sends TORQUE_CMD every cycle and CTRL_HEARTBEAT every 10 ms (its
DBC cycle time). Frames pass their end-to-end check (:mod:`drivers.e2e`) before they are
used. ``read``/``write`` never raise, log or block; problems are counted and show in
:meth:`RigCanInterface.health`, which the safety logic reads.

Torques: the right wheel of bridge i gets +tau_i, the left wheel -tau_i (paper, sec. 2).
Commands beyond the DBC range (+-20 N m) are clamped and counted; a NaN command sends
zero torque and ``write`` returns ERROR.

One controller: the heartbeat carries :attr:`RigCanInterface.instance`, a random id
drawn when the interface is built (one per process). The interface also receives its
own two ids, TORQUE_CMD and CTRL_HEARTBEAT: a bus never hands a sender its own frames,
so each one that arrives is another controller's. They are counted
(:attr:`RigCanInterface.foreign_frames`), a heartbeat's instance id is kept when its CRC
is valid (:attr:`RigCanInterface.foreign_instance`), and nothing else is done with
them: the safety logic decides (rig/daemon/health.py, docs/safety.md).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from enum import IntEnum

from roller_rig.drivers.can_interface import CanInterface
from roller_rig.drivers.can_link import BusFactory
from roller_rig.drivers.codec import Codec, SignalRangeError
from roller_rig.drivers.e2e import E2ECounts, E2EStatus, profile2_crc
from roller_rig.drivers.interface import LifecycleState, ReturnType
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.signals import LaserMeasurement, TorqueCommand

WHEELS = ("fr", "fl", "rr", "rl")
"""Wheel index order everywhere: front right, front left, rear right, rear left."""

RX_FRAMES = (
    "LASER_F",
    "LASER_R",
    "MOTOR_FR",
    "MOTOR_FL",
    "MOTOR_RR",
    "MOTOR_RL",
    "ROLLER",
    "PLANT_STATUS",
)
TX_FRAMES = ("TORQUE_CMD", "CTRL_HEARTBEAT")

INSTANCE_MAX = 0xFFFFFFFF
"""Largest controller instance id (CTRL_HEARTBEAT.ctrl_instance, 32 bits; 0 unused)."""


def new_instance() -> int:
    """A random controller instance id, 1..:data:`INSTANCE_MAX`."""
    return 1 + secrets.randbelow(INSTANCE_MAX)


class CtrlState(IntEnum):
    """Controller state, as the DBC value table of CTRL_HEARTBEAT.ctrl_state (the
    daemon sends its safety state here)."""

    DISABLED = 0
    READY = 1
    RUNNING = 2
    QUICKSTOP = 3
    FAULT = 4
    ESTOP = 5


class ConverterState(IntEnum):
    """Converter state, as the DBC value table of MOTOR_xx.conv_state_xx."""

    DISABLED = 0
    READY = 1
    ENABLED = 2
    CMD_TIMEOUT = 3
    FAULT = 4


class LaserState(IntEnum):
    """Laser sensor state, as the DBC value table of LASER_x.laser_state_x."""

    OK = 0
    OUT_OF_RANGE = 1
    FAULT = 2


class RollerState(IntEnum):
    """Roller drive state (ROLLER.roller_state)."""

    STOPPED = 0
    RAMPING = 1
    AT_SPEED = 2
    FAULT = 3


class PlantState(IntEnum):
    """Rig / plant-simulator state (PLANT_STATUS.plant_state)."""

    STOPPED = 0
    RUNNING = 1
    DEGRADED = 2
    FAULT = 3


@dataclass(frozen=True, slots=True)
class MotorStatus:
    """Newest valid motor status per wheel, in :data:`WHEELS` order.

    omega: wheel angular speeds [rad/s] (negative for positive v_R); tau_act: actual
    motor torques [N m]; conv_state: :class:`ConverterState` values; v_R: roller speed
    [m/s]; roller_state: :class:`RollerState` value.
    """

    omega: tuple[float, float, float, float]
    tau_act: tuple[float, float, float, float]
    conv_state: tuple[int, int, int, int]
    v_R: float
    roller_state: int


@dataclass(frozen=True, slots=True)
class RigHealth:
    """What the safety logic needs to judge the link to the rig, at loop time ``t`` [s].

    laser_cycles_f / laser_cycles_r: read() cycles since the last valid laser frame of
    the front / rear bridge (0 = one arrived this cycle; counts from activation).
    laser_stale: a laser frame exceeded its E2E timeout. motor_stale / roller_stale:
    the same for the motor-status and roller frames.
    e2e: per consumed frame (name, counts); e2e_errors: the sum of their errors.
    bus_off: the controller saw CAN_ERR_BUSOFF (until CAN_ERR_RESTARTED);
    error_frames: error frames received; tx_drops: frames lost to a full transmit queue
    (ENOBUFS); tx_errors / rx_errors: other failures; cmd_clamped / cmd_invalid: torque
    commands clamped to the DBC range / replaced by zero because they were NaN.
    plant_heartbeat_age: time since the last valid PLANT_STATUS [s] (since activation if
    none); converter_heartbeat_age: the same for the oldest of the four converters'
    MOTOR_xx frames [s]; plant_state / plant_overruns / fault_injection_active: the
    PLANT_STATUS content (-1 / 0 / False before the first one). converter_state: per
    wheel (-1 before the first frame).
    instance: this controller's instance id; foreign_frames: TORQUE_CMD and
    CTRL_HEARTBEAT frames received since activation, i.e. sent by another controller;
    foreign_instance: the instance id of the newest of them that was a heartbeat with a
    valid CRC (-1: none).
    """

    t: float
    laser_cycles_f: int
    laser_cycles_r: int
    laser_stale: bool
    motor_stale: bool
    roller_stale: bool
    e2e: tuple[tuple[str, E2ECounts], ...]
    e2e_errors: int
    bus_off: bool
    error_frames: int
    tx_drops: int
    tx_errors: int
    rx_errors: int
    cmd_clamped: int
    cmd_invalid: int
    plant_heartbeat_age: float
    converter_heartbeat_age: float
    plant_state: int
    plant_overruns: int
    fault_injection_active: bool
    converter_state: tuple[int, int, int, int]
    instance: int = 0
    foreign_frames: int = 0
    foreign_instance: int = -1


_LASER_OK = float(LaserState.OK)


class RigCanInterface(CanInterface[TorqueCommand]):
    """Controller side: ``read`` takes in laser, motor, roller and plant frames; ``write``
    sends the torque command (and the heartbeat when due).

    cfg: the ``[bus]`` configuration; codec: the compiled DBC (default: from
    ``cfg.dbc_path``); bus_factory: builds the bus from the receive filters instead of
    :func:`drivers.registry.open_bus` (tests). :attr:`frame_tap` (see
    :class:`drivers.can_interface.CanInterface`) sees every raw frame in and out.
    instance: the heartbeat's controller instance id, 1..:data:`INSTANCE_MAX` (default:
    :func:`new_instance`).
    """

    def __init__(
        self,
        cfg: BusConfig,
        codec: Codec | None = None,
        bus_factory: BusFactory | None = None,
        instance: int | None = None,
    ) -> None:
        super().__init__(cfg, codec, RX_FRAMES, TX_FRAMES, bus_factory, watch=TX_FRAMES)
        if instance is not None and not 1 <= instance <= INSTANCE_MAX:
            raise ValueError(f"controller instance must be in 1..{INSTANCE_MAX}, got {instance}")
        self.instance = instance if instance is not None else new_instance()
        """This controller's instance id (sent in every heartbeat)."""
        self._on_other = self._on_foreign
        c = self.codec
        self._id_laser_f = c.frame("LASER_F").frame_id
        self._id_laser_r = c.frame("LASER_R").frame_id
        self._id_motor = {c.frame(f"MOTOR_{w.upper()}").frame_id: k for k, w in enumerate(WHEELS)}
        self._id_roller = c.frame("ROLLER").frame_id
        self._id_plant = c.frame("PLANT_STATUS").frame_id
        self._laser_codec_f = c.frame("LASER_F")
        self._laser_codec_r = c.frame("LASER_R")
        self._motor_codecs = {fid: c.frame(fid) for fid in self._id_motor}
        self._roller_codec = c.frame("ROLLER")
        self._plant_codec = c.frame("PLANT_STATUS")
        torque = c.frame("TORQUE_CMD")
        sig = torque.signals[torque.index("tau_fr")]
        self.tau_max = min(sig.maximum, -sig.minimum)
        """Largest torque magnitude the protocol carries [N m]."""
        self._tx_torque = self.link.senders["TORQUE_CMD"]
        self._tx_hb = self.link.senders["CTRL_HEARTBEAT"]
        self._msg_torque = self.link.tx_messages["TORQUE_CMD"]
        self._msg_hb = self.link.tx_messages["CTRL_HEARTBEAT"]
        hb_period = c.frame("CTRL_HEARTBEAT").cycle_time
        self.heartbeat_period = hb_period if hb_period is not None else 0.01
        """CTRL_HEARTBEAT period [s] (DBC GenMsgCycleTime)."""
        self._motor_receivers = tuple(self.link.receivers[fid] for fid in self._id_motor)
        self._tau_values = [0.0, 0.0, 0.0, 0.0]
        self._hb_values = [0.0, 0.0, float(self.instance)]
        self._hb_codec = c.frame("CTRL_HEARTBEAT")
        self._id_hb = self._hb_codec.frame_id
        self._hb_ids = self._hb_codec.data_ids or ()
        self._i_instance = self._hb_codec.index("ctrl_instance")
        self.ctrl_state = CtrlState.DISABLED
        """The controller state sent in the heartbeat; set by the safety logic."""
        self.ctrl_overruns = 0
        """Loop overruns sent in the heartbeat (saturates at 65535); set by the loop."""
        self._reset_data(0.0)

    def _reset_data(self, t: float) -> None:
        self.laser: LaserMeasurement | None = None
        """Newest valid laser measurement of both bridges (None until both arrived)."""
        self._y_f = self._psi_f = self._y_r = self._psi_r = 0.0
        self._have_f = self._have_r = False
        self.laser_cycles_f = 0
        self.laser_cycles_r = 0
        self.omega = [0.0, 0.0, 0.0, 0.0]
        """Newest valid wheel speeds [rad/s], WHEELS order."""
        self.tau_act = [0.0, 0.0, 0.0, 0.0]
        """Newest valid actual torques [N m], WHEELS order."""
        self.conv_state = [-1, -1, -1, -1]
        self.v_R = 0.0
        """Newest valid roller speed [m/s]."""
        self.roller_state = -1
        self.plant_state = -1
        self.plant_overruns = 0
        self.fault_injection_active = False
        self.plant_t = t
        """Loop time of the last valid PLANT_STATUS [s]."""
        self.cmd_clamped = 0
        self.cmd_invalid = 0
        self.foreign_frames = 0
        """TORQUE_CMD and CTRL_HEARTBEAT frames received: another controller's."""
        self.foreign_instance = -1
        """Instance id of the newest foreign heartbeat with a valid CRC (-1: none)."""
        self._next_hb = t
        self._new_laser = False

    # -- lifecycle -----------------------------------------------------------------------

    def on_deactivate(self, t: float) -> None:
        """Send zero torque and a DISABLED heartbeat."""
        self.ctrl_state = CtrlState.DISABLED
        self._send_torque(0.0, 0.0)
        self._send_heartbeat()

    # -- cyclic --------------------------------------------------------------------------

    def _on_frame(self, frame_id: int, data: bytearray) -> None:
        if frame_id == self._id_laser_f:
            _, _, state, y, psi = self._laser_codec_f.decode(data)
            if state == _LASER_OK:
                self._y_f, self._psi_f = y, psi
                self._have_f = True
                self.laser_cycles_f = 0
                self._new_laser = True
        elif frame_id == self._id_laser_r:
            _, _, state, y, psi = self._laser_codec_r.decode(data)
            if state == _LASER_OK:
                self._y_r, self._psi_r = y, psi
                self._have_r = True
                self.laser_cycles_r = 0
                self._new_laser = True
        elif frame_id in self._id_motor:
            k = self._id_motor[frame_id]
            _, _, state, omega, tau = self._motor_codecs[frame_id].decode(data)
            self.conv_state[k] = int(state)
            self.omega[k] = omega
            self.tau_act[k] = tau
        elif frame_id == self._id_roller:
            _, _, state, v = self._roller_codec.decode(data)
            self.roller_state = int(state)
            self.v_R = v
        elif frame_id == self._id_plant:
            _, _, state, overruns, fault = self._plant_codec.decode(data)
            self.plant_state = int(state)
            self.plant_overruns = int(overruns)
            self.fault_injection_active = fault != 0.0
            self.plant_t = self._t

    def _on_foreign(self, frame_id: int, data: bytearray, status: E2EStatus | None) -> None:
        if status is not None:  # one of the rig's frames that failed its check: counted
            return
        self.foreign_frames += 1
        if (
            frame_id == self._id_hb
            and len(data) == self._hb_codec.length
            and profile2_crc(data, self._hb_ids) == data[0]
        ):
            self.foreign_instance = int(self._hb_codec.decode(data)[self._i_instance])

    def read(self, t: float, dt: float) -> ReturnType:
        """Drain the bus at loop time ``t`` [s]; update :attr:`laser` and the status.

        Returns ERROR if not active, if receiving failed, or while the bus is off.
        """
        if self._lifecycle is not LifecycleState.ACTIVE:
            return ReturnType.ERROR
        self.laser_cycles_f += 1
        self.laser_cycles_r += 1
        self._new_laser = False
        ok = self._drain(t)
        if self._new_laser and self._have_f and self._have_r:
            self.laser = LaserMeasurement(self._y_f, self._psi_f, self._y_r, self._psi_r)
        if not ok or self.link.bus_off:
            return ReturnType.ERROR
        return ReturnType.OK

    def set_heartbeat(self, state: CtrlState, overruns: int) -> None:
        """Set what the next heartbeats carry (safety state, loop overruns)."""
        self.ctrl_state = state
        self.ctrl_overruns = overruns

    def _send_torque(self, tau_f: float, tau_r: float) -> bool:
        v = self._tau_values
        v[0] = tau_f
        v[1] = -tau_f
        v[2] = tau_r
        v[3] = -tau_r
        msg = self._msg_torque
        try:
            self._tx_torque.encode_into(msg.data, v)
        except SignalRangeError:  # unreachable after clamping; never raise in the loop
            self.cmd_invalid += 1
            return False
        return self.link.send(msg)

    def _send_heartbeat(self) -> bool:
        v = self._hb_values
        v[0] = float(int(self.ctrl_state))
        v[1] = float(min(max(int(self.ctrl_overruns), 0), 65535))
        msg = self._msg_hb
        try:
            self._tx_hb.encode_into(msg.data, v)
        except SignalRangeError:
            return False
        return self.link.send(msg)

    def write(self, t: float, dt: float, command: TorqueCommand) -> ReturnType:
        """Send ``command`` (tau_f, tau_r [N m]) as TORQUE_CMD; the heartbeat when due.

        Returns ERROR if not active, if the command was NaN (zero sent instead) or if a
        frame could not be sent (counted in the health).
        """
        if self._lifecycle is not LifecycleState.ACTIVE:
            return ReturnType.ERROR
        status = ReturnType.OK
        tf = command.tau_f
        tr = command.tau_r
        if tf != tf or tr != tr:  # NaN
            tf = tr = 0.0
            self.cmd_invalid += 1
            status = ReturnType.ERROR
        lim = self.tau_max
        if tf > lim or tf < -lim or tr > lim or tr < -lim:
            self.cmd_clamped += 1
            tf = lim if tf > lim else (-lim if tf < -lim else tf)
            tr = lim if tr > lim else (-lim if tr < -lim else tr)
        link = self.link
        link.begin_batch()
        if not self._send_torque(tf, tr):
            status = ReturnType.ERROR
        if t >= self._next_hb - 0.5 * dt:  # due within half a step counts as due now
            nxt = self._next_hb + self.heartbeat_period
            self._next_hb = nxt if nxt > t else t + self.heartbeat_period
            if not self._send_heartbeat():
                status = ReturnType.ERROR
        if not link.end_batch():
            status = ReturnType.ERROR
        return status

    # -- monitoring ----------------------------------------------------------------------

    def motor_status(self) -> MotorStatus:
        """The newest valid motor and roller status (a snapshot)."""
        o, ta, cs = self.omega, self.tau_act, self.conv_state
        return MotorStatus(
            omega=(o[0], o[1], o[2], o[3]),
            tau_act=(ta[0], ta[1], ta[2], ta[3]),
            conv_state=(cs[0], cs[1], cs[2], cs[3]),
            v_R=self.v_R,
            roller_state=self.roller_state,
        )

    def health(self, t: float) -> RigHealth:
        """The link's health at loop time ``t`` [s] (runs the timeout checks)."""
        link = self.link
        rx = link.receivers
        stale = {r.frame.name: r.stale(t) for r in rx.values()}
        counts = tuple((r.frame.name, r.counts()) for r in rx.values())
        cs = self.conv_state
        return RigHealth(
            t=t,
            laser_cycles_f=self.laser_cycles_f,
            laser_cycles_r=self.laser_cycles_r,
            laser_stale=stale["LASER_F"] or stale["LASER_R"],
            motor_stale=any(stale[f"MOTOR_{w.upper()}"] for w in WHEELS),
            roller_stale=stale["ROLLER"],
            e2e=counts,
            e2e_errors=sum(c.errors for _, c in counts),
            bus_off=link.bus_off,
            error_frames=link.error_frames,
            tx_drops=link.tx_drops,
            tx_errors=link.tx_errors,
            rx_errors=link.rx_errors,
            cmd_clamped=self.cmd_clamped,
            cmd_invalid=self.cmd_invalid,
            plant_heartbeat_age=t - self.plant_t,
            converter_heartbeat_age=t - min(r.last_ok_t for r in self._motor_receivers),
            plant_state=self.plant_state,
            plant_overruns=self.plant_overruns,
            fault_injection_active=self.fault_injection_active,
            converter_state=(cs[0], cs[1], cs[2], cs[3]),
            instance=self.instance,
            foreign_frames=self.foreign_frames,
            foreign_instance=self.foreign_instance,
        )
