"""Benchmark: the daemon's control step and the laser-frame-in to torque-frame-out latency.

1. One control step, decode -> controller -> encode, as the daemon does it: the E2E
   check and decode of LASER_F and LASER_R, the cascade step of both bridges, the E2E
   protect and encode of TORQUE_CMD. Median and p99 over single timed steps [us]
   (target 30 us). Also the daemon's whole ``update`` (handoffs, watchdog
   inputs, safety step, controller, recording pushes) and a full read+update+write cycle
   over python-can's virtual bus with recording on, for the loop budget.
2. Latency, with the daemon's real loop at ``--rate`` on its own thread for
   ``--duration`` seconds and a fake plant on a second thread sending laser frames
   every period over the virtual bus (python-can stamps each frame with ``time.time()``
   when it is sent):
   - in-cycle: the newest laser frame read -> the torque frame sent, in one cycle
     (``perf_counter_ns`` stamps in the driver's frame tap);
   - from arrival: the plant's send of that laser frame -> the torque frame sent
     (wall clock), which adds the wait in the receive queue until the next cycle.

    .venv/bin/python bench/bench_daemon.py [--steps 20000] [--duration 10] [--rate 1000]
        [--json FILE]

Figures are medians; the machine is shared, so tails are the neighbours' as much as ours.
"""

from __future__ import annotations

import argparse
import array
import gc
import json
import multiprocessing
import random
import socket
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np

from roller_rig.control.cascade import RESET_STATE, step
from roller_rig.drivers.can_plant import PlantCanInterface, PlantOutputs
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.e2e import E2EReceiver, E2ESender, E2EStatus
from roller_rig.drivers.registry import BusConfig
from roller_rig.rig.daemon.config import load_rig_config
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.signals import LaserMeasurement, LateralReference


def _pct(xs: Any, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q))


def bench_control_step(n: int) -> dict[str, float]:
    """Decode both laser frames, step the controller, encode the torque frame."""
    cfg = load_rig_config(overrides=("bus.interface=\"virtual\"",))
    codec = Codec.from_file(cfg.bus.dbc_path)
    p = cfg.controller
    lf, lr, tq = codec.frame("LASER_F"), codec.frame("LASER_R"), codec.frame("TORQUE_CMD")
    send_f, send_r = E2ESender(lf), E2ESender(lr)
    frames = []
    for k in range(n + 2):
        bf, br = bytearray(lf.length), bytearray(lr.length)
        send_f.encode_into(bf, [0.0, 1e-4 * (k % 7), 1e-5 * (k % 5)])
        send_r.encode_into(br, [0.0, -1e-4 * (k % 3), 2e-5])
        frames.append((bf, br))
    rx_f = E2EReceiver(lf, timeout=0.005)
    rx_r = E2EReceiver(lr, timeout=0.005)
    tx = E2ESender(tq)
    out = bytearray(tq.length)
    tau = [0.0, 0.0, 0.0, 0.0]
    ref = LateralReference(0.002, 0.002)
    s = RESET_STATE
    ok = E2EStatus.OK
    for k in range(2):  # synchronise the receivers
        rx_f.check(frames[k][0], k * 1e-3)
        rx_r.check(frames[k][1], k * 1e-3)
    times = array.array("q", bytes(8 * n))
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(n):
            bf, br = frames[k + 2]
            t = (k + 2) * 1e-3
            t0 = clock()
            if rx_f.check(bf, t) is ok:
                _, _, _, y_f, psi_f = lf.decode(bf)
            if rx_r.check(br, t) is ok:
                _, _, _, y_r, psi_r = lr.decode(br)
            s, o = step(p, s, LaserMeasurement(y_f, psi_f, y_r, psi_r), ref, p.tau_max, True)
            c = o.command
            tau[0] = c.tau_f
            tau[1] = -c.tau_f
            tau[2] = c.tau_r
            tau[3] = -c.tau_r
            tx.encode_into(out, tau)
            times[k] = clock() - t0
    finally:
        gc.enable()
    us = np.frombuffer(times, dtype=np.int64) / 1000.0
    return {"median_us": float(np.median(us)), "p99_us": _pct(us, 99)}


class _Plant:
    """Fake plant: laser frames every period from its own thread (or stepped inline).

    The lasers read with sensor noise (1 um, 10 urad rms), as real ones do: a noise-free
    constant reading is a stuck sensor to the daemon's watchdog (docs/safety.md).
    """

    def __init__(self, iface: PlantCanInterface) -> None:
        self.iface = iface
        self.stop = False
        self.gauss = random.Random(3).gauss

    def outputs(self) -> PlantOutputs:
        g = self.gauss
        return PlantOutputs(
            laser=LaserMeasurement(1e-4 + g(0.0, 1e-6), g(0.0, 1e-5),
                                   -1e-4 + g(0.0, 1e-6), g(0.0, 1e-5)), omega=(-21.7,) * 4,
            tau_act=(0.0,) * 4, conv_state=(2, 2, 2, 2), v_R=2.0, roller_state=2,
            plant_state=1, overruns=0, fault_injection_active=False)

    def step(self, t: float, dt: float) -> None:
        self.iface.read(t, dt)
        self.iface.write(t, dt, self.outputs())

    def run(self, period: float) -> None:
        t0 = time.monotonic()
        k = 0
        while not self.stop:
            t = k * period
            self.iface.read(t, period)
            self.iface.write(t, period, self.outputs())
            k += 1
            wait = t0 + k * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)


def _plant_process(bus: BusConfig, period: float, stop: Any) -> None:
    """The fake plant in its own process (spawned), over the zenoh transport."""
    iface = PlantCanInterface(bus)
    iface.configure()
    iface.activate(0.0)
    plant = _Plant(iface)
    watcher = threading.Thread(target=lambda: (stop.wait(), setattr(plant, "stop", True)),
                               daemon=True)
    watcher.start()
    try:
        plant.run(period)
    finally:
        iface.cleanup()


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port: int = sk.getsockname()[1]
        return port


def bench_cycle(n: int, rec_dir: Path) -> dict[str, float]:
    """The daemon's update() and a whole cycle, plant stepped inline, recording on."""
    channel = f"bench{uuid.uuid4().hex[:8]}"
    cfg = load_rig_config(overrides=(
        "bus.interface=\"virtual\"", f"bus.channel=\"{channel}\"",
        f"recorder.directory=\"{rec_dir}\""))
    plant_if = PlantCanInterface(cfg.bus.for_plant())
    plant_if.configure()
    plant_if.activate(0.0)
    plant = _Plant(plant_if)
    d = Daemon(cfg, sim=plant.step, apply_rt=False)
    d.start(run_loop=False)
    c = d.cycle
    period = cfg.loop.period_s
    upd = array.array("q", bytes(8 * n))
    full = array.array("q", bytes(8 * n))
    clock = time.perf_counter_ns
    try:
        k = 0
        while c.safety_out is None or c.safety_out.state is not State.READY:
            t = k * period
            c.read(t, period)
            c.update(t, period)
            c.write(t, period)
            k += 1
        d.submit(Request.ENABLE)
        d.set_reference(0.002, 0.002)
        gc.collect()
        gc.disable()
        for i in range(n):
            t = (k + i) * period
            plant.step(t, period)
            sim, c.sim = c.sim, None  # time the cycle without the plant's own work
            t0 = clock()
            c.read(t, period)
            t1 = clock()
            c.update(t, period)
            t2 = clock()
            c.write(t, period)
            t3 = clock()
            c.sim = sim
            upd[i] = t2 - t1
            full[i] = t3 - t0
            # keep the recorder's queue from growing without bound between cycles
            if i % 64 == 0:
                gc.enable()
                time.sleep(0)
                gc.disable()
    finally:
        gc.enable()
        d.stop()
        plant_if.cleanup()
    u = np.frombuffer(upd, dtype=np.int64) / 1000.0
    f = np.frombuffer(full, dtype=np.int64) / 1000.0
    return {"update_median_us": float(np.median(u)), "update_p99_us": _pct(u, 99),
            "cycle_median_us": float(np.median(f)), "cycle_p99_us": _pct(f, 99)}


def bench_latency(duration: float, rate: float, rec_dir: Path, transport: str,
                  rt: tuple[str, ...]) -> dict[str, Any]:
    """Real loop thread plus a fake plant (thread on the virtual bus, or a process over
    zenoh); latency laser-in -> torque-out."""
    channel = f"bench{uuid.uuid4().hex[:8]}"
    over = [f"bus.interface=\"{transport}\"", f"bus.channel=\"{channel}\"",
            f"recorder.directory=\"{rec_dir}\"", f"loop.rate_hz={rate}",
            f"controller.f_s={rate}", f"operator.zenoh.listen=[\"tls/127.0.0.1:{_free_port()}\"]",
            *rt]
    if transport == "zenoh":
        over.append(f"bus.zenoh.listen=[\"tls/127.0.0.1:{_free_port()}\"]")
    cfg = load_rig_config(overrides=over)
    plant_if: PlantCanInterface | None = None
    proc: Any = None
    ctx = multiprocessing.get_context("spawn")
    stop_ev = ctx.Event()
    plant: _Plant | None = None
    if transport == "virtual":
        plant_if = PlantCanInterface(cfg.bus.for_plant())
        plant_if.configure()
        plant_if.activate(0.0)
        plant = _Plant(plant_if)
    d = Daemon(cfg, apply_rt=True)
    c = d.cycle
    n_max = int(duration * rate) + 1000
    in_cycle = array.array("q", bytes(8 * n_max))
    arrival = array.array("d", bytes(8 * n_max))
    n = 0
    laser_ids = {0x120, 0x121}
    stash = {"sent_wall": 0.0}

    def tap(msg: can.Message, sent: bool) -> None:
        c.on_frame(msg, sent)
        if not sent and msg.arbitration_id in laser_ids:
            stash["sent_wall"] = msg.timestamp
        elif sent and msg.arbitration_id == 0x100:
            stash["tx_wall"] = time.time()

    d.iface.frame_tap = tap

    class Measured:
        def read(self, t: float, dt: float) -> None:
            stash["sent_wall"] = 0.0
            c.read(t, dt)

        def update(self, t: float, dt: float) -> None:
            c.update(t, dt)

        def write(self, t: float, dt: float) -> None:
            nonlocal n
            c.write(t, dt)
            if c.latency_ns >= 0 and n < n_max:
                in_cycle[n] = c.latency_ns
                arrival[n] = stash["tx_wall"] - stash["sent_wall"]
                n += 1

    d.loop = Loop(Measured(), cfg.loop, stats=d.stats, apply_rt=True)
    plant_thread: threading.Thread | None = None
    if plant is not None:
        plant_thread = threading.Thread(target=plant.run, args=(cfg.loop.period_s,),
                                        daemon=True)
    d.start()
    if plant_thread is not None:
        plant_thread.start()
    else:
        proc = ctx.Process(target=_plant_process,
                           args=(cfg.bus.for_plant(), cfg.loop.period_s, stop_ev))
        proc.start()
    try:
        d.wait_running()
        deadline = time.monotonic() + 15.0
        while d.state() is not State.READY and time.monotonic() < deadline:
            time.sleep(0.01)
        cmd = d.submit(Request.ENABLE)
        d.set_reference(0.001, 0.001)
        time.sleep(duration)
        state = d.state().name
        fault = d.cycle.safety_out.fault if d.cycle.safety_out is not None else ""
        summary = d.stats_summary()
    finally:
        if plant is not None and plant_thread is not None:
            plant.stop = True
            plant_thread.join(2.0)
        stop_ev.set()
        if proc is not None:
            proc.join(10.0)
        d.stop()
        if plant_if is not None:
            plant_if.cleanup()
    ic = np.frombuffer(in_cycle, dtype=np.int64)[:n] / 1000.0
    ar = np.frombuffer(arrival, dtype=np.float64)[:n] * 1e6
    return {
        "cycles_with_laser": n,
        "enable": str(cmd.result),
        "final_state": state,
        "fault": fault,
        "read_mean_us": summary.read_mean_s * 1e6 if summary else float("nan"),
        "update_mean_us": summary.update_mean_s * 1e6 if summary else float("nan"),
        "write_mean_us": summary.write_mean_s * 1e6 if summary else float("nan"),
        "in_cycle_median_us": float(np.median(ic)) if n else float("nan"),
        "in_cycle_p99_us": _pct(ic, 99) if n else float("nan"),
        "from_arrival_median_us": float(np.median(ar)) if n else float("nan"),
        "from_arrival_p99_us": _pct(ar, 99) if n else float("nan"),
        "lateness_p50_us": summary.lateness_p50_s * 1e6 if summary else float("nan"),
        "lateness_p99_us": summary.lateness_p99_s * 1e6 if summary else float("nan"),
        "lateness_max_us": summary.lateness_max_s * 1e6 if summary else float("nan"),
        "overruns_total": summary.overruns_total if summary else -1,
        "rt": [str(r) for r in d.rt_results],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--steps", type=int, default=20000, help="timed control steps")
    ap.add_argument("--duration", type=float, default=10.0, help="latency run [s]")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    ap.add_argument("--transport", choices=("zenoh", "virtual"), default="zenoh",
                    help="latency run: plant in its own process over zenoh (default, as in "
                         "the main job) or a thread on python-can's virtual bus")
    ap.add_argument("--rt", action="store_true",
                    help="latency run with SCHED_FIFO 80, CPU 1 and mlockall (needs the "
                         "limits of deploy/rig-daemon.service)")
    ap.add_argument("--no-record", action="store_true", help="latency run without recording")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="latency run: a config override (repeatable), e.g. "
                         "recorder.writer='\"thread\"'")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    from roller_rig.rig.tools.keys import keys_for_run

    keys_for_run(tempfile.mkdtemp(prefix="rig-bench-"))  # the zenoh sessions are mTLS
    results: dict[str, Any] = {}
    results["control_step"] = s = bench_control_step(args.steps)
    print(f"control step (2 x laser E2E check + decode, cascade, torque E2E + encode): "
          f"median {s['median_us']:.1f} us, p99 {s['p99_us']:.1f} us ({args.steps} steps; "
          f"target 30 us)")
    with tempfile.TemporaryDirectory() as tmp:
        results["cycle"] = c = bench_cycle(min(args.steps, 5000), Path(tmp))
        print(f"daemon update(): median {c['update_median_us']:.1f} us, p99 "
              f"{c['update_p99_us']:.1f} us; read+update+write over the virtual bus, "
              f"recording on: median {c['cycle_median_us']:.1f} us, p99 "
              f"{c['cycle_p99_us']:.1f} us")
        rt: tuple[str, ...] = ("loop.sched_fifo_priority=80", "loop.cpu_affinity=[1]",
                               "loop.mlockall=true") if args.rt else ()
        if args.no_record:
            rt = (*rt, "recorder.enabled=false")
        rt = (*rt, *args.set)
        results["latency"] = lat = bench_latency(args.duration, args.rate, Path(tmp),
                                                 args.transport, rt)
    print(f"latency ({args.transport}, recording {'off' if args.no_record else 'on'}) at "
          f"{args.rate:g} Hz over {args.duration:g} s ({lat['cycles_with_laser']} cycles "
          f"with a laser frame; enable {lat['enable']}; final state {lat['final_state']}"
          f"{' (' + lat['fault'] + ')' if lat['fault'] else ''}):")
    print(f"  laser frame read -> torque frame sent (in one cycle): median "
          f"{lat['in_cycle_median_us']:.1f} us, p99 {lat['in_cycle_p99_us']:.1f} us")
    print(f"  laser frame sent by the plant -> torque frame sent: median "
          f"{lat['from_arrival_median_us']:.1f} us, p99 {lat['from_arrival_p99_us']:.1f} us")
    print(f"  loop lateness p50/p99/max {lat['lateness_p50_us']:.0f}/"
          f"{lat['lateness_p99_us']:.0f}/{lat['lateness_max_us']:.0f} us, overruns "
          f"{lat['overruns_total']}; phase means read/update/write "
          f"{lat['read_mean_us']:.0f}/{lat['update_mean_us']:.0f}/{lat['write_mean_us']:.0f} us")
    for r in lat["rt"]:
        print(f"  rt: {r}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
