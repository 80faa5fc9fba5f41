"""`rig plant`: run the plant simulator in real time behind the rig's CAN protocol."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

NAME = "plant"
HELP = "run the nonlinear plant model in real time on the rig's CAN protocol (simulated rig)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="plant-simulator TOML file (default config/plant-sim.toml)",
    )
    parser.add_argument(
        "--bus",
        type=Path,
        default=None,
        help="bus TOML file with a [bus] table (default config/bus.toml)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a key of [plant_sim], [loop], [bus], [files] or "
        "[recorder] (repeatable), e.g. plant_sim.roller.v_R=4.0, "
        "recorder.directory='\"/tmp/rec\"'",
    )
    parser.add_argument(
        "--no-record",
        action="store_true",
        help="do not record (the same as --set recorder.enabled=false)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of loop time (default: until SIGINT/SIGTERM)",
    )
    parser.add_argument(
        "--faults",
        type=Path,
        default=None,
        metavar="SCENARIO.toml",
        help="fault scenario: [[fault]] tables with at, fault, duration, frame",
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="print only the recording's file, warnings and the final summary",
    )


def _report(sim: Any, last: dict[str, int], quiet: bool) -> None:
    """Print new fault events, the plant's own faults (second controller, diverged
    model; also with --quiet), refused commands, lost real time and loop warnings."""
    from roller_rig.rig.runtime.stats import check_warnings

    events = list(sim.events)
    n_ev = sim.n_events
    for t, text in events[len(events) - min(len(events), n_ev - last["events"]) :]:
        if not quiet:
            print(f"plant: t={t:.3f} s fault {text}", flush=True)
    last["events"] = n_ev
    alarms = list(sim.alarms)
    n_al = sim.n_alarms
    for text in alarms[len(alarms) - min(len(alarms), n_al - last["alarms"]) :]:
        print(f"warning: plant: {text}", file=sys.stderr, flush=True)
    last["alarms"] = n_al
    errors = list(sim.command_errors)
    n_err = sim.n_command_errors
    for text in errors[len(errors) - min(len(errors), n_err - last["errors"]) :]:
        print(f"warning: refused {text}", file=sys.stderr, flush=True)
    last["errors"] = n_err
    lost = sim.lost_periods
    if lost > last["lost"]:
        new = lost - last["lost"]
        print(
            f"warning: plant cannot keep real time: {new} period(s) "
            f"({new * sim.period * 1e3:.1f} ms) lost since the last report, "
            f"{lost} in total ({sim.overruns} overruns); simulated time "
            f"{sim.sim_time:.3f} s lags the loop by {lost * sim.period:.3f} s",
            file=sys.stderr,
            flush=True,
        )
    last["lost"] = lost
    rec = sim.recorder.status()
    if rec.state == "failed" and not last["rec_failed"]:
        print(f"warning: plant recording failed: {rec.error}", file=sys.stderr, flush=True)
        last["rec_failed"] = 1
    if sim.stats.cycles >= 2:
        cfg = sim.setup.loop
        for w in check_warnings(sim.stats.summary(), cfg.warn_lateness_p99_s, cfg.warn_overruns):
            print(f"warning: plant loop: {w}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.runtime.rt import ThreadRaiser, set_helper_rt
    from roller_rig.rig.sim.faults import fault_key, load_scenario
    from roller_rig.rig.sim.simulator import RECORDING_LINE, PlantSimulator, load_setup

    overrides = [*args.set, *(["recorder.enabled=false"] if args.no_record else [])]
    setup = load_setup(args.config, overrides, args.bus)
    if args.duration is not None and not args.duration > 0.0:
        from roller_rig.rig.errors import ConfigError

        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    scenario = load_scenario(args.faults) if args.faults is not None else ()
    sim = PlantSimulator(setup, scenario=scenario)
    bus = setup.bus
    sim.open()
    outcome: dict[str, Any] = {}

    def loop_thread() -> None:
        try:
            outcome["result"] = sim.run(duration_s=args.duration)
        except BaseException as exc:  # re-raised in the main thread
            outcome["error"] = exc

    def on_signal(signum: int, frame: FrameType | None) -> None:
        sim.request_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    thread = threading.Thread(target=loop_thread, name="plant-loop")
    try:
        if not args.quiet:
            cmd = (
                f"commands on {fault_key(bus.channel)} via {list(setup.sim.command.zenoh.listen)}"
                if setup.sim.command.enabled
                else "fault port off"
            )
            speed = (
                f"{sim.levels[0]:g}"
                if len(sim.levels) == 1
                else (f"{sim.levels[0]:g} -> {sim.levels[-1]:g} in {setup.sim.roller.ramp_s:g} s")
            )
            print(
                f"plant: {sim.params.name}, v_R {speed} m/s, {setup.loop.rate_hz:g} Hz, "
                f"bus {bus.interface}:{bus.channel}, {len(scenario)} scheduled fault(s), "
                f"{cmd}",
                flush=True,
            )
        rec = sim.recorder.status()
        if rec.state == "recording":
            print(f"{RECORDING_LINE}{rec.path}", flush=True)
        elif sim.recorder_start_error:
            print(
                f"warning: plant recording not started: {sim.recorder_start_error}",
                file=sys.stderr,
                flush=True,
            )
        elif not args.quiet:
            print("plant: recording off", flush=True)
        thread.start()
        last = {"events": 0, "errors": 0, "alarms": 0, "lost": 0, "rec_failed": 0}
        shown_rt = False
        raiser = ThreadRaiser(setup.loop)
        helper = set_helper_rt(setup.loop, "main thread")
        if helper is not None and (not helper.ok or not args.quiet):
            print(f"plant: {helper}", flush=True)
        next_report = time.monotonic() + setup.sim.report_interval_s
        while thread.is_alive():
            thread.join(min(0.1, setup.sim.report_interval_s))
            for r in raiser.poll():
                if not r.ok or not args.quiet:
                    print(f"plant: {r}", flush=True)
            if time.monotonic() < next_report and thread.is_alive():
                continue
            next_report += setup.sim.report_interval_s
            if not shown_rt and sim.loop is not None and sim.loop.running:
                for r in (*sim.loop.rt_results, *sim.recorder.ship_rt_results):
                    if not r.ok or not args.quiet:
                        print(f"plant: {r}", flush=True)
                shown_rt = True
            _report(sim, last, args.quiet)
    finally:
        sim.request_stop()
        thread.join()
        sim.close()
        for s, h in old.items():
            signal.signal(s, h)
    if "error" in outcome:
        raise outcome["error"]
    st = sim.status()
    res = outcome.get("result")
    summ = res.summary if res is not None else None
    timing = ""
    if summ is not None:
        timing = (
            f"; lateness p50/p99/max {summ.lateness_p50_s * 1e6:.0f}/"
            f"{summ.lateness_p99_s * 1e6:.0f}/{summ.lateness_max_s * 1e6:.0f} us"
        )
    print(
        f"plant: stopped after {st.cycles} cycles, simulated {st.sim_time:.3f} s, "
        f"{st.overruns} overrun(s), {st.lost_periods} period(s) lost "
        f"({st.lost_time_s * 1e3:.1f} ms), {st.torque_frames} torque frames, "
        f"{st.asymmetric_cycles} asymmetric, {st.faults_applied} fault(s) applied{timing}"
        f"{'; plant FAULT: ' + st.fault if st.fault else ''}",
        flush=True,
    )
    rec = st.recorder
    if rec.path:
        print(
            f"plant: recording {rec.state}: {rec.path} ({rec.written} messages, "
            f"{rec.dropped} dropped){': ' + rec.error if rec.error else ''}",
            flush=True,
        )
    return 0
