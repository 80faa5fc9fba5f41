"""Benchmark of the plant simulator: cost per cycle and overruns at 1 kHz.

Runs :class:`rig.sim.simulator.PlantSimulator` in the project's fixed-rate loop
(:class:`rig.runtime.loop.Loop`, config/plant-sim.toml ``[loop]``, 1 kHz) for ``--duration``
seconds (default 20). A controller-side :class:`drivers.can_rig.RigCanInterface` on the
same bus sends a torque command every cycle (a 2 Hz sine of 2 N m, so the converters and
the creep forces are exercised) and drains the plant's frames: in this process on the
virtual bus (its time is not counted), in a spawned child process with its own 1 kHz
loop over zenoh (``--bus zenoh``, the deployment: two processes on loopback).
The plant's cost per cycle is its read + update + write (model step, sensors, frames),
timed with ``perf_counter_ns`` into a preallocated array; reported as median, p99 and
max, with the per-phase medians, the loop's overruns, skipped deadlines and lateness.
The plant's MCAP recording (on by default in ``rig plant``) is off here unless
``--record DIR`` is given, so the figures stay comparable with the earlier ones.

    .venv/bin/python bench/bench_plant.py                  # virtual bus, 20 s
    .venv/bin/python bench/bench_plant.py --bus zenoh      # controller in a child, zenoh
    .venv/bin/python bench/bench_plant.py --json out/bench_plant.json
    .venv/bin/python bench/bench_plant.py --record /tmp/rec   # with the plant's recording
"""

from __future__ import annotations

import argparse
import array
import json
import math
import multiprocessing
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from roller_rig.drivers.can_rig import RigCanInterface
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.config import from_table
from roller_rig.rig.signals import TorqueCommand
from roller_rig.rig.sim.simulator import PlantSimulator, load_setup


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class TimedCycle:
    """The plant's cycle with each phase timed, plus the controller side around it."""

    def __init__(self, sim: PlantSimulator, ctrl: RigCanInterface | None, n: int) -> None:
        self.sim = sim
        self.ctrl = ctrl
        self.read_ns = array.array("q", bytes(8 * n))
        self.update_ns = array.array("q", bytes(8 * n))
        self.write_ns = array.array("q", bytes(8 * n))
        self.i = 0
        self.n = n

    def read(self, t: float, dt: float) -> None:
        if self.ctrl is not None:  # not timed: the controller's part
            tau = 2.0 * math.sin(2.0 * math.pi * 2.0 * t)
            self.ctrl.write(t, dt, TorqueCommand(tau, -tau))
        t0 = time.perf_counter_ns()
        self.sim.read(t, dt)
        t1 = time.perf_counter_ns()
        if self.i < self.n:
            self.read_ns[self.i] = t1 - t0

    def update(self, t: float, dt: float) -> None:
        t0 = time.perf_counter_ns()
        self.sim.update(t, dt)
        t1 = time.perf_counter_ns()
        if self.i < self.n:
            self.update_ns[self.i] = t1 - t0

    def write(self, t: float, dt: float) -> None:
        t0 = time.perf_counter_ns()
        self.sim.write(t, dt)
        t1 = time.perf_counter_ns()
        if self.i < self.n:
            self.write_ns[self.i] = t1 - t0
            self.i += 1
        if self.ctrl is not None:
            self.ctrl.read(t, dt)  # not timed
        if t >= self.sim._t_end:
            self.sim.request_stop()


class _ControllerCycle:
    """The child's controller side: the torque sine out, the plant's frames in."""

    def __init__(self, ctrl: RigCanInterface) -> None:
        self.ctrl = ctrl

    def read(self, t: float, dt: float) -> None:
        self.ctrl.read(t, dt)

    def update(self, t: float, dt: float) -> None:
        pass

    def write(self, t: float, dt: float) -> None:
        tau = 2.0 * math.sin(2.0 * math.pi * 2.0 * t)
        self.ctrl.write(t, dt, TorqueCommand(tau, -tau))


def _controller_child(table: dict[str, Any], seconds: float, ready: Any, stop: Any) -> None:
    """Child process: the controller side at 1 kHz until ``stop`` or ``seconds``."""
    import threading

    from roller_rig.rig.runtime.loop import Loop
    from roller_rig.rig.runtime.rt import LoopConfig

    ctrl = RigCanInterface(from_table(BusConfig, table, "bench child [bus]"))
    ctrl.configure()
    try:
        ctrl.activate(0.0)
        loop = Loop(
            _ControllerCycle(ctrl),
            LoopConfig(switch_interval_s=1e-4),
            max_cycles=int(seconds * 1000),
        )
        th = threading.Thread(target=loop.run)
        th.start()
        ready.set()
        stop.wait(seconds)
        loop.request_stop()
        th.join()
    finally:
        ctrl.cleanup()  # closes the zenoh session: an open one hangs the process at exit


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of loop time (20)")
    ap.add_argument(
        "--bus",
        choices=("virtual", "zenoh"),
        default="virtual",
        help="transport between the plant and the controller side (virtual)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override config/plant-sim.toml (e.g. loop.sched_fifo_priority=80)",
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record as `rig plant` does, into DIR (default: recording off)",
    )
    args = ap.parse_args(argv)
    import tempfile

    from roller_rig.rig.tools.keys import keys_for_run

    keys_for_run(tempfile.mkdtemp(prefix="rig-bench-"))  # the zenoh sessions are mTLS

    channel = f"bench{uuid.uuid4().hex[:8]}"
    if args.bus == "virtual":
        ctrl_cfg = BusConfig(interface="virtual", channel=channel)
    else:
        ctrl_cfg = from_table(
            BusConfig,
            {
                "interface": "zenoh",
                "channel": channel,
                "zenoh": {"listen": [f"tls/127.0.0.1:{_free_port()}"]},
            },
            "bench [bus]",
        )
    listen = json.dumps(list(ctrl_cfg.zenoh.listen))
    record = (
        ["recorder.enabled=true", f"recorder.directory={json.dumps(str(args.record))}"]
        if args.record is not None
        else ["recorder.enabled=false"]
    )
    setup = load_setup(
        overrides=[
            f'bus.interface="{args.bus}"',
            f'bus.channel="{channel}"',
            f"bus.zenoh.listen={listen}",
            "plant_sim.command.enabled=false",
            *record,
            *args.set,
        ]
    )
    sim = PlantSimulator(setup)
    n = int(args.duration * setup.loop.rate_hz) + 10
    child = None
    ctx = multiprocessing.get_context("spawn")  # zenoh's threads do not survive a fork: spawn
    stop = ctx.Event()
    if args.bus == "virtual":
        ctrl: RigCanInterface | None = RigCanInterface(ctrl_cfg, sim.iface.codec)
        assert ctrl is not None
        ctrl.configure()
        ctrl.activate(0.0)
    else:
        ctrl = None
        ready = ctx.Event()
        table = {
            "interface": "zenoh",
            "channel": channel,
            "zenoh": {"listen": list(ctrl_cfg.zenoh.listen)},
        }
        child = ctx.Process(
            target=_controller_child, args=(table, args.duration + 30.0, ready, stop)
        )
        child.start()
        if not ready.wait(60.0):
            child.kill()
            raise SystemExit("the controller child process did not start")
    cycle = TimedCycle(sim, ctrl, n)
    sim.open()
    try:
        if args.bus == "zenoh":
            time.sleep(1.0)  # let the zenoh link come up before the clock starts
        from roller_rig.rig.runtime.loop import Loop

        sim._t_end = args.duration
        loop = Loop(cycle, setup.loop, stats=sim.stats)
        sim.loop = loop
        res = loop.run()
    finally:
        sim.close()
        if ctrl is not None:
            ctrl.cleanup()
        stop.set()
        if child is not None:
            child.join(20.0)
            if child.is_alive():
                child.kill()
                child.join()
    k = cycle.i
    r = np.frombuffer(cycle.read_ns, dtype=np.int64, count=k) * 1e-3
    u = np.frombuffer(cycle.update_ns, dtype=np.int64, count=k) * 1e-3
    w = np.frombuffer(cycle.write_ns, dtype=np.int64, count=k) * 1e-3
    total = r + u + w
    summ = res.summary
    figures: dict[str, Any] = {
        "bus": args.bus,
        "rate_hz": setup.loop.rate_hz,
        "duration_s": args.duration,
        "cycles": k,
        "cost_median_us": float(np.median(total)),
        "cost_p99_us": float(np.percentile(total, 99)),
        "cost_max_us": float(total.max()),
        "read_median_us": float(np.median(r)),
        "update_median_us": float(np.median(u)),
        "write_median_us": float(np.median(w)),
        "overruns": res.overruns,
        "skipped": res.skipped,
        "plant_lost_periods": sim.lost_periods,
        "lateness_p50_us": summ.lateness_p50_s * 1e6 if summ else float("nan"),
        "lateness_p99_us": summ.lateness_p99_s * 1e6 if summ else float("nan"),
        "lateness_max_us": summ.lateness_max_s * 1e6 if summ else float("nan"),
        "torque_frames": sim.iface.torque_frames,
        "rt": [str(x) for x in res.rt_results],
    }
    print(
        f"plant simulator, {args.bus} bus, {setup.loop.rate_hz:g} Hz, {k} cycles "
        f"({args.duration:g} s)"
    )
    print(
        f"  cost per cycle [us]   median {figures['cost_median_us']:7.1f}   "
        f"p99 {figures['cost_p99_us']:7.1f}   max {figures['cost_max_us']:8.1f}"
    )
    print(
        f"  phase medians [us]    read {figures['read_median_us']:.1f}   update "
        f"{figures['update_median_us']:.1f}   write {figures['write_median_us']:.1f}"
    )
    print(
        f"  overruns {res.overruns}, skipped deadlines {res.skipped} "
        f"(plant counted {sim.lost_periods} lost periods)"
    )
    print(
        f"  lateness [us]         p50 {figures['lateness_p50_us']:.0f}   p99 "
        f"{figures['lateness_p99_us']:.0f}   max {figures['lateness_max_us']:.0f}"
    )
    print(f"  torque frames received {sim.iface.torque_frames}")
    rec = sim.recorder.status()
    figures["recording"] = {"path": rec.path, "written": rec.written, "dropped": rec.dropped}
    if rec.path:
        print(
            f"  recording {rec.state}: {rec.path} ({rec.written} messages, {rec.dropped} dropped)"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
