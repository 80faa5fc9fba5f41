"""The daemon's control cycle (docs/daemon.md): what the loop thread runs every period.

:class:`DaemonCycle` is the :class:`rig.runtime.loop.Cycle` of the daemon
(rig/daemon/daemon.py builds it and the loop that runs it on its own thread):

* ``read(t, dt)``: the drivers take the newest frames in (every raw frame in is pushed
  to the recorder through the driver's frame tap);
* ``update(t, dt)``: the operator's newest command and reference are taken from their
  lock-free handoffs (the estop slot first, then the quickstop slot, then the command
  queue: :class:`StopSlot`, :class:`LoopCommand`), the watchdog inputs are read from
  the drivers, the safety machine steps, the controller steps (enabled and torque
  limit from the safety output), and the cycle's records are pushed to the recorder
  as tuples built by the channel catalogue's row builders (rig/daemon/channels.py;
  ``Recorder.push`` never blocks);
* ``write(t, dt)``: the torque command (zero unless the safety state lets the controller
  act) and the heartbeat go out.

The hot path does no I/O besides the bus, no logging, no zenoh, no JSON and builds only
small tuples and frozen records. Other threads reach the loop only through the owner's
handoffs (:class:`LoopCommand` in a ``collections.deque``, the reference as a
single-slot latest value) and read its newest outputs from the cycle's attributes, each
an immutable object replaced once per cycle.
"""

from __future__ import annotations

import collections
import itertools
import time
from collections.abc import Callable
from typing import Protocol

import can

from roller_rig.control.cascade import RESET_STATE, CascadeOutput, CascadeState, step
from roller_rig.drivers.can_rig import RigCanInterface, RigHealth
from roller_rig.rig.daemon.channels import (
    BusHealth,
    Cascade,
    ChannelIds,
    Cycle,
    Faults,
    Laser,
    Reference,
    Safety,
    Timing,
    Torque,
    Transitions,
)
from roller_rig.rig.daemon.config import RigConfig
from roller_rig.rig.daemon.health import ForeignFrames, converter_fault, heartbeat_state
from roller_rig.rig.daemon.safety import (
    RecentCount,
    Request,
    RequestResult,
    SafetyInputs,
    SafetyMachine,
    SafetyOutput,
    State,
    Transition,
)
from roller_rig.rig.recording.recorder import Recorder
from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.runtime.stats import LoopStats
from roller_rig.rig.signals import ZERO_TORQUE, LaserMeasurement, LateralReference, TorqueCommand

_NAN = float("nan")
NO_MEASUREMENT = LaserMeasurement(_NAN, _NAN, _NAN, _NAN)
"""What the controller and the watchdogs see before both lasers have sent a valid frame
(NaN: out of range for the safety machine, zero torque from the controller)."""


class LoopCommand:
    """A discrete operator command on its way to the loop, and the loop's answer.

    The operator thread creates it and appends it to the owner's ``commands``; the loop
    pops one per cycle, steps the safety machine with ``request`` and sets ``state`` and
    then ``result`` (plain attribute stores, atomic in CPython). ``cancelled`` (set by
    the operator thread after its timeout) makes the loop skip a command it has not
    taken yet. ``epoch`` is the loop's stop count when the command was sent
    (:attr:`DaemonCycle.stop_epoch`): a command sent before a stop the loop has since
    decided is withdrawn, not carried out (an ``enable`` queued behind an estop never
    runs after it).
    """

    __slots__ = ("cancelled", "epoch", "request", "result", "state")

    def __init__(self, request: Request, epoch: int = 0) -> None:
        self.request = request
        self.epoch = epoch
        self.result: RequestResult | None = None
        self.state: State | None = None
        self.cancelled = False


class StopSlot:
    """A one-slot channel to the loop for a stop request (estop, quickstop) that
    bypasses the command queue and takes no lock.

    Any thread calls :meth:`ask` (two plain attribute operations); the loop compares
    ``requested`` with the value it saw last at the start of every cycle, before the
    command queue, and when they differ steps the safety machine with ``request``, then
    stores ``result`` and ``state`` and advances ``taken``. The asker waits until
    ``taken`` exceeds the value :meth:`ask` returned: that decision was made in a cycle
    that started after the asker read ``taken``, so ``state`` is the state after a stop
    decided after the request was made. A request is never lost: every :meth:`ask`
    stores a new value, which the loop sees in its next cycle.
    """

    __slots__ = ("_counter", "request", "requested", "result", "seen", "state", "taken")

    def __init__(self, request: Request) -> None:
        self.request = request
        self._counter = itertools.count(1)
        self.requested = 0
        """The newest request number (written by askers, read by the loop)."""
        self.seen = 0
        """The request number the loop took last (loop only)."""
        self.taken = 0
        """Stop decisions made by the loop (loop only; askers wait for it to advance)."""
        self.result: RequestResult | None = None
        self.state: State | None = None

    def ask(self) -> int:
        """Request the stop (any thread, never blocks); returns the decision count to
        wait past: the request is decided once ``taken`` is greater."""
        before = self.taken
        self.requested = next(self._counter)  # next() on a count is atomic in CPython
        return before


class CycleOwner(Protocol):
    """What :class:`DaemonCycle` uses of the process that owns it (rig/daemon/daemon.py
    Daemon): its parts, the recording's channel ids and the handoffs."""

    config: RigConfig
    iface: RigCanInterface
    safety: SafetyMachine
    stats: LoopStats
    recorder: Recorder
    loop: Loop
    ch: ChannelIds
    commands: collections.deque[LoopCommand]
    """Discrete commands for the loop, appended by other threads."""
    stops: tuple[StopSlot, ...]
    """The stop slots (estop first), read every cycle before ``commands``."""
    reference_target: tuple[float, float]
    """The operator's reference (y_ref_f, y_ref_r) [m], a single-slot latest value."""
    transitions: collections.deque[tuple[int, Transition]]
    """(t_ns, transition) appended by the loop."""


class DaemonCycle:
    """The daemon's :class:`rig.runtime.loop.Cycle` (read, update, write); see the module
    doc.

    Built by its :class:`CycleOwner`; its public attributes are the loop's newest outputs, each
    replaced (never mutated) once per cycle so other threads may read them:
    ``safety_out`` (:class:`SafetyOutput`), ``ctrl_out`` (:class:`CascadeOutput`),
    ``measurement`` (:class:`LaserMeasurement`), ``reference``
    (:class:`LateralReference`, after the slew limit), ``command`` (the torque sent),
    ``health`` (the newest :class:`RigHealth` snapshot), ``cycles``.
    """

    def __init__(self, daemon: CycleOwner, sim: Callable[[float, float], None] | None) -> None:
        cfg = daemon.config
        self.d = daemon
        self.iface = daemon.iface
        self.safety = daemon.safety
        self.params = cfg.controller
        self.stats = daemon.stats
        self.rec = daemon.recorder
        self.ch = daemon.ch
        self.sim = sim
        period = cfg.loop.period_s
        self.period_ns = cfg.loop.period_ns
        self.inv_period = 1.0 / period
        self.ref_step = cfg.operator.y_ref_rate_m_s * period
        """Largest change of y_ref per cycle [m] (slew limit x period)."""
        self.health_every = cfg.daemon.health_decimation
        self.timing_every = cfg.daemon.timing_decimation
        self.recent = RecentCount(cfg.safety.e2e_window_cycles)
        self.foreign = ForeignFrames(cfg.safety.e2e_window_cycles)
        """Another controller's frames in the window (the second-controller watchdog)."""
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
        self.stop_epoch = 0
        """Stop decisions made so far (estop and quickstop slots); a queued command sent
        at an older epoch is withdrawn (:class:`LoopCommand`)."""
        self._withdrawn = {
            r: RequestResult(r, False, "withdrawn: a stop was decided after it was sent")
            for r in Request
        }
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

    # The frame tap (drivers/can_interface.py FrameTap): called inside iface.read/write.
    def on_frame(self, msg: can.Message, sent: bool) -> None:
        """Record a raw frame (loop thread, inside read/write)."""
        arb = msg.arbitration_id
        if sent:
            if arb == self._torque_id:
                self.torque_tx_ns = time.perf_counter_ns()
            ch = self.ch.can_tx
        else:
            if arb == self._laser_ids[0] or arb == self._laser_ids[1]:
                self.laser_rx_ns = time.perf_counter_ns()
            ch = self.ch.can_rx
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
        # 1. The operator's newest command (one per cycle): a stop slot first (estop
        # before quickstop), else the queue; then the reference.
        cmd: LoopCommand | None = None
        request: Request | None = None
        stop: StopSlot | None = None
        for slot in d.stops:
            asked = slot.requested
            if asked != slot.seen:
                slot.seen = asked
                stop = slot
                request = slot.request
                break
        if stop is None:
            commands = d.commands
            epoch = self.stop_epoch
            while commands:
                head = commands.popleft()
                if head.cancelled:
                    continue
                if head.epoch != epoch:
                    prev_out = self.safety_out
                    head.state = prev_out.state if prev_out is not None else State.DISABLED
                    head.result = self._withdrawn[head.request]
                    continue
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
            converter_fault(iface.conv_state),
            stats.window_overruns,
            self.frozen_f,
            self.frozen_r,
            self.foreign.update(iface.foreign_frames),
            iface.foreign_instance,
            iface.instance,
        )

        # 3. Safety, then the controller (enabled and limit from the safety output).
        out = self.safety.step(inputs, request)
        if cmd is not None:
            cmd.state = out.state
            cmd.result = out.request_result
        elif stop is not None:
            stop.result = out.request_result
            stop.state = out.state
            stop.taken += 1
            self.stop_epoch += 1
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

        # 4. Records (the catalogue's row builders: tuples only; push never blocks,
        # never raises).
        rec = self.rec
        if not rec.recording:
            return
        t_ns = self.t_ns
        push = rec.push
        ch = self.ch
        if tr is not None:
            push(ch.transitions, t_ns, Transitions.row(tr))
            if tr.to_state is State.FAULT:
                push(ch.faults, t_ns, Faults.row(tr))
        push(ch.laser, t_ns, Laser.row(m, inputs, laser is not None))
        push(ch.reference, t_ns, Reference.row(ref, target))
        push(ch.cascade, t_ns, Cascade.row(ctl))
        push(ch.torque, t_ns, Torque.row(self.command, out))
        push(ch.cycle, t_ns, Cycle.row(m, ref, self.command, out, ctl, t_ns))
        push(ch.safety, t_ns, Safety.row(out, inputs))
        if k % self.timing_every == 0:
            push(ch.timing, t_ns, Timing.row(dt, stats, self.latency_ns))
        if k % self.health_every == 0:
            h = self.health
            if h is not None:
                push(ch.bus_health, t_ns, BusHealth.row(h))

    def write(self, t: float, dt: float) -> None:
        """Torque command (zero unless the controller is active) and heartbeat out."""
        iface = self.iface
        out = self.safety_out
        state = out.state if out is not None else State.DISABLED
        iface.set_heartbeat(heartbeat_state(state), self.stats.overruns_total)
        iface.write(t, dt, self.command)
        rx = self.laser_rx_ns
        self.latency_ns = self.torque_tx_ns - rx if rx else -1
