"""The main job: the plant simulator and the daemon as two processes, a demo scenario.

:func:`run_demo` starts ``rig plant`` and ``rig run`` as separate processes (the bus on
zenoh over loopback by default, on SocketCAN vcan0 when the machine has it), drives
the scenario through the operator interface exactly as an operator would (enable, step
the lateral reference, hold, step back, disable), prints progress and state in the
terminal, stops both processes, and plots the run from the daemon's MCAP recording.
Both processes record into the same directory (``<out>/recordings``): the daemon's file
is tagged ``demo``, the plant simulator's ``plant``; the summary names both.

The demo drives only its own processes. Its two children form an instance of their own
(:class:`DemoInstance`): loopback ports for the operator interface, the bus and the
plant's command port that the operating system reported free (or ports given
explicitly, refused when taken), and key expressions of their own (operator key prefix
``rig/demo-<id>``, bus channel ``demo-<id>``). The daemon is started with ``--instance
<id>``; before the first command the demo checks that the daemon answering reports the
pid of its child and that id (:func:`check_own_daemon`), and refuses to go on if not.
A child that exits during the run stops the demo at once (:class:`Children` watches
them), with the child, its exit status and its last output line in the message.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from roller_rig.rig.errors import OperationError, RigError

RIG = [sys.executable, "-m", "roller_rig.rig.cli"]
HOST = "127.0.0.1"
"""The demo's children listen on loopback only."""
WRITER_WAIT_S = 60.0
"""How long the demo waits for the daemon's recording writer process to finish the
file when the daemon exited before it did [s] (a loaded machine)."""
STOP_TIMEOUT_S = 15.0
"""How long the demo waits for a child to exit after SIGTERM before it kills it [s]:
above the daemon's own bound on finishing its recording (``rig run``,
RECORDING_STOP_TIMEOUT_S)."""


@dataclass(frozen=True)
class DemoScenario:
    """Timing and sizes of the demo [s, m, m/s]."""

    v_R: float = 2.0
    step_y: float = 0.002
    settle_s: float = 1.0  # after enable, before the step
    hold_s: float = 2.5  # after the step
    back_s: float = 2.0  # after the step back to 0
    ready_timeout_s: float = 20.0
    rt_priority: int = 80  # SCHED_FIFO priority of both loop threads; 0 = off
    attempts: int = 3  # runs of the scenario when a watchdog faults the rig mid-run


QUICK_SCENARIO = DemoScenario(settle_s=0.5, hold_s=1.5, back_s=0.5)
"""A shorter scenario (``rig demo --quick``, the tests): the same steps, less holding."""


@dataclass(frozen=True)
class DemoPorts:
    """Loopback TCP ports for the demo's children; None: one the OS reports free.

    operator: the daemon's operator interface; bus: the CAN bus over zenoh (the daemon
    listens, the plant connects; unused on vcan); plant: the plant's command port.
    """

    operator: int | None = None
    bus: int | None = None
    plant: int | None = None


@dataclass(frozen=True)
class DemoInstance:
    """The demo's own daemon and plant: an id and the ports they listen on."""

    instance: str
    """Random id: in the daemon's ``--instance``, its key prefix and the bus channel."""
    operator_port: int
    bus_port: int
    plant_port: int

    @property
    def key_prefix(self) -> str:
        """The daemon's operator key prefix (``[operator] key_prefix``)."""
        return f"rig/demo-{self.instance}"

    @property
    def bus_channel(self) -> str:
        """The zenoh bus channel (key expressions ``rig/can/<channel>/...``)."""
        return f"demo-{self.instance}"

    @staticmethod
    def endpoint(port: int) -> str:
        return f"tls/{HOST}:{port}"


@dataclass(frozen=True)
class ChildCommands:
    """The children's command lines, and the daemon's overrides (the demo's operator
    client reads the daemon's configuration with them)."""

    plant: tuple[str, ...]
    daemon: tuple[str, ...]
    daemon_overrides: tuple[str, ...]


@dataclass(frozen=True)
class FaultedRun:
    """A run of the scenario that a watchdog ended in FAULT."""

    run: int
    attempts: int
    phase: str
    fault: str
    """The daemon's fault reason (its safety state machine's watchdog)."""
    source: str
    """Which child the fault points at, and what it said."""

    def __str__(self) -> str:
        return (
            f"run {self.run} of {self.attempts}: FAULT during '{self.phase}': {self.fault} "
            f"({self.source})"
        )


@dataclass(frozen=True)
class DemoResult:
    """What the demo leaves behind."""

    recording: Path | None
    """The daemon's recording."""
    plot: Path | None
    transitions: tuple[str, ...]
    settling_s: float | None
    max_tau: float
    plant_recording: Path | None = None
    """The plant simulator's recording (None if it reported none)."""
    faulted_attempts: tuple[str, ...] = ()
    """Each earlier run of the scenario that ended in FAULT (:class:`FaultedRun` as
    text: run, phase, fault, child); empty: the first run passed."""


def vcan_available() -> bool:
    """True when a SocketCAN interface vcan0 exists and is up."""
    p = Path("/sys/class/net/vcan0/operstate")
    return p.exists() and p.read_text().strip() in ("up", "unknown")


def port_taken(port: int) -> bool:
    """True when TCP ``port`` on loopback cannot be bound (a process listens on it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is no owner
        try:
            s.bind((HOST, port))
        except OSError:
            return True
    return False


def claim_instance(ports: DemoPorts, transport: str) -> DemoInstance:
    """A new instance id and its ports: the given ones, each checked free (RigError
    naming the port and its option when one is taken or out of range), the others
    free ports from the OS (bound together, so they differ, then released for the
    children; a port taken in between makes that child fail to bind, which the demo
    reports)."""
    wanted = {"operator": ports.operator, "bus": ports.bus, "plant": ports.plant}
    if transport == "vcan":
        wanted["bus"] = wanted["bus"] or 0  # unused: no listener on the bus
    given = [p for p in wanted.values() if p]
    if len(set(given)) != len(given):
        raise RigError(f"the demo's ports must differ, got {wanted}")
    for name, port in wanted.items():
        if port is None or (name == "bus" and transport == "vcan"):
            continue
        if not 1 <= port <= 65535:
            raise RigError(f"--{name}-port {port}: expected 1..65535")
        if port_taken(port):
            raise RigError(
                f"port {port} (--{name}-port) on {HOST} is taken by another process: "
                "the demo runs only a daemon and plant of its own and does not drive "
                "what listens there; give a free port or leave the option out"
            )
    socks: list[socket.socket] = []
    try:
        chosen: dict[str, int] = {}
        for name, port in wanted.items():
            if port is None:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((HOST, 0))
                chosen[name] = int(s.getsockname()[1])
            else:
                chosen[name] = port
    finally:
        for s in socks:
            s.close()
    return DemoInstance(
        instance=secrets.token_hex(6),
        operator_port=chosen["operator"],
        bus_port=chosen["bus"],
        plant_port=chosen["plant"],
    )


def child_commands(
    inst: DemoInstance, scenario: DemoScenario, transport: str, rec_dir: Path
) -> ChildCommands:
    """The command lines of ``rig plant`` and ``rig run`` for instance ``inst``."""
    if transport == "vcan":
        bus_overrides = ['bus.interface="socketcan"', 'bus.channel="vcan0"']
    else:
        bus_overrides = [
            f'bus.channel="{inst.bus_channel}"',
            f'bus.zenoh.listen=["{inst.endpoint(inst.bus_port)}"]',
        ]
    bus_set = [a for o in bus_overrides for a in ("--set", o)]
    # The plant's loop on one core, the daemon's on the other where the machine has
    # two; both loop threads under SCHED_FIFO where the operating system allows it
    # (root, or RLIMIT_RTPRIO as deploy/rig-daemon.service sets): on a shared 2-core
    # machine a normal-priority loop thread is preempted by its own and the other
    # process's helper threads. Where it is refused, the processes say so (in their
    # logs) and run without it.
    rt = (
        ["--set", f"loop.sched_fifo_priority={scenario.rt_priority}"]
        if scenario.rt_priority
        else []
    )
    two = (os.cpu_count() or 1) >= 2
    # the plant records next to the daemon (its own tag, "plant", from config/plant-sim.toml)
    plant = [
        *RIG,
        "plant",
        "--quiet",
        *bus_set,
        "--set",
        f'plant_sim.command.zenoh.listen=["{inst.endpoint(inst.plant_port)}"]',
        "--set",
        f"plant_sim.roller.v_R={scenario.v_R}",
        "--set",
        f'recorder.directory="{rec_dir}"',
        *rt,
        *(["--set", "loop.cpu_affinity=[0]"] if two else []),
    ]
    daemon_overrides = [
        *bus_overrides,
        f'operator.zenoh.listen=["{inst.endpoint(inst.operator_port)}"]',
        f'operator.key_prefix="{inst.key_prefix}"',
    ]
    daemon = [
        *RIG,
        "run",
        "--instance",
        inst.instance,
        *[a for o in daemon_overrides for a in ("--set", o)],
        "--set",
        f'recorder.directory="{rec_dir}"',
        "--set",
        'recorder.default_tag="demo"',
        *rt,
        *(["--set", "loop.cpu_affinity=[1]"] if two else []),
    ]
    return ChildCommands(tuple(plant), tuple(daemon), tuple(daemon_overrides))


def check_own_daemon(status: Mapping[str, Any], pid: int, instance: str, where: str) -> None:
    """RigError unless the daemon's ``status`` reports process ``pid`` and ``instance``:
    the daemon answering on ``where`` is then not the demo's child."""
    proc = status.get("process")
    got_pid = proc.get("pid") if isinstance(proc, Mapping) else None
    got_id = proc.get("instance") if isinstance(proc, Mapping) else None
    if got_pid != pid or got_id != instance:
        raise RigError(
            f"the daemon answering on {where} is not the one this demo started (it reports "
            f"pid {got_pid}, instance {got_id!r}; the demo's daemon is pid {pid}, instance "
            f"{instance!r}): refusing to drive it"
        )


def _plant_recording(log: Path) -> Path | None:
    """The recording ``rig plant`` named in its output ``log`` (None if none)."""
    from roller_rig.rig.sim.simulator import RECORDING_LINE

    try:
        text = log.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(RECORDING_LINE):
            return Path(line[len(RECORDING_LINE) :].strip())
    return None


def _last_line(log: Path, contains: str = "") -> str:
    """The last non-empty line of ``log`` (containing ``contains``); "" if none."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for line in reversed(lines):
        if line.strip() and contains in line:
            return line.strip()
    return ""


def _spawn(args: tuple[str, ...], log: IO[str]) -> subprocess.Popen[str]:
    # own process group: a Ctrl-C in the terminal goes to the demo, which stops both
    return subprocess.Popen(
        list(args), stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )


def _exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with status {rc}"


class Children:
    """The demo's child processes, each watched by a thread blocked in ``wait()``: the
    first exit sets :attr:`exited` at once, and every wait of the demo
    (:meth:`sleep`, :meth:`check`) raises RigError naming that child."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.exited = threading.Event()
        self.stopping = False
        """Set when the demo stops its children itself (their exits are then expected)."""
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self._first: tuple[str, int, float] | None = None
        self._t0 = time.monotonic()
        self._lock = threading.Lock()

    def add(self, name: str, proc: subprocess.Popen[str]) -> None:
        """Watch ``proc`` (``name``: "plant" or "daemon", also its log's name)."""
        self.procs[name] = proc
        threading.Thread(
            target=self._watch, args=(name, proc), name=f"demo-watch-{name}", daemon=True
        ).start()

    def _watch(self, name: str, proc: subprocess.Popen[str]) -> None:
        rc = proc.wait()
        with self._lock:
            if self._first is None:
                self._first = (name, rc, time.monotonic())
        self.exited.set()

    def why(self) -> str:
        """What the first child to exit did ("" while none did)."""
        with self._lock:
            first = self._first
        if first is None:
            return ""
        name, rc, t = first
        log = self.out_dir / f"{name}.log"
        last = _last_line(log)
        title = "plant simulator" if name == "plant" else "daemon"
        return (
            f"the {title} (pid {self.procs[name].pid}) {_exit_text(rc)} "
            f"{t - self._t0:.1f} s after the demo started it"
            + (f"; its last output: {last!r}" if last else "; no output")
            + f"; see {log}"
        )

    def check(self) -> None:
        """RigError if a child has exited (and the demo is not stopping them)."""
        if self.exited.is_set() and not self.stopping:
            raise RigError(self.why())

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` [s]; RigError as soon as a child exits."""
        if self.exited.wait(max(0.0, seconds)):
            self.check()

    def stop(self, say: Callable[[str], None]) -> dict[str, int]:
        """Stop the children: SIGTERM to the daemon (it stops its loop with zero torque,
        then finishes its recording), and to the plant simulator once the daemon has
        exited or after 1 s (on a loaded machine the plant's loop would otherwise hold
        the CPU the daemon's recording writer needs); a child still running
        STOP_TIMEOUT_S after its SIGTERM is killed. Returns name -> exit status."""
        self.stopping = True
        order = [n for n in ("daemon", "plant") if n in self.procs]
        codes: dict[str, int] = {}
        for i, name in enumerate(order):
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            if i == 0 and len(order) > 1:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=1.0)
        for name in order:
            proc = self.procs[name]
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                say(
                    f"demo: the {name} did not stop within {STOP_TIMEOUT_S:g} s after "
                    "SIGTERM: killing it"
                )
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
            codes[name] = proc.returncode
        return codes


class _Progress:
    """Newest telemetry from the daemon (written by zenoh's thread, read by the demo)."""

    def __init__(self) -> None:
        self.latest: dict[str, Any] = {}
        self.transitions: list[str] = []
        self._lock = threading.Lock()

    def on_state(self, doc: dict[str, Any]) -> None:
        with self._lock:
            self.latest = doc

    def on_transition(self, doc: dict[str, Any]) -> None:
        with self._lock:
            self.transitions.append(
                f"{doc.get('from_state', '?')} -> {doc.get('to_state', '?')}: "
                f"{doc.get('reason', '')}"
            )

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return dict(self.latest)


class _Faulted(RigError):
    """The rig went to FAULT during a phase of the scenario."""

    def __init__(self, phase: str, fault: str) -> None:
        super().__init__(f"the rig went to FAULT during '{phase}': {fault}; torque is zero")
        self.phase = phase
        self.fault = fault


def fault_source(fault: str, children: Children, plant_log: Path, since: int) -> str:
    """Which child a watchdog ``fault`` of the daemon points at, with what the plant
    simulator printed about its own timing after byte ``since`` of ``plant_log``."""
    d = children.procs.get("daemon")
    p = children.procs.get("plant")
    dpid = d.pid if d is not None else "?"
    ppid = p.pid if p is not None else "?"
    if "loop overruns" in fault:
        return f"from the daemon (pid {dpid}): its own control loop overran"
    said = ""
    try:
        with plant_log.open(errors="replace") as f:
            f.seek(since)
            lines = [ln.strip() for ln in f if "warning" in ln]
        if lines:
            said = f"; the plant simulator said: {lines[-1]!r}"
    except OSError:
        pass
    if any(k in fault for k in ("laser", "plant heartbeat", "converter", "end-to-end")):
        return (
            f"from the plant simulator (pid {ppid}): its frames reached the daemon "
            f"(pid {dpid}) late, out of sequence or not at all{said}"
        )
    if "bus-off" in fault:
        return f"from the bus: the daemon (pid {dpid}) saw a bus-off{said}"
    return (
        f"from the closed loop: the daemon (pid {dpid}) measured the plant simulator "
        f"(pid {ppid}) outside its limits{said}"
    )


def run_demo(
    out_dir: Path,
    scenario: DemoScenario,
    transport: str = "auto",
    say: Callable[[str], None] = print,
    ports: DemoPorts = DemoPorts(),
) -> DemoResult:
    """Run the main job on an instance of its own (see the module's docstring); returns
    what it produced. Raises RigError on failure, before starting anything when a port
    it was given is taken."""
    from roller_rig.rig.daemon.client import OperatorClient
    from roller_rig.rig.daemon.config import load_rig_config
    from roller_rig.rig.tools.keys import keys_for_run

    if transport == "auto":
        transport = "vcan" if vcan_available() else "zenoh"
    if transport not in ("zenoh", "vcan"):
        raise RigError(f"unknown transport {transport!r}; use auto, zenoh or vcan")
    if transport == "vcan" and not vcan_available():
        raise RigError("transport vcan: no SocketCAN interface vcan0 is up on this machine")
    inst = claim_instance(ports, transport)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec_dir = out_dir / "recordings"
    keys = keys_for_run(out_dir)  # the sessions are mTLS: the children read $ROLLER_RIG_KEYS
    cmds = child_commands(inst, scenario, transport, rec_dir)
    cfg = load_rig_config(None, cmds.daemon_overrides)
    where = f"{inst.endpoint(inst.operator_port)} (keys {inst.key_prefix}/...)"
    progress = _Progress()
    plant_log_path = out_dir / "plant.log"
    plant_log = plant_log_path.open("w")
    daemon_log = (out_dir / "daemon.log").open("w")
    say(
        f"demo: bus on {transport}"
        + (
            " (SocketCAN vcan0)"
            if transport == "vcan"
            else f" (zenoh on {inst.endpoint(inst.bus_port)}, channel {inst.bus_channel})"
        )
        + f", roller at v_R = {scenario.v_R:g} m/s; instance {inst.instance}: operator on "
        f"{where}, plant commands on {inst.endpoint(inst.plant_port)}; logs in {out_dir}/; "
        f"zenoh sessions mTLS with the keys in {keys}/"
    )
    children = Children(out_dir)
    plant = _spawn(cmds.plant, plant_log)
    children.add("plant", plant)
    say(f"demo: plant simulator started (pid {plant.pid}): {' '.join(cmds.plant[2:])}")
    daemon = _spawn(cmds.daemon, daemon_log)
    children.add("daemon", daemon)
    say(f"demo: rig daemon started (pid {daemon.pid}): {' '.join(cmds.daemon[2:])}")
    client: OperatorClient | None = None
    recording: Path | None = None
    t0 = time.monotonic()
    failure: RigError | None = None
    faulted: list[FaultedRun] = []
    since_ns = 0
    try:
        client = OperatorClient(cfg.operator)
        subs = [
            client.subscribe("telemetry/state", progress.on_state),
            client.subscribe("events/transition", progress.on_transition),
        ]
        deadline = t0 + scenario.ready_timeout_s
        while True:
            children.check()
            try:
                client.wait_for_daemon(0.5)
                break
            except OperationError as exc:
                if time.monotonic() > deadline:
                    raise RigError(f"{exc}; see {out_dir}/daemon.log") from exc
        say(f"demo: daemon answering after {time.monotonic() - t0:.1f} s")

        def ask(call: Callable[[], dict[str, Any]], what: str) -> dict[str, Any]:
            children.check()
            try:
                return call()
            except OperationError as exc:
                # a child that died meanwhile is the reason, not the missing answer
                children.exited.wait(0.5)
                children.check()
                raise RigError(f"{what}: {exc}") from exc

        def own_status() -> dict[str, Any]:
            assert client is not None
            c = client
            st = ask(lambda: c.status(1.0), "status")
            check_own_daemon(st, daemon.pid, inst.instance, where)
            return st

        def hold(seconds: float, phase: str, running: bool = False) -> None:
            end = time.monotonic() + seconds
            while True:
                doc = progress.snapshot()
                if running and doc.get("state") == "FAULT":
                    raise _Faulted(phase, str(doc.get("fault")))
                if doc:
                    say(_line(doc, phase))
                if time.monotonic() >= end:
                    return
                children.sleep(min(0.25, max(0.0, end - time.monotonic())))

        def wait_state(want: str, timeout: float) -> None:
            end = time.monotonic() + timeout
            while progress.snapshot().get("state") != want:
                if progress.snapshot().get("state") == "FAULT":
                    raise RigError(
                        f"the daemon is in FAULT: {progress.snapshot().get('fault')}; "
                        f"see {out_dir}/daemon.log"
                    )
                if time.monotonic() > end:
                    why = ""
                    try:
                        st = own_status()
                        why = "; ".join(
                            filter(
                                None,
                                [
                                    st.get("telemetry", {}).get("fault", ""),
                                    *st.get("loop_warnings", []),
                                ],
                            )
                        )
                    except OperationError:
                        pass
                    raise RigError(
                        f"the daemon did not reach {want} within {timeout:g} s "
                        f"(state {progress.snapshot().get('state')}"
                        + (f": {why}" if why else "")
                        + f"); see {out_dir}/daemon.log"
                    )
                hold(0.25, f"wait {want}")

        def command(name: str, args: dict[str, Any] | None = None, must: bool = True) -> None:
            assert client is not None
            c = client
            ans = ask(lambda: c.command(name, args, wait_s=1.0), name)
            say(
                f"demo: {name} {args or ''} -> "
                f"{'accepted' if ans.get('accepted') else 'refused'}: {ans.get('reason', '')}"
            )
            if must and not ans.get("accepted"):
                if ans.get("state") == "FAULT":
                    # a watchdog faulted the rig before the command (telemetry lags)
                    raise _Faulted(name, str(ans.get("reason")))
                raise RigError(f"the daemon refused {name}: {ans.get('reason')}")

        status = own_status()
        say(
            f"demo: the daemon answering is the demo's own (pid {daemon.pid}, instance "
            f"{inst.instance})"
        )
        rec = status.get("recorder", {})
        if rec.get("path"):
            recording = Path(rec["path"])

        def reset_until_ready(first_timeout: float) -> None:
            # As an operator would: a fault (a watchdog that tripped while the two
            # processes came up, or during a faulted run) is shown and reset, again every
            # 1.5 s while it persists: the E2E and overrun watchdogs count over a
            # 1000-cycle window, so a reset within 1 s of the cause faults again.
            try:
                wait_state("READY", first_timeout)
                return
            except RigError:
                children.check()
                if progress.snapshot().get("state") != "FAULT":
                    raise
            for _ in range(6):
                say(
                    f"demo: the daemon is in FAULT ({progress.snapshot().get('fault', '')}); "
                    "resetting it"
                )
                command("reset", must=False)
                end = time.monotonic() + 1.5
                while time.monotonic() < end:
                    if progress.snapshot().get("state") == "READY":
                        return
                    hold(0.25, "reset")
            raise RigError(
                f"the daemon stays in FAULT after 6 resets: {progress.snapshot().get('fault')}; "
                f"see {out_dir}/daemon.log"
            )

        reset_until_ready(scenario.ready_timeout_s)
        # The scenario. On this kind of machine both processes are sometimes held off
        # their CPUs for several ms at once (the hypervisor); the daemon's watchdogs then
        # fault the rig, as they must. The demo says which run faulted, why and which
        # child the fault points at, resets the fault like an operator, and runs the
        # scenario again, up to `attempts` times; the summary and the settling time are
        # those of the run that completed.
        steps: tuple[tuple[str, Callable[[], None]], ...] = (
            ("enable", lambda: command("enable")),
            ("running", lambda: hold(scenario.settle_s, "running", running=True)),
            ("ref step", lambda: command("ref", {"y": scenario.step_y, "bridge": "both"})),
            ("step", lambda: hold(scenario.hold_s, "step", running=True)),
            ("ref back", lambda: command("ref", {"y": 0.0, "bridge": "both"})),
            ("step back", lambda: hold(scenario.back_s, "step back", running=True)),
            ("disable", lambda: command("disable")),
            ("disabled", lambda: hold(0.3, "disabled")),
        )
        for attempt in range(1, scenario.attempts + 1):
            since_ns = time.monotonic_ns()
            plant_log.flush()
            plant_pos = plant_log_path.stat().st_size
            phase = "status"
            try:
                own_status()
                for name, step in steps:
                    phase = name
                    step()
                break
            except RigError as exc:
                children.check()
                state = progress.snapshot()
                in_fault = isinstance(exc, _Faulted) or state.get("state") == "FAULT"
                if not in_fault or attempt == scenario.attempts:
                    raise
                fault = str(state.get("fault") or (exc.fault if isinstance(exc, _Faulted) else exc))
                run = FaultedRun(
                    attempt,
                    scenario.attempts,
                    exc.phase if isinstance(exc, _Faulted) else phase,
                    fault,
                    fault_source(fault, children, plant_log_path, plant_pos),
                )
                faulted.append(run)
                say(f"demo: {run}; resetting and running the scenario again")
                command("ref", {"y": 0.0, "bridge": "both"})
                reset_until_ready(5.0)
        # the daemon stops its loop, then closes the recording, on SIGTERM (below)
        for s in subs:
            s.undeclare()
    except RigError as exc:
        failure = exc
        say(f"demo: stopping: {exc}")
    finally:
        if client is not None:
            client.close()
        codes = children.stop(say)
        plant_log.close()
        daemon_log.close()
        say(
            f"demo: daemon {_exit_text(codes['daemon'])}, plant simulator "
            f"{_exit_text(codes['plant'])}"
        )
        stop_line = _last_line(out_dir / "daemon.log", "stop took")
        if stop_line:
            say(f"demo: daemon: {stop_line}")
        if recording is not None and _last_line(out_dir / "daemon.log", "recording not finished"):
            _await_recording(recording, say)
    plant_rec = _plant_recording(plant_log_path)
    if failure is not None:
        # leave the plot of what was recorded: it shows where the run went wrong
        if recording is not None and recording.exists():
            try:
                _summarise(
                    recording, plant_rec, out_dir, scenario, tuple(progress.transitions), say
                )
            except (RigError, ValueError, KeyError) as exc:
                say(f"demo: no plot of the failed run: {exc}")
                if plant_rec is not None:
                    say(f"demo: plant simulator's recording {plant_rec}")
        elif plant_rec is not None:
            say(f"demo: plant simulator's recording {plant_rec}")
        raise failure
    result = _summarise(
        recording, plant_rec, out_dir, scenario, tuple(progress.transitions), say, since_ns
    )
    if faulted:
        say(
            f"demo: passed on run {len(faulted) + 1} of {scenario.attempts}; earlier runs "
            "ended in FAULT: " + "; ".join(map(str, faulted))
        )
    return dataclasses.replace(result, faulted_attempts=tuple(map(str, faulted)))


def _await_recording(path: Path, say: Callable[[str], None]) -> None:
    """Wait (at most WRITER_WAIT_S) for the recording's writer process, which outlives a
    daemon that stopped waiting for it, to finish the file."""
    from roller_rig.rig.recording.reader import read_info

    say(
        f"demo: the daemon exited before its recording writer finished {path}; waiting "
        f"up to {WRITER_WAIT_S:g} s for the writer process to end the file"
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < WRITER_WAIT_S:
        try:
            if read_info(path).complete:
                say(f"demo: {path.name} finished {time.monotonic() - t0:.1f} s later")
                return
        except (RigError, OSError, ValueError):
            pass  # not readable yet
        time.sleep(1.0)
    say(f"demo: {path.name} still not finished after {WRITER_WAIT_S:g} s; plotting what it has")


def _line(doc: dict[str, Any], phase: str) -> str:
    def mm(k: str) -> str:
        v = doc.get(k)
        return "   --   " if v is None else f"{v * 1e3:+7.3f}"

    return (
        f"[{phase:<12}] {doc.get('state', '?'):<9} y_ref {mm('y_ref_f')} mm  "
        f"y_f {mm('y_f')} mm  y_r {mm('y_r')} mm  "
        f"tau_f {doc.get('tau_f', 0.0):+6.2f}  tau_r {doc.get('tau_r', 0.0):+6.2f} N m  "
        f"limit {doc.get('torque_limit_Nm', 0.0):4.1f}"
    )


def _summarise(
    recording: Path | None,
    plant_rec: Path | None,
    out_dir: Path,
    scenario: DemoScenario,
    transitions: tuple[str, ...],
    say: Callable[[str], None],
    since_ns: int = 0,
) -> DemoResult:
    """Plot the recording and find the settling time of the step made at or after
    ``since_ns`` (``time.monotonic_ns``, the clock of the daemon's log times)."""
    import numpy as np

    from roller_rig.rig.daemon.channels import Laser, Reference, Torque
    from roller_rig.rig.recording.reader import load_topic

    if recording is None or not recording.exists():
        raise RigError("the daemon reported no recording; nothing to plot")
    laser = load_topic(recording, Laser.topic)
    ref = load_topic(recording, Reference.topic)
    tau = load_topic(recording, Torque.topic)
    y_f, y_r = laser[Laser.y_f.name], laser[Laser.y_r.name]
    y_ref_f = ref[Reference.y_ref_f.name]
    tau_f, tau_r = tau[Torque.tau_f.name], tau[Torque.tau_r.name]
    torque_limit = tau[Torque.torque_limit.name]
    t0 = int(laser["t_ns"][0])
    t = (laser["t_ns"] - t0) * 1e-9
    tr = (ref["t_ns"] - t0) * 1e-9
    tt = (tau["t_ns"] - t0) * 1e-9
    # settling after the step: from the first cycle at the full reference
    settling: float | None = None
    at_step = np.nonzero(
        (np.abs(y_ref_f - scenario.step_y) < 1e-9) & (ref["t_ns"] >= since_ns)
    )[0]
    if at_step.size:
        t_step = float(tr[at_step[0]])
        t_back = float(tr[at_step[-1]])
        win = (t >= t_step) & (t <= t_back)
        err = np.maximum(
            np.abs(y_f[win] - scenario.step_y), np.abs(y_r[win] - scenario.step_y)
        )
        outside = np.nonzero(err > 0.05 * scenario.step_y)[0]
        tw = t[win]
        if outside.size == 0:
            settling = 0.0
        elif outside[-1] < tw.size - 1:
            settling = float(tw[outside[-1] + 1] - t_step)
    max_tau = float(np.nanmax(np.abs(np.r_[tau_f, tau_r])))
    plot = out_dir / "demo.png"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ay, at) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    ay.plot(tr, y_ref_f * 1e3, "k--", lw=1.2, label="y_ref (after slew limit)")
    ay.plot(t, y_f * 1e3, label=f"{Laser.y_f.name} measured")
    ay.plot(t, y_r * 1e3, label=f"{Laser.y_r.name} measured")
    at.plot(tt, tau_f, label=Torque.tau_f.name)
    at.plot(tt, tau_r, label=Torque.tau_r.name)
    at.plot(tt, torque_limit, "grey", ls="--", lw=0.8, label="safety torque limit")
    ay.set_ylabel("lateral displacement [mm]")
    at.set_ylabel("torque command [N m]")
    at.set_xlabel("t [s] since the recording started")
    ay.set_title(
        f"Main job: daemon and plant simulator, v_R = {scenario.v_R:g} m/s ({recording.name})"
    )
    for a in (ay, at):
        a.grid(True, lw=0.3)
        a.legend(fontsize=8)
    fig.savefig(plot, dpi=110)
    plt.close(fig)
    for tx in transitions:
        say(f"demo: transition {tx}")
    say(
        "demo: step settled within 5 % after "
        + (f"{settling:.3f} s" if settling is not None else "(did not settle)")
        + f"; largest torque {max_tau:.2f} N m"
    )
    say(f"demo: daemon's recording {recording} (`rig log info {recording}`), plot {plot}")
    if plant_rec is not None and plant_rec.exists():
        say(f"demo: plant simulator's recording {plant_rec} (`rig log info {plant_rec}`)")
    else:
        say(f"demo: the plant simulator reported no recording; see {out_dir}/plant.log")
        plant_rec = None
    return DemoResult(
        recording=recording,
        plot=plot,
        transitions=transitions,
        settling_s=settling,
        max_tau=max_tau,
        plant_recording=plant_rec,
    )
