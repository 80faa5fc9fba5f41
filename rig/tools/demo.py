"""The main job: the plant simulator and the daemon as two processes, a demo scenario.

:func:`run_demo` starts ``rig plant`` and ``rig run`` as separate processes (the bus on
zenoh over loopback by default, on SocketCAN vcan0 when the machine has it), drives
the scenario through the operator interface exactly as an operator would (enable, step
the lateral reference, hold, step back, disable), prints progress and state in the
terminal, stops both processes, and plots the run from the daemon's MCAP recording.
Both processes record into the same directory (``<out>/recordings``): the daemon's file
is tagged ``demo``, the plant simulator's ``plant``; the summary names both.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from roller_rig.rig.errors import OperationError, RigError

RIG = [sys.executable, "-m", "roller_rig.rig.cli"]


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
    """Why each earlier run of the scenario ended in FAULT (empty: the first run passed)."""


def vcan_available() -> bool:
    """True when a SocketCAN interface vcan0 exists and is up."""
    p = Path("/sys/class/net/vcan0/operstate")
    return p.exists() and p.read_text().strip() in ("up", "unknown")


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


def _spawn(args: list[str], log: IO[str]) -> subprocess.Popen[str]:
    # own process group: a Ctrl-C in the terminal goes to the demo, which stops both
    return subprocess.Popen(
        args, stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )


def _stop(proc: subprocess.Popen[str], name: str, say: Callable[[str], None]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            say(f"{name} did not stop within 15 s after SIGTERM: killing it")
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)
    return proc.returncode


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


def run_demo(
    out_dir: Path,
    scenario: DemoScenario,
    transport: str = "auto",
    say: Callable[[str], None] = print,
) -> DemoResult:
    """Run the main job; returns what it produced. Raises RigError on failure."""
    from roller_rig.rig.daemon.client import OperatorClient
    from roller_rig.rig.daemon.config import load_rig_config
    from roller_rig.rig.tools.keys import keys_for_run

    if transport == "auto":
        transport = "vcan" if vcan_available() else "zenoh"
    if transport not in ("zenoh", "vcan"):
        raise RigError(f"unknown transport {transport!r}; use auto, zenoh or vcan")
    if transport == "vcan" and not vcan_available():
        raise RigError("transport vcan: no SocketCAN interface vcan0 is up on this machine")
    out_dir.mkdir(parents=True, exist_ok=True)
    bus_overrides = (
        ['bus.interface="socketcan"', 'bus.channel="vcan0"'] if transport == "vcan" else []
    )
    bus_set = [a for o in bus_overrides for a in ("--set", o)]
    rec_dir = out_dir / "recordings"
    # The plant's loop on one core, the daemon's on the other (issue 5: "with the plant
    # simulator on the other core"), where the machine has two; both loop threads
    # under SCHED_FIFO where the operating system allows it (root, or RLIMIT_RTPRIO as
    # deploy/rig-daemon.service sets): on a shared 2-core machine a normal-priority loop
    # thread is preempted by its own and the other process's helper threads. Where it
    # is refused, the processes say so (in their logs) and run without it.
    rt = (
        ["--set", f"loop.sched_fifo_priority={scenario.rt_priority}"]
        if scenario.rt_priority
        else []
    )
    two = (os.cpu_count() or 1) >= 2
    # the plant records next to the daemon (its own tag, "plant", from config/plant-sim.toml)
    plant_cmd = [
        *RIG,
        "plant",
        "--quiet",
        *bus_set,
        "--set",
        f"plant_sim.roller.v_R={scenario.v_R}",
        "--set",
        f'recorder.directory="{rec_dir}"',
        *rt,
        *(["--set", "loop.cpu_affinity=[0]"] if two else []),
    ]
    daemon_cmd = [
        *RIG,
        "run",
        *bus_set,
        "--set",
        f'recorder.directory="{rec_dir}"',
        "--set",
        'recorder.default_tag="demo"',
        *rt,
        *(["--set", "loop.cpu_affinity=[1]"] if two else []),
    ]
    keys = keys_for_run(out_dir)  # the sessions are mTLS: the children read $ROLLER_RIG_KEYS
    cfg = load_rig_config(None, bus_overrides)
    progress = _Progress()
    plant_log = (out_dir / "plant.log").open("w")
    daemon_log = (out_dir / "daemon.log").open("w")
    say(
        f"demo: bus on {transport}"
        + (" (SocketCAN vcan0)" if transport == "vcan" else " (zenoh on loopback)")
        + f", roller at v_R = {scenario.v_R:g} m/s; logs in {out_dir}/; "
        + f"zenoh sessions mTLS with the keys in {keys}/"
    )
    plant = _spawn(plant_cmd, plant_log)
    say(f"demo: plant simulator started (pid {plant.pid}): {' '.join(plant_cmd[2:])}")
    daemon = _spawn(daemon_cmd, daemon_log)
    say(f"demo: rig daemon started (pid {daemon.pid}): {' '.join(daemon_cmd[2:])}")
    client: OperatorClient | None = None
    recording: Path | None = None
    t0 = time.monotonic()
    failure: RigError | None = None
    faulted: list[str] = []
    since_ns = 0
    try:
        client = OperatorClient(cfg.operator)
        subs = [
            client.subscribe("telemetry/state", progress.on_state),
            client.subscribe("events/transition", progress.on_transition),
        ]
        try:
            client.wait_for_daemon(scenario.ready_timeout_s)
        except OperationError as exc:
            raise RigError(f"{exc}; see {out_dir}/daemon.log") from exc
        say(f"demo: daemon answering after {time.monotonic() - t0:.1f} s")

        def hold(seconds: float, phase: str, running: bool = False) -> None:
            end = time.monotonic() + seconds
            while True:
                if running and progress.snapshot().get("state") == "FAULT":
                    raise RigError(
                        f"the rig went to FAULT during '{phase}': "
                        f"{progress.snapshot().get('fault')}; torque is zero"
                    )
                for name, log, proc in (
                    ("plant simulator", "plant", plant),
                    ("daemon", "daemon", daemon),
                ):
                    if proc.poll() is not None:
                        raise RigError(
                            f"the {name} exited with status {proc.returncode}; "
                            f"see {out_dir}/{log}.log"
                        )
                doc = progress.snapshot()
                if doc:
                    say(_line(doc, phase))
                if time.monotonic() >= end:
                    return
                time.sleep(min(0.25, max(0.0, end - time.monotonic())))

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
                        assert client is not None
                        st = client.status()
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

        def command(name: str, args: dict[str, Any] | None = None) -> None:
            assert client is not None
            ans = client.command(name, args)
            say(
                f"demo: {name} {args or ''} -> "
                f"{'accepted' if ans.get('accepted') else 'refused'}: {ans.get('reason', '')}"
            )
            if not ans.get("accepted"):
                raise RigError(f"the daemon refused {name}: {ans.get('reason')}")

        status = client.status()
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
                if progress.snapshot().get("state") != "FAULT":
                    raise
            assert client is not None
            for _ in range(6):
                say(
                    f"demo: the daemon is in FAULT ({progress.snapshot().get('fault', '')}); "
                    "resetting it"
                )
                ans = client.command("reset")
                say(
                    f"demo: reset -> {'accepted' if ans.get('accepted') else 'refused'}: "
                    f"{ans.get('reason', '')}"
                )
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
        # fault the rig, as they must. The demo says so, resets the fault like an
        # operator, and runs the scenario again, up to `attempts` times; the summary and
        # the settling time are those of the run that completed.
        for attempt in range(1, scenario.attempts + 1):
            since_ns = time.monotonic_ns()
            try:
                command("enable")
                hold(scenario.settle_s, "running", running=True)
                command("ref", {"y": scenario.step_y, "bridge": "both"})
                hold(scenario.hold_s, "step", running=True)
                command("ref", {"y": 0.0, "bridge": "both"})
                hold(scenario.back_s, "step back", running=True)
                command("disable")
                hold(0.3, "disabled")
                break
            except RigError as exc:
                if progress.snapshot().get("state") != "FAULT" or attempt == scenario.attempts:
                    raise
                faulted.append(str(exc))
                say(
                    f"demo: run {attempt} of {scenario.attempts} ended in FAULT ({exc}); "
                    "resetting and running the scenario again"
                )
                command("ref", {"y": 0.0, "bridge": "both"})
                reset_until_ready(5.0)
        # the daemon stops its loop, then closes the recording, on SIGTERM (below)
        for s in subs:
            s.undeclare()
    except RigError as exc:
        failure = exc
    finally:
        if client is not None:
            client.close()
        rc_d = _stop(daemon, "daemon", say)
        rc_p = _stop(plant, "plant simulator", say)
        plant_log.close()
        daemon_log.close()
        say(f"demo: daemon exited with {rc_d}, plant simulator with {rc_p}")
    plant_rec = _plant_recording(out_dir / "plant.log")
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
            "ended in FAULT: " + "; ".join(faulted)
        )
    return dataclasses.replace(result, faulted_attempts=tuple(faulted))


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
