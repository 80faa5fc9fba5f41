"""Shared helpers of the HIL tests on vcan0 (tests/vcan/test_hil_closed_loop.py,
tests/vcan/test_wire_capture.py; docs/vcan.md, "The HIL suite").

:class:`HilRig` starts the plant simulator (``rig plant``) and the daemon (``rig run``)
as two separate processes, each in its own process group, on the same bus (socketcan
on vcan0 in the tests). The operator interface is the daemon's zenoh interface on a
free loopback port (:class:`rig.operator.OperatorClient`); faults go to the plant's
zenoh command session on another free port (:func:`rig.faults.send_fault`).
:meth:`HilRig.close` always ends both process groups and closes every zenoh session
(an open zenoh session hangs the process at exit).

The rate scale (RIG_VCAN_RATE_SCALE, ``scale``): both processes run their unmodified
nominal configuration (1 kHz loop, controller f_s 1 kHz, DBC periods, E2E timeouts,
converter timeout, every watchdog) on a **slowed clock**: :data:`LAUNCH` replaces
``time.monotonic[_ns]``, ``time.perf_counter[_ns]`` and ``time.sleep`` in the child
before the rig is imported, so that their time runs at ``scale`` times the wall clock
(the loop then runs at ``1000 * scale`` Hz of wall-clock time and every frame period on
the wire is its DBC period / scale). The plant's simulated physics, the controller and
every bound counted in cycles stay exactly nominal; the test scales its own waits by
1 / scale (``vcan_seconds``). Natively scale = 1: the clock is the real one. Why not
just a lower loop rate: the controller is designed at 1 kHz; at 150 Hz it left the
20 mrad yaw range within a second of enable in 2 of 3 runs (measured 2026-12-13), and
in the VM even 100 Hz of real time was not kept (docs/vcan.md).

Under a slowed clock (scale < 1) two settings change, both only CPU: ``loop.spin_s = 0``
(the sleep's wake-up error shrinks by the scale, so no spinning is needed) and
``operator.poll_interval_s = 0.002 / scale`` (the operator thread polls on
``threading.Event.wait``, which keeps wall-clock time). The daemon's and the plant's
recorders are off (``recorder.enabled = false``): the wire capture is the record here,
and the MCAP writers' CPU would be taken from the two loops in the VM (one CI run with
the plant recording gave the stuck-sensor fault 12 cycles after the first stuck frame,
against a bound of 11; the cause was not isolated).

The monitor (:meth:`HilRig.capture`) is a third socket on the bus, receiving every frame
in the kernel's delivery order; frames are decoded with cantools and the DBC, never with
the project's codec.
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
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import cantools.autosar

REPO = Path(__file__).resolve().parents[2]
DBC_PATH = REPO / "config" / "rig.dbc"
NOMINAL_HZ = 1000.0
STATES = ("DISABLED", "READY", "RUNNING", "QUICKSTOP", "FAULT", "ESTOP")
"""ctrl_state values of CTRL_HEARTBEAT (config/rig.dbc VAL_ 144)."""


def report(config: Any, text: str) -> None:
    """Print ``text`` past pytest's output capture (the rate and the measured figures
    show in a plain ``pytest -q`` run too)."""
    capman = config.pluginmanager.getplugin("capturemanager")
    ctx = capman.global_and_fixture_disabled() if capman is not None else contextlib.nullcontext()
    with ctx:
        print(f"\nhil: {text}", flush=True)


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
    """E2E profile 2 CRC of byte 0 recomputed with cantools.autosar, with the DataID the
    alive counter (low nibble of byte 1) selects from the frame's list ``ids``."""
    expected = cantools.autosar.compute_profile2_crc(bytes(data), ids[data[1] & 0x0F])
    return expected == data[0]


# --------------------------------------------------------------------------- processes
class RigProcess:
    """A ``rig`` subcommand in its own process group; output collected line by line."""

    def __init__(self, name: str, argv: Sequence[str], cwd: Path, scale: float = 1.0) -> None:
        self.name = name
        self.argv = list(argv)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", LAUNCH, repr(scale), *argv], stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, cwd=cwd, start_new_session=True,
            stdin=subprocess.DEVNULL,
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
LAUNCH = """
import sys, time
s = float(sys.argv.pop(1))
if s != 1.0:
    _mn, _pn, _sl = time.monotonic_ns, time.perf_counter_ns, time.sleep
    _m0, _p0 = _mn(), _pn()
    def monotonic_ns(): return _m0 + int((_mn() - _m0) * s)
    def perf_counter_ns(): return _p0 + int((_pn() - _p0) * s)
    time.monotonic_ns = monotonic_ns
    time.perf_counter_ns = perf_counter_ns
    time.monotonic = lambda: monotonic_ns() * 1e-9
    time.perf_counter = lambda: perf_counter_ns() * 1e-9
    time.sleep = lambda d: _sl(d / s if d > 0 else 0.0)
from roller_rig.rig.cli import main
sys.exit(main())
"""
"""``python -c LAUNCH <scale> <rig arguments>``: ``rig`` on a clock slowed to ``scale``."""


VM_HIL_FACTOR = 1.0 / 3.0
"""In the tests/vm/run-vcan VM the HIL pair's clock runs at this fraction of
RIG_VCAN_RATE_SCALE: that scale is sized for one Python process (~15x slower than the
host), the HIL runs two busy real-time processes and the test on the VM's 2 CPUs. At
0.15 (150 Hz of wall-clock time) the daemon overran 15-30 % of its cycles and the plant's
stalls tripped the E2E watchdog within seconds (measured 2026-12-13, docs/vcan.md)."""


def hil_scale(vcan_rate_scale: float) -> float:
    """The HIL pair's clock scale: RIG_HIL_RATE_SCALE if set; in the VM (RIG_VM set)
    RIG_VCAN_RATE_SCALE * :data:`VM_HIL_FACTOR`; otherwise RIG_VCAN_RATE_SCALE."""
    raw = os.environ.get("RIG_HIL_RATE_SCALE")
    if raw is not None:
        try:
            value = float(raw)
        except ValueError:
            value = 0.0
        if not 0.0 < value <= 1.0:
            raise ValueError(f"RIG_HIL_RATE_SCALE must be a number in (0, 1], got {raw!r}")
        return value
    if os.environ.get("RIG_VM"):
        return vcan_rate_scale * VM_HIL_FACTOR
    return vcan_rate_scale


@dataclass(frozen=True)
class HilSettings:
    """How the pair runs: clock scale, bus, working folder, extra overrides."""

    scale: float
    """Child time per wall-clock time (RIG_VCAN_RATE_SCALE)."""
    bus: tuple[str, ...]
    """``--set`` overrides of the [bus] table, the same for both processes."""
    workdir: Path
    extra_daemon: tuple[str, ...] = ()
    extra_plant: tuple[str, ...] = ()

    @property
    def rate_hz(self) -> float:
        """The loops' rate in wall-clock time [Hz]."""
        return NOMINAL_HZ * self.scale

    @property
    def period_s(self) -> float:
        """One loop cycle in wall-clock time [s]."""
        return 1.0 / self.rate_hz

    def seconds(self, nominal_s: float) -> float:
        """A nominal time (the children's) in wall-clock time [s]."""
        return nominal_s / self.scale


def socketcan_bus(channel: str) -> tuple[str, ...]:
    return ('bus.interface="socketcan"', f'bus.channel="{channel}"')


class HilRig:
    """The plant simulator and the daemon as two processes on one bus, plus the
    operator client, the plant's fault session and (optionally) a wire monitor."""

    def __init__(self, settings: HilSettings) -> None:
        from roller_rig.drivers.zenoh_session import ZenohSessionConfig, open_session
        from roller_rig.rig.daemon.client import OperatorClient
        from roller_rig.rig.daemon.config import OperatorConfig
        from roller_rig.rig.sim.faults import commander_grants

        self.s = settings
        scale = settings.scale
        self.op_port = free_port()
        self.cmd_port = free_port()
        self.db = load_dbc()
        self.ids = {m.name: m.frame_id for m in self.db.messages}
        self.channel = next(
            (o.split("=", 1)[1].strip('"') for o in settings.bus if o.startswith("bus.channel")),
            "rig0",
        )
        slowed = ("loop.spin_s=0.0",) if scale != 1.0 else ()
        poll = (f"operator.poll_interval_s={min(0.1, 0.002 / scale)!r}",) if scale != 1.0 else ()
        # The overrun watchdog off (its limit above the window's 1000 cycles): in the
        # emulated VM the host sometimes stalls the guest for several periods, and the
        # daemon then faulted on overruns before the fault under test (CI, 2026-12-13).
        # These tests check the frame watchdogs; tests/test_safety.py checks this one.
        daemon_set = (*settings.bus, *slowed, *poll, "recorder.enabled=false",
                      "safety.overrun_limit=100000",
                      f'operator.zenoh.listen=["tls/127.0.0.1:{self.op_port}"]',
                      *settings.extra_daemon)
        # the fault port is off unless asked for: these tests inject faults through it
        plant_set = (*settings.bus, *slowed, "recorder.enabled=false",
                     "plant_sim.command.enabled=true",
                     f'plant_sim.command.zenoh.listen=["tls/127.0.0.1:{self.cmd_port}"]',
                     *settings.extra_plant)
        self.daemon_argv = ["run", *(f for o in daemon_set for f in ("--set", o))]
        self.plant_argv = ["plant", *(f for o in plant_set for f in ("--set", o))]
        self.plant: RigProcess | None = None
        self.daemon: RigProcess | None = None
        self.client: OperatorClient | None = None
        self._sub: Any = None
        self._fault_session: Any = None
        try:
            self.plant = RigProcess("rig plant", self.plant_argv, settings.workdir, scale)
            self.daemon = RigProcess("rig run", self.daemon_argv, settings.workdir, scale)
            # Importing numpy, scipy, zenoh... takes ~35 s in the VM (both at once).
            start_s = 150.0
            self.plant.wait_for("plant: ", start_s)
            self.daemon.wait_for("rig daemon running", start_s)
            self.client = OperatorClient(OperatorConfig(), (f"tls/127.0.0.1:{self.op_port}",))
            # The published telemetry (20 Hz of the daemon's clock) is cheap; a status
            # query computes loop percentiles beside the loop, so it is not polled.
            self._latest: dict[str, Any] = {}
            self._got = threading.Event()
            self._sub = self.client.subscribe("telemetry/state", self._on_telemetry)
            self._fault_session = open_session(
                ZenohSessionConfig(connect=(f"tls/127.0.0.1:{self.cmd_port}",), role="fault"),
                commander_grants(self.channel),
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

    def _on_telemetry(self, doc: dict[str, Any]) -> None:
        self._latest = doc
        self._got.set()

    def telemetry(self) -> dict[str, Any]:
        """The newest published telemetry (state, fault, torques, references, y)."""
        if not self._got.wait(self.s.seconds(1.0) + 10.0):
            raise AssertionError(f"no telemetry from the daemon\n{self.describe()}")
        return self._latest

    def fresh_telemetry(self) -> dict[str, Any]:
        """Telemetry published after this call."""
        self._got.clear()
        return self.telemetry()

    def fault(self, kind: str, frame: str | None = None, duration: float = 0.0) -> str:
        """Inject a fault in the plant now; returns the plant's answer."""
        from roller_rig.rig.sim.faults import Fault, FaultKind, send_fault

        return send_fault(self._fault_session, self.channel,
                          Fault(None, FaultKind(kind), duration, frame), timeout_s=5.0)

    def wait(self, what: str, pred: Callable[[dict[str, Any]], bool], timeout_s: float,
             poll_s: float = 0.02) -> dict[str, Any]:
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
            state = self.fresh_telemetry()["state"]
            if state == "RUNNING":
                return
            if state in ("FAULT", "ESTOP"):
                last = self.command("reset")
            elif state == "READY":
                last = self.command("enable")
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
        for attr in ("_sub", "client", "_fault_session"):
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
    def capture(self, names: Sequence[str] = (), extra: Sequence[can.Listener] = (),
                monitor: bool = True) -> Iterator[WireMonitor]:
        """A socketcan monitor on the pair's channel while the block runs: kernel
        filters for the frames ``names`` (all frames if empty), plus ``extra``
        listeners (e.g. a ``can.Logger``); ``monitor=False`` keeps only those (less CPU
        beside the two loops in the VM)."""
        filters = [{"can_id": self.ids[n], "can_mask": 0x7FF, "extended": False}
                   for n in names] or None
        bus = can.Bus(interface="socketcan", channel=self.channel, can_filters=filters)
        mon = WireMonitor()
        notifier = can.Notifier(bus, [mon, *extra] if monitor else list(extra), timeout=0.05)
        try:
            yield mon
        finally:
            notifier.stop(1.0)
            bus.shutdown()


def start_running(rig: HilRig, s: HilSettings, enable_ramp_s: float) -> None:
    """RUNNING with the enable ramp (``enable_ramp_s`` [s], config/safety.toml) done."""
    # a window of start-up overruns (1000 cycles) can keep the daemon from READY
    rig.run_from_any_state(s.seconds(2.0) + 5.0)
    tau_max = float(tomllib.loads((REPO / "config" / "control.toml").read_text())
                    ["controller"]["tau_max"])
    rig.wait("torque limit at tau_max after the enable ramp",
             lambda t: t["torque_limit_Nm"] >= 0.999 * tau_max or t["state"] != "RUNNING",
             s.seconds(enable_ramp_s + 0.5))
    tel = rig.fresh_telemetry()
    assert tel["state"] == "RUNNING", f"{tel}\n{rig.describe()}"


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
