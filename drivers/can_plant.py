"""The plant simulator's side of the CAN link: the mirror image of drivers/can_rig.py.

Receives and checks TORQUE_CMD and CTRL_HEARTBEAT; sends LASER_F/R, MOTOR_xx, ROLLER and
PLANT_STATUS. The simulator calls, at its own rate:

- :meth:`PlantCanInterface.read` (or ``poll``) to take in torque commands and the
  controller heartbeat; the newest valid torques are in :attr:`tau` with their age from
  :meth:`torque_age` (for the converters' own command timeout);
- :meth:`PlantCanInterface.write` with :class:`PlantOutputs` to send every frame that is
  due by its DBC period, or the ``send_*`` methods to send one frame now.

Fault injection: :meth:`sender` gives a frame's :class:`drivers.e2e.E2ESender`, whose
``frozen`` and ``corrupt_crc`` flags freeze its counter or spoil its CRC;
:meth:`send_error_frame` puts an error frame on the bus (transports that carry them:
zenoh, virtual). Dropping a frame is not calling its ``send_*``.

One controller (docs/protocol.md, "One controller"): the heartbeat's ``ctrl_instance``
names the controller this side obeys (the owner: the first instance heard, or a new one
once the owner has been silent for :attr:`ControllerWatch.heartbeat_timeout_s`). A
second instance beside a live owner, or the TORQUE_CMD and heartbeat counters jumping
back and forth (two senders interleaving: more than
:attr:`ControllerWatch.counter_error_limit` REPEATED/SEQUENCE/SYNC results within
:attr:`ControllerWatch.counter_error_window_s`), latches
:attr:`PlantCanInterface.controller_fault`, a sentence naming it. :meth:`obeyed` says
whether the torque may be applied: no such fault, the owner's heartbeat live and
RUNNING or QUICKSTOP, and the owner seen in a state that is not active first (after it
took over and after a fault), as a drive needs its controller to pass through "ready"
before it enables. The fault clears once there has been no sign of another controller
for :attr:`ControllerWatch.clear_s` and the owner's live heartbeat says it is not
active (the operator has reset it).

Recording: :attr:`PlantCanInterface.frame_tap` (:data:`drivers.can_interface.FrameTap`)
sees every raw frame in and out, injected error frames included, as
:class:`drivers.can_rig.RigCanInterface`'s does for the daemon.

Nothing here raises, logs or blocks once active; failures are counted on :attr:`link`.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

from roller_rig.drivers.can_interface import CanInterface
from roller_rig.drivers.can_link import BusFactory
from roller_rig.drivers.can_rig import RX_FRAMES as RIG_RX_FRAMES
from roller_rig.drivers.can_rig import TX_FRAMES as RIG_TX_FRAMES
from roller_rig.drivers.can_rig import WHEELS, CtrlState
from roller_rig.drivers.codec import Codec, FrameCodec, SignalRangeError
from roller_rig.drivers.e2e import E2ESender, E2EStatus
from roller_rig.drivers.interface import LifecycleState, ReturnType
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.signals import LaserMeasurement

# the mirror image of the controller side
RX_FRAMES = RIG_TX_FRAMES
TX_FRAMES = RIG_RX_FRAMES

ACTIVE_STATES = frozenset({int(CtrlState.RUNNING), int(CtrlState.QUICKSTOP)})
"""Heartbeat states in which the controller acts: the converters apply its torque."""

_COUNTER_ERRORS = (E2EStatus.REPEATED, E2EStatus.SEQUENCE, E2EStatus.SYNC)
"""Counter results that count towards the interleave check. One sender gives a SYNC at
its start and after a timeout, a SEQUENCE per loss; two interleaved senders give one of
the three on nearly every frame (after the first error the receiver never gets the two
consecutive counters it needs to re-synchronise)."""
_CRC_VALID = (E2EStatus.REPEATED, E2EStatus.SEQUENCE, E2EStatus.SYNC)
_EPS = 1e-9
"""Time tolerance [s]: loop times are k * period in floats."""


@dataclass(frozen=True, slots=True)
class ControllerWatch:
    """How the plant side judges the controller's frames (see the module docstring).

    heartbeat_timeout_s: the controller is live while its newest valid heartbeat is at
    most this old [s] (> 0); an owner silent for longer may be replaced by another
    instance. counter_error_limit: REPEATED, SEQUENCE and SYNC results of TORQUE_CMD and
    CTRL_HEARTBEAT together (>= 1) that, within counter_error_window_s [s] (> 0), mean a
    second sender. clear_s: quiet time before a second-controller fault may clear [s]
    (> 0).
    """

    heartbeat_timeout_s: float = 0.05
    counter_error_limit: int = 10
    counter_error_window_s: float = 0.1
    clear_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("heartbeat_timeout_s", "counter_error_window_s", "clear_s"):
            v = getattr(self, name)
            if not v > 0.0:
                raise ValueError(f"ControllerWatch.{name} must be > 0 s, got {v!r}")
        if self.counter_error_limit < 1:
            raise ValueError(
                f"ControllerWatch.counter_error_limit must be >= 1, got {self.counter_error_limit}"
            )


@dataclass(frozen=True, slots=True)
class PlantOutputs:
    """Everything the rig reports, for one :meth:`PlantCanInterface.write`.

    laser: measured y_i [m], psi_i [rad] (after the simulator's noise/quantisation);
    laser_state_f/r: LaserState values. omega [rad/s], tau_act [N m], conv_state
    (ConverterState values) per wheel in WHEELS order; v_R [m/s]; roller_state;
    plant_state (PlantState), overruns (count), fault_injection_active.
    """

    laser: LaserMeasurement
    omega: tuple[float, float, float, float]
    tau_act: tuple[float, float, float, float]
    conv_state: tuple[int, int, int, int]
    v_R: float
    roller_state: int
    plant_state: int
    overruns: int
    fault_injection_active: bool
    laser_state_f: int = 0
    laser_state_r: int = 0


def _clamp(frame: FrameCodec, values: list[float]) -> None:
    """Clamp values in place to the frame's payload ranges (NaN becomes the minimum)."""
    for k, s in enumerate(frame.payload_signals):
        v = values[k]
        if not v >= s.minimum:  # also NaN
            values[k] = s.minimum
        elif v > s.maximum:
            values[k] = s.maximum


class PlantCanInterface(CanInterface[PlantOutputs]):
    """Plant side of the rig's bus. See the module docstring for the calling pattern.

    cfg, codec, bus_factory: as for :class:`drivers.can_interface.CanInterface`;
    watch: how the controller is judged (default :class:`ControllerWatch`).
    """

    def __init__(
        self,
        cfg: BusConfig,
        codec: Codec | None = None,
        bus_factory: BusFactory | None = None,
        watch: ControllerWatch | None = None,
    ) -> None:
        super().__init__(cfg, codec, RX_FRAMES, TX_FRAMES, bus_factory)
        self.watch = watch if watch is not None else ControllerWatch()
        self._hb_timeout = self.watch.heartbeat_timeout_s + _EPS
        self._cerr: collections.deque[float] = collections.deque(
            maxlen=self.watch.counter_error_limit
        )
        self._on_other = self._on_rejected
        c = self.codec
        self._torque_codec = c.frame("TORQUE_CMD")
        self._hb_codec = c.frame("CTRL_HEARTBEAT")
        self._id_torque = self._torque_codec.frame_id
        self._id_hb = self._hb_codec.frame_id
        self._i_instance = self._hb_codec.index("ctrl_instance")
        self._periods = {f.name: (f.cycle_time or 0.0) for f in self.link.tx_frames}
        self._next: dict[str, float] = dict.fromkeys(self._periods, 0.0)
        self._buf: dict[str, list[float]] = {
            f.name: [0.0] * len(f.payload_signals) for f in self.link.tx_frames
        }
        self._frames = {f.name: f for f in self.link.tx_frames}
        self._reset_data(0.0)

    def _reset_data(self, t: float) -> None:
        self.tau = [0.0, 0.0, 0.0, 0.0]
        """Newest valid torque commands per wheel [N m], WHEELS order."""
        self.torque_t: float | None = None
        """Loop time of the newest valid torque frame [s] (None: none yet)."""
        self.ctrl_state = -1
        """Controller state from its heartbeat (a :class:`drivers.can_rig.CtrlState` value;
        -1: none yet)."""
        self.ctrl_overruns = 0
        self.heartbeat_t: float | None = None
        """Loop time of the newest valid controller heartbeat [s]."""
        self.torque_frames = 0
        """Valid torque frames received since activation."""
        self.ctrl_instance = -1
        """Instance id of the controller obeyed (the owner; -1: none yet)."""
        self._owner_seen_t = -float("inf")
        self.armed = False
        """The owner has been seen in a state that is not active since it took over or
        since the last fault cleared (needed before its torque is applied)."""
        self.controller_fault = ""
        """Why the controller is not obeyed: a second controller ("" when none)."""
        self.controller_faults = 0
        """Second-controller faults latched since activation."""
        self.other_instance = -1
        """Instance id of the newest heartbeat beside the owner's (-1: none)."""
        self.counter_errors = 0
        """REPEATED, SEQUENCE and SYNC results of the controller's frames since
        activation."""
        self.takeovers = 0
        """Times a new instance became the owner (the first one included)."""
        self._evidence_t = -float("inf")
        self._by_instance = False
        self._cerr.clear()
        for name in self._next:
            self._next[name] = t

    def on_deactivate(self, t: float) -> None:
        """Nothing to make safe on the plant side."""

    # -- receive -------------------------------------------------------------------------

    def _on_frame(self, frame_id: int, data: bytearray) -> None:
        if frame_id == self._id_torque:
            _, _, fr, fl, rr, rl = self._torque_codec.decode(data)
            tau = self.tau
            tau[0] = fr
            tau[1] = fl
            tau[2] = rr
            tau[3] = rl
            self.torque_t = self._t
            self.torque_frames += 1
        elif frame_id == self._id_hb:
            _, _, state, overruns, instance = self._hb_codec.decode(data)
            if not self._instance_seen(int(instance)):
                return
            st = int(state)
            self.ctrl_state = st
            self.ctrl_overruns = int(overruns)
            self.heartbeat_t = self._t
            if st not in ACTIVE_STATES and not self.controller_fault:
                self.armed = True

    def _on_rejected(self, frame_id: int, data: bytearray, status: E2EStatus | None) -> None:
        """A controller frame that failed its E2E check: counter errors count towards
        the interleave check; a heartbeat with a valid CRC still names its instance."""
        if status in _COUNTER_ERRORS:
            self._counter_error(frame_id)
        if frame_id == self._id_hb and status in _CRC_VALID:
            self._instance_seen(int(self._hb_codec.decode(data)[self._i_instance]))

    def _instance_seen(self, instance: int) -> bool:
        """Judge a heartbeat's instance id; True if it is the owner's (now)."""
        t = self._t
        own = self.ctrl_instance
        if instance == own:
            self._owner_seen_t = t
            return True
        if own < 0 or t - self._owner_seen_t > self._hb_timeout:
            self.ctrl_instance = instance  # the owner is gone: a new controller
            self._owner_seen_t = t
            self.ctrl_state = -1
            self.heartbeat_t = None
            self.armed = False
            self.takeovers += 1
            return True
        self.other_instance = instance
        self._second(
            f"second controller on the bus: instance 0x{instance:08X} beside 0x{own:08X}", True
        )
        return False

    def _counter_error(self, frame_id: int) -> None:
        self.counter_errors += 1
        t = self._t
        q = self._cerr
        q.append(t)
        if len(q) == q.maxlen and t - q[0] <= self.watch.counter_error_window_s + _EPS:
            self._second(
                f"second controller on the bus: {len(q)} counter errors of TORQUE_CMD and "
                f"CTRL_HEARTBEAT in {(t - q[0]) * 1e3:.0f} ms (the alive counters jump back "
                f"and forth: two senders interleave; obeyed instance 0x{self.ctrl_instance:08X})"
                if self.ctrl_instance >= 0
                else f"second controller on the bus: {len(q)} counter errors of TORQUE_CMD "
                f"and CTRL_HEARTBEAT in {(t - q[0]) * 1e3:.0f} ms (two senders interleave)",
                False,
            )

    def _second(self, text: str, by_instance: bool) -> None:
        """Latch a second-controller fault (an instance id replaces a counter text)."""
        self._evidence_t = self._t
        self.armed = False
        if not self.controller_fault:
            self.controller_fault = text
            self.controller_faults += 1
            self._by_instance = by_instance
        elif by_instance and not self._by_instance:
            self.controller_fault = text
            self._by_instance = True

    def _check_clear(self, t: float) -> None:
        if (
            self.controller_fault
            and t - self._evidence_t > self.watch.clear_s
            and self.heartbeat_live(t)
            and self.ctrl_state not in ACTIVE_STATES
        ):
            self.controller_fault = ""
            self.armed = True
            self._cerr.clear()

    def read(self, t: float, dt: float) -> ReturnType:
        """Take in torque frames and heartbeats at loop time ``t`` [s]."""
        if self._lifecycle is not LifecycleState.ACTIVE:
            return ReturnType.ERROR
        ok = self._drain(t)
        self._check_clear(t)
        return ReturnType.OK if ok else ReturnType.ERROR

    poll = read

    def torque_age(self, t: float) -> float:
        """Seconds since the newest valid torque frame (inf if none yet)."""
        return float("inf") if self.torque_t is None else t - self.torque_t

    def heartbeat_age(self, t: float) -> float:
        """Seconds since the newest valid controller heartbeat (inf if none yet)."""
        return float("inf") if self.heartbeat_t is None else t - self.heartbeat_t

    def heartbeat_live(self, t: float) -> bool:
        """The owner's newest valid heartbeat is at most ``heartbeat_timeout_s`` old."""
        hb = self.heartbeat_t
        return hb is not None and t - hb <= self._hb_timeout

    def obeyed(self, t: float) -> bool:
        """The controller's torque may be applied at loop time ``t`` [s]: no
        second-controller fault, armed, its heartbeat live and RUNNING or QUICKSTOP."""
        return (
            not self.controller_fault
            and self.armed
            and self.ctrl_state in ACTIVE_STATES
            and self.heartbeat_live(t)
        )

    # -- transmit ------------------------------------------------------------------------

    def sender(self, name: str) -> E2ESender:
        """The E2E sender of frame ``name`` (for fault injection: ``frozen``,
        ``corrupt_crc``)."""
        return self.link.senders[name]

    def _send(self, name: str) -> bool:
        frame = self._frames[name]
        values = self._buf[name]
        _clamp(frame, values)
        msg = self.link.tx_messages[name]
        try:
            self.link.senders[name].encode_into(msg.data, values)
        except SignalRangeError:  # not reachable after clamping
            return False
        return self.link.send(msg)

    def send_laser(self, bridge: str, y: float, psi: float, state: int = 0) -> bool:
        """Send LASER_F (bridge "f") or LASER_R ("r"): y [m], psi [rad]."""
        name = "LASER_F" if bridge == "f" else "LASER_R"
        b = self._buf[name]
        b[0] = float(state)
        b[1] = y
        b[2] = psi
        return self._send(name)

    def send_motor(self, wheel: int, omega: float, tau_act: float, conv_state: int) -> bool:
        """Send MOTOR_xx for wheel index ``wheel`` (WHEELS order): omega [rad/s], tau [N m]."""
        name = f"MOTOR_{WHEELS[wheel].upper()}"
        b = self._buf[name]
        b[0] = float(conv_state)
        b[1] = omega
        b[2] = tau_act
        return self._send(name)

    def send_roller(self, v_R: float, state: int) -> bool:
        """Send ROLLER: roller speed v_R [m/s] and its state."""
        b = self._buf["ROLLER"]
        b[0] = float(state)
        b[1] = v_R
        return self._send("ROLLER")

    def send_status(self, plant_state: int, overruns: int, fault_injection_active: bool) -> bool:
        """Send PLANT_STATUS (overruns saturate at 65535)."""
        b = self._buf["PLANT_STATUS"]
        b[0] = float(plant_state)
        b[1] = float(min(max(overruns, 0), 65535))
        b[2] = 1.0 if fault_injection_active else 0.0
        return self._send("PLANT_STATUS")

    def send_error_frame(self, bus_off: bool = False) -> bool:
        """Inject an error frame (optionally flagged bus-off)."""
        return self.link.send_error_frame(bus_off)

    def due(self, name: str, t: float, dt: float = 0.0) -> bool:
        """True (and the schedule advanced) if frame ``name`` is due at ``t`` [s].

        ``dt`` is the caller's step [s]: a frame due within half a step counts as due now,
        so float rounding and loop jitter do not push it a whole step late.
        """
        nxt = self._next[name]
        period = self._periods[name]
        if t < nxt - 0.5 * dt:
            return False
        # keep the phase; after a long stall restart from t instead of bursting
        self._next[name] = nxt + period if t - nxt < period else t + period
        return True

    def write(self, t: float, dt: float, command: PlantOutputs) -> ReturnType:
        """Send every frame of ``command`` that is due at loop time ``t`` [s]."""
        if self._lifecycle is not LifecycleState.ACTIVE:
            return ReturnType.ERROR
        ok = True
        out = command
        if self.due("LASER_F", t, dt):
            ok &= self.send_laser("f", out.laser.y_f, out.laser.psi_f, out.laser_state_f)
        if self.due("LASER_R", t, dt):
            ok &= self.send_laser("r", out.laser.y_r, out.laser.psi_r, out.laser_state_r)
        for k, w in enumerate(WHEELS):
            if self.due(f"MOTOR_{w.upper()}", t, dt):
                ok &= self.send_motor(k, out.omega[k], out.tau_act[k], out.conv_state[k])
        if self.due("ROLLER", t, dt):
            ok &= self.send_roller(out.v_R, out.roller_state)
        if self.due("PLANT_STATUS", t, dt):
            ok &= self.send_status(out.plant_state, out.overruns, out.fault_injection_active)
        return ReturnType.OK if ok else ReturnType.ERROR
