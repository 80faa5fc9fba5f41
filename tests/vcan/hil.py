"""Shared helpers of the HIL tests on vcan0 (tests/vcan/test_hil_closed_loop.py,
tests/vcan/test_wire_capture.py; docs/vcan.md, "The HIL suite").

:class:`HilRig` starts the plant simulator (``rig plant``) and the daemon (``rig run``)
as two separate processes, each in its own process group, on the same bus (socketcan
on vcan0 in the tests), both loops at ``1000 * scale`` Hz. The operator interface is
the daemon's zenoh interface on a free loopback port (:class:`rig.operator.OperatorClient`);
faults go to the plant's zenoh command session on another free port
(:func:`rig.faults.send_fault`). :meth:`HilRig.close` always ends both process groups
and closes every zenoh session (facts.md: an open session hangs the process at exit).

What the rate scale changes besides the two loop rates (so that every bound the safety
machine counts in cycles stays the same number of cycles):

- ``controller.f_s``: the discrete controller runs at the loop rate (the daemon
  refuses a mismatch);
- ``bus.e2e.timeout_cycles = 5 / scale`` for both sides: the E2E timeout is a multiple
  of the DBC period (1 ms for the laser and torque frames), so at 150 Hz the nominal 5
  would call every 6.7 ms laser frame stale; 5 / scale keeps it at 5 loop periods;
- ``plant_sim.converter.cmd_timeout_s = 0.02 / scale`` (20 torque periods);
- ``operator.command_timeout_s = 0.5 / scale``.

The daemon's recorder is off (``recorder.enabled = false``): the wire capture is the
record here, and the MCAP writer's CPU would be taken from the two loops in the VM.

The monitor (:class:`WireMonitor`) is a third socket on the bus, receiving every frame
in the kernel's delivery order, decoded with cantools and the DBC, never with the
project's codec.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import cantools.autosar

REPO = Path(__file__).resolve().parents[2]
DBC_PATH = REPO / "config" / "rig.dbc"
RIG = str(Path(sys.executable).with_name("rig"))
NOMINAL_HZ = 1000.0
STATES = ("DISABLED", "READY", "RUNNING", "QUICKSTOP", "FAULT", "ESTOP")
"""ctrl_state values of CTRL_HEARTBEAT (config/rig.dbc VAL_ 144)."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def load_dbc() -> Any:
    """The DBC as a cantools database (strict: overlapping signals are refused)."""
    return cantools.database.load_file(str(DBC_PATH))


def data_ids(db: Any) -> dict[int, list[int]]:
    """frame id -> its 16 DataIDs, from the DBC attribute E2EDataIDList."""
    out: dict[int, list[int]] = {}
    for m in db.messages:
        attr = m.dbc.attributes.get("E2EDataIDList")
        if attr is not None and attr.value:
            out[m.frame_id] = [int(x) for x in str(attr.value).split(",")]
    return out


def crc_ok(data: bytes, ids: Sequence[int]) -> bool:
    """E2E profile 2 CRC of byte 0 recomputed with cantools.autosar."""
    expected = cantools.autosar.compute_profile2_crc(bytes(data), list(ids))
    return expected == data[0]


# --------------------------------------------------------------------------- processes
class RigProcess:
    """A ``rig`` subcommand in its own process group; output collected line by line."""

    def __init__(self, name: str, argv: Sequence[str], cwd: Path) -> None:
        self.name = name
        self.argv = list(argv)
        self.proc = subprocess.Popen(
            [RIG, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=cwd, start_new_session=True, stdin=subprocess.DEVNULL,
        )
        self.output: list[str] = []
        self._lines: queue.Queue[str] = queue.Queue()
        self._pump = threading.Thread(target=self._read, name=f"{name}-out", daemon=True)
        self._pump.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self._lines.put(line)

    def wait_for(self, text: str, timeout_s: float) -> str:
        """The first new output line containing ``text``; AssertionError on timeout/exit."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self._lines.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(
            f"{self.name}: {text!r} not seen within {timeout_s:.0f} s "
            f"(exit status {self.proc.poll()}); output:\n{self.text()}"
        )

    def text(self) -> str:
        return "".join(self.output)

    def stop(self, timeout_s: float = 20.0) -> int | None:
        """SIGTERM to the group (a clean stop: zero torque, sessions closed), SIGKILL
        after ``timeout_s``. Returns the exit status (None if it had to be killed)."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10.0)
                self._pump.join(2.0)
                return None
        self._pump.join(2.0)
        return self.proc.returncode


# --------------------------------------------------------------------------- the wire
@dataclass(frozen=True, slots=True)
class Frame:
    """One frame as the monitor socket received it: kernel timestamp [s, wall clock],
    id, payload."""

    t: float
    id: int
    data: bytes


class WireMonitor(can.Listener):
    """Every frame on the bus, in the order the monitor socket received them."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []
        self.errors = 0
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.errors += 1
            return
        f = Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data))
        with self._lock:
            self.frames.append(f)

    def on_error(self, exc: Exception) -> None:  # keep the notifier thread alive
        self.errors += 1

    def mark(self) -> int:
        """Index of the next frame to arrive."""
        with self._lock:
            return len(self.frames)

    def since(self, start: int) -> list[Frame]:
        with self._lock:
            return self.frames[start:]


# --------------------------------------------------------------------------- the rig
MIN_STABLE_HZ = 250.0
"""Lowest loop rate of the HIL pair [Hz]. The controller is designed at 1 kHz
(config/control.toml); with the HIL's transport delay (one plant period plus one daemon
period between a laser sample and its torque) it tracks the 2 mm step at 250 Hz
(torque chattering at its limit) but at 150 Hz it left the 20 mrad yaw range within a
second of enable in 2 of 3 runs on this machine (measured 2026-12-13, docs/vcan.md)."""


def hil_rate_hz(scale: float) -> float:
    """The HIL pair's loop rate for RIG_VCAN_RATE_SCALE ``scale``: 1000 * scale, not
    below :data:`MIN_STABLE_HZ`."""
    return max(NOMINAL_HZ * scale, MIN_STABLE_HZ)


@dataclass(frozen=True)
class HilSettings:
    """How the pair runs: loop rate, bus, working folder, extra overrides."""

    rate_hz: float
    bus: tuple[str, ...]
    """``--set`` overrides of the [bus] table, the same for both processes."""
    workdir: Path
    extra_daemon: tuple[str, ...] = ()
    extra_plant: tuple[str, ...] = ()

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def slow(self) -> float:
        """How much longer than nominal a loop cycle is (1 at 1 kHz)."""
        return NOMINAL_HZ / self.rate_hz

    def seconds(self, nominal_s: float) -> float:
        """A nominal (1 kHz) time bound at this rate [s]."""
        return nominal_s * self.slow


def socketcan_bus(channel: str) -> tuple[str, ...]:
    return ('bus.interface="socketcan"', f'bus.channel="{channel}"')


class HilRig:
    """The plant simulator and the daemon as two processes on one bus, plus the
    operator client, the plant's fault session and (optionally) a wire monitor."""

    def __init__(self, settings: HilSettings) -> None:
        from drivers.zenoh_session import ZenohSessionConfig, open_session
        from rig.daemon import OperatorConfig
        from rig.operator import OperatorClient

        self.s = settings
        k = settings.slow
        rate = settings.rate_hz
        self.op_port = free_port()
        self.cmd_port = free_port()
        self.db = load_dbc()
        self.ids = {m.name: m.frame_id for m in self.db.messages}
        self.channel = next(
            (o.split("=", 1)[1].strip('"') for o in settings.bus if o.startswith("bus.channel")),
            "rig0",
        )
        e2e = f"bus.e2e.timeout_cycles={5.0 * k!r}"
        self.daemon_argv = [
            "run", *(f for o in (*settings.bus, e2e) for f in ("--set", o)),
            "--set", f"loop.rate_hz={rate!r}", "--set", f"controller.f_s={rate!r}",
            "--set", f'operator.zenoh.listen=["tcp/127.0.0.1:{self.op_port}"]',
            "--set", f"operator.command_timeout_s={0.5 * k!r}",
            "--set", "recorder.enabled=false",
            "--set", "safety.overrun_limit=1000",
            *(f for o in settings.extra_daemon for f in ("--set", o)),
        ]
        self.plant_argv = [
            "plant", *(f for o in (*settings.bus, e2e) for f in ("--set", o)),
            "--set", f"loop.rate_hz={rate!r}",
            "--set", f"plant_sim.converter.cmd_timeout_s={0.02 * k!r}",
            "--set", f"plant_sim.sensor.latency_samples={round(1.0 / k)}",
            "--set", f'plant_sim.command.zenoh.listen=["tcp/127.0.0.1:{self.cmd_port}"]',
            *(f for o in settings.extra_plant for f in ("--set", o)),
        ]
        self.plant: RigProcess | None = None
        self.daemon: RigProcess | None = None
        self.client: OperatorClient | None = None
        self._fault_session: Any = None
        try:
            self.plant = RigProcess("rig plant", self.plant_argv, settings.workdir)
            self.daemon = RigProcess("rig run", self.daemon_argv, settings.workdir)
            # Python imports numpy, scipy, zenoh... ~15x slower in the VM: scale the wait.
            start_s = 20.0 + 15.0 * k
            self.plant.wait_for("plant: ", start_s)
            self.daemon.wait_for("rig daemon running", start_s)
            self.client = OperatorClient(OperatorConfig(), (f"tcp/127.0.0.1:{self.op_port}",))
            self._fault_session = open_session(
                ZenohSessionConfig(connect=(f"tcp/127.0.0.1:{self.cmd_port}",))
            )
        except BaseException:
            self.close()
            raise

    # -- operator and plant commands -------------------------------------------------------
    def command(self, name: str, arguments: dict[str, Any] | None = None) -> dict[str, Any]:
        assert self.client is not None
        return self.client.command(name, arguments, wait_s=5.0)

    def status(self) -> dict[str, Any]:
        assert self.client is not None
        return self.client.status(5.0)

    def telemetry(self) -> dict[str, Any]:
        tel: dict[str, Any] = self.status()["telemetry"]
        return tel

    def fault(self, kind: str, frame: str | None = None, duration: float = 0.0) -> str:
        """Inject a fault in the plant now; returns the plant's answer."""
        from rig.faults import Fault, FaultKind, send_fault

        return send_fault(self._fault_session, self.channel,
                          Fault(None, FaultKind(kind), duration, frame), timeout_s=5.0)

    def wait(self, what: str, pred: Callable[[dict[str, Any]], bool], timeout_s: float,
             poll_s: float = 0.05) -> dict[str, Any]:
        """Poll the daemon's telemetry until ``pred`` holds; AssertionError on timeout."""
        deadline = time.monotonic() + timeout_s
        tel: dict[str, Any] = {}
        while time.monotonic() < deadline:
            tel = self.telemetry()
            if pred(tel):
                return tel
            time.sleep(poll_s)
        raise AssertionError(f"{what} not reached within {timeout_s:.1f} s; last telemetry "
                             f"{tel}\n{self.describe()}")

    def wait_state(self, state: str, timeout_s: float) -> dict[str, Any]:
        return self.wait(f"state {state}", lambda t: t["state"] == state, timeout_s)

    def run_from_any_state(self, timeout_s: float) -> None:
        """reset (if FAULT/ESTOP, retried while the cause persists), then enable once READY."""
        deadline = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            state = self.telemetry()["state"]
            if state == "RUNNING":
                return
            if state in ("FAULT", "ESTOP"):
                last = self.command("reset")
            elif state == "READY":
                last = self.command("enable")
            time.sleep(0.05)
        raise AssertionError(f"not RUNNING within {timeout_s:.1f} s; last answer {last}\n"
                             f"{self.describe()}")

    def describe(self) -> str:
        parts = []
        for p in (self.plant, self.daemon):
            if p is not None:
                parts.append(f"--- {p.name} (exit {p.proc.poll()}):\n{p.text()[-3000:]}")
        return "\n".join(parts)

    # -- teardown --------------------------------------------------------------------------
    def close(self) -> dict[str, int | None]:
        """End both processes (their groups), close the zenoh sessions and the monitor.
        Safe after a failed start; returns the exit statuses."""
        codes: dict[str, int | None] = {}
        for attr in ("client", "_fault_session"):
            obj = getattr(self, attr)
            setattr(self, attr, None)
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.close()
        for p in (self.daemon, self.plant):  # daemon first: it sends zero torque last
            if p is not None:
                codes[p.name] = p.stop()
        return codes

    @contextlib.contextmanager
    def capture(self, names: Sequence[str] = (),
                extra: Sequence[can.Listener] = ()) -> Iterator[WireMonitor]:
        """A socketcan monitor on the pair's channel while the block runs: kernel
        filters for the frames ``names`` (all frames if empty), plus ``extra``
        listeners (e.g. a ``can.Logger``)."""
        filters = [{"can_id": self.ids[n], "can_mask": 0x7FF, "extended": False}
                   for n in names] or None
        bus = can.Bus(interface="socketcan", channel=self.channel, can_filters=filters)
        mon = WireMonitor()
        notifier = can.Notifier(bus, [mon, *extra], timeout=0.05)
        try:
            yield mon
        finally:
            notifier.stop(1.0)
            bus.shutdown()


# --------------------------------------------------------------------------- decoding
def decode(db: Any, f: Frame) -> dict[str, Any]:
    """All signals of ``f`` with cantools (choices as numbers)."""
    out: dict[str, Any] = db.decode_message(f.id, f.data, decode_choices=False)
    return out


@dataclass(frozen=True)
class WireFault:
    """The daemon's reaction to a fault, read off the wire.

    cycles: one entry per TORQUE_CMD frame (one per daemon cycle): (index in the
    capture, (tau_fr, tau_fl, tau_rr, tau_rl)). fault_cycle: the cycle in which the
    daemon entered FAULT (index into ``cycles``), or None if no FAULT heartbeat came.
    """

    frames: list[Frame]
    cycles: list[tuple[int, tuple[float, float, float, float]]]
    fault_cycle: int | None

    def cycle_after(self, frame_index: int) -> int:
        """The first daemon cycle whose TORQUE_CMD came after capture frame ``frame_index``
        (the first cycle whose read can have seen that frame)."""
        for c, (i, _) in enumerate(self.cycles):
            if i > frame_index:
                return c
        return len(self.cycles)


def analyse_fault(db: Any, frames: list[Frame]) -> WireFault:
    """Find the FAULT cycle: the first CTRL_HEARTBEAT with ctrl_state FAULT belongs to
    the cycle of the TORQUE_CMD before it (the daemon sends torque, then the heartbeat
    when due). The heartbeat is sent every 10 ms, i.e. not every cycle at rates above
    100 Hz, so the FAULT began in a cycle after the last non-FAULT heartbeat's; in FAULT
    the torque is zero, so it is the first of those cycles from which every torque is
    zero."""
    tid = db.get_message_by_name("TORQUE_CMD").frame_id
    hid = db.get_message_by_name("CTRL_HEARTBEAT").frame_id
    cycles: list[tuple[int, tuple[float, float, float, float]]] = []
    last_ok_cycle = -1
    fault_cycle: int | None = None
    for i, f in enumerate(frames):
        if f.id == tid:
            v = decode(db, f)
            cycles.append((i, (v["tau_fr"], v["tau_fl"], v["tau_rr"], v["tau_rl"])))
        elif f.id == hid and cycles:
            state = STATES[int(decode(db, f)["ctrl_state"])]
            here = len(cycles) - 1
            if state != "FAULT":
                last_ok_cycle = here
            elif fault_cycle is None:
                c = here
                while c - 1 > last_ok_cycle and not any(cycles[c - 1][1]):
                    c -= 1
                fault_cycle = c
    return WireFault(frames, cycles, fault_cycle)
