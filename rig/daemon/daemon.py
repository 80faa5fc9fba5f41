"""The rig daemon: the process that owns the loop, the drivers, the recorder and the
operator's handoffs (docs/daemon.md).

One :class:`Daemon` owns the drivers (:class:`drivers.can_rig.RigCanInterface`), the
safety state machine, the controller's cycle (:class:`rig.daemon.cycle.DaemonCycle`),
the MCAP recorder with the channels of the catalogue (rig/daemon/channels.py) and the
fixed-rate loop (:class:`rig.runtime.loop.Loop`) that runs the cycle on its own thread.

Everything else runs beside the loop: the operator interface (rig/daemon/operator.py)
hands an estop or a quickstop in through :meth:`Daemon.request_stop` (a stop slot the
loop reads first every cycle, no lock, no queue), other commands through
:meth:`Daemon.submit` (a ``collections.deque``: ``append``/``popleft`` are atomic in
CPython) and the reference through :meth:`Daemon.set_reference` (a single-slot latest
value), and reads the loop's newest outputs from the cycle's plain
attributes, each an immutable object replaced once per cycle. State transitions come
back as data in :attr:`Daemon.transitions` for the telemetry thread to publish; the
loop never logs them.

Its configuration is :class:`rig.daemon.config.RigConfig`
(:func:`rig.daemon.config.load_rig_config`).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from roller_rig.drivers.can_link import BusFactory
from roller_rig.drivers.can_rig import RigCanInterface
from roller_rig.drivers.codec import Codec
from roller_rig.rig.daemon import channels
from roller_rig.rig.daemon.channels import LoopSummary, Operator
from roller_rig.rig.daemon.config import RigConfig
from roller_rig.rig.daemon.cycle import DaemonCycle, LoopCommand, StopSlot
from roller_rig.rig.daemon.safety import Request, SafetyMachine, State, Transition
from roller_rig.rig.errors import InitializationError, OperationError, RigError
from roller_rig.rig.recording.recorder import Recorder, RecorderStatus, shipper_rt
from roller_rig.rig.runtime.loop import Loop, LoopResult
from roller_rig.rig.runtime.rt import RtResult
from roller_rig.rig.runtime.stats import LoopStats, LoopStatsSummary, check_warnings


class Daemon:
    """The rig daemon: drivers, safety, controller, recorder and loop, wired once.

    config: the resolved configuration (:func:`rig.daemon.config.load_rig_config`).
    bus_factory: builds the CAN bus instead of the configured transport (tests).
    sim: an in-process simulated rig, called as ``sim(t, dt)`` at the start of every
        cycle's read (tests and benchmarks; None on a real rig).
    apply_rt: apply the loop's real-time options (off in tests).
    instance: an identifier given by whoever started this process (``rig run
        --instance``); the status reports it with the process id, so a supervisor can
        tell that the daemon answering is the one it started ("" = none given).

    :meth:`start` brings it up, :meth:`stop` brings it down with zero torque; both are
    called from the main thread. Others talk to the running loop only through
    :meth:`request_stop`, :meth:`submit`, :meth:`set_reference` and the read-only views.
    """

    def __init__(
        self,
        config: RigConfig,
        *,
        bus_factory: BusFactory | None = None,
        sim: Callable[[float, float], None] | None = None,
        apply_rt: bool = True,
        instance: str = "",
    ) -> None:
        self.config = config
        self.instance = instance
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
        self.ch = channels.register(self.recorder, config.bus.channel)
        """The recording's channel ids (the catalogue's channels)."""
        self.commands: collections.deque[LoopCommand] = collections.deque()
        """Discrete commands for the loop (append here via :meth:`submit`)."""
        self.estop = StopSlot(Request.ESTOP)
        """The estop's own slot: the loop reads it first every cycle (:meth:`request_stop`)."""
        self.quickstop = StopSlot(Request.QUICKSTOP)
        """The quickstop's own slot, read after the estop's and before the queue."""
        self.stops: tuple[StopSlot, ...] = (self.estop, self.quickstop)
        """The stop slots in the loop's order of priority."""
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
        self.stop_phases: dict[str, float] = {}
        """How long each step of the shutdown took [s]: "loop" (the loop thread's
        return), "bus" (zero torque, DISABLED heartbeat, bus closed), "recording" (the
        queue written and the file finished); filled by :meth:`stop_control` and
        :meth:`stop` (``rig run`` adds "operator", the operator interface's close)."""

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

    def stop_control(self, timeout_s: float = 5.0) -> None:
        """Stop the loop, send zero torque and a DISABLED heartbeat and close the bus:
        the part of :meth:`stop` the rig's safety needs, without finishing the
        recording. Safe to call more than once and after a failed start.

        timeout_s: longest wait for the loop thread to return [s] (it notices the
        request within one period; a loop that does not is reported in :attr:`events`).
        """
        t0 = time.monotonic()
        self.loop.request_stop()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                self.events.append(f"control loop did not stop within {timeout_s} s")
        t1 = time.monotonic()
        self.stop_phases.setdefault("loop", t1 - t0)
        if self._configured:
            # deactivate (ACTIVE only) sends zero torque and the DISABLED heartbeat.
            try:
                self.iface.cleanup()
            finally:
                self._configured = False
                self.stop_phases["bus"] = time.monotonic() - t1

    def stop(self, timeout_s: float = 5.0, recording_timeout_s: float = 30.0) -> None:
        """:meth:`stop_control`, then finish the recording. Safe to call more than once
        and after a failed start.

        recording_timeout_s: longest wait for the recorder to write what is queued and
        finish the file [s]; past it this returns with the reason in :attr:`events`
        (with the recorder's writer process, that process still finishes the file
        with what it has received, after this process exits).
        """
        self.stop_control(timeout_s)
        t0 = time.monotonic()
        try:
            self.recorder.close(recording_timeout_s)
        except OperationError as exc:
            self.events.append(f"recording not finished: {exc}")
        self.stop_phases["recording"] = time.monotonic() - t0

    # -- the handoff (any thread but the loop) ------------------------------------------
    def submit(self, request: Request) -> LoopCommand:
        """Queue a request for the loop; its answer appears in the returned command.

        The loop takes one queued command per cycle; a command queued before a stop
        the loop then decides is withdrawn (refused) instead of carried out."""
        cmd = LoopCommand(request, self.cycle.stop_epoch)
        self.commands.append(cmd)
        return cmd

    def request_stop(self, request: Request) -> tuple[StopSlot, int]:
        """Request an estop or a quickstop past the queue, without a lock (any thread).

        Returns the slot and the decision count to wait past: the loop has decided once
        ``slot.taken`` is greater (then ``slot.result`` and ``slot.state`` hold the
        decision). The loop reads the slot at the start of its next cycle.
        """
        slot = self.estop if request is Request.ESTOP else self.quickstop
        if slot.request is not request:
            raise ValueError(f"{request.value} is not a stop request")
        return slot, slot.ask()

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
        self.recorder.push(self.ch.loop_summary, time.monotonic_ns(), LoopSummary.row(summary))

    def record_operator(self, command: str, arguments: str, accepted: bool, reason: str) -> None:
        """Push an operator command and its answer to the recording (off the loop)."""
        row = Operator.row(command, arguments, accepted, reason)
        self.recorder.push(self.ch.operator, time.monotonic_ns(), row)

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
            "process": {"pid": os.getpid(), "instance": self.instance},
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
