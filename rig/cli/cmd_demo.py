"""rig demo: the main job (plant simulator and daemon as two processes, a demo scenario)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

NAME = "demo"
HELP = ("the main job: start a plant simulator and a daemon of its own (own ports and "
        "keys), enable, step the lateral reference, hold, disable, and plot the run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", choices=("auto", "zenoh", "vcan"), default="auto",
                   help="the bus: vcan0 when the machine has it, else zenoh on loopback (auto)")
    p.add_argument("--v-roller", type=float, default=2.0, help="roller speed v_R [m/s] (default 2)")
    p.add_argument("--step-y", type=float, default=0.002,
                   help="lateral reference step [m] (default 0.002, within the 3 mm limit)")
    p.add_argument("--hold", type=float, default=None,
                   help="hold after the step [s] (default 2.5, 1.5 with --quick)")
    p.add_argument("--out", type=Path, default=Path("out/demo"),
                   help="directory for the logs, the recording and the plot (default out/demo)")
    p.add_argument("--quick", action="store_true",
                   help="a shorter scenario: 0.5 s before the step, 1.5 s hold, 0.5 s after")
    for name, what in (("operator", "the daemon's operator interface"),
                       ("bus", "the CAN bus over zenoh (the daemon listens)"),
                       ("plant", "the plant simulator's command port")):
        p.add_argument(f"--{name}-port", type=int, metavar="PORT",
                       help=f"loopback TCP port of {what} (default: a free one from the "
                       "OS); the demo refuses to start when it is taken")


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.errors import RigError
    from roller_rig.rig.tools.demo import QUICK_SCENARIO, DemoPorts, DemoScenario, run_demo

    if not args.v_roller > 0:
        raise RigError(f"--v-roller must be > 0 m/s, got {args.v_roller}")
    base = QUICK_SCENARIO if args.quick else DemoScenario()
    scenario = dataclasses.replace(base, v_R=args.v_roller, step_y=args.step_y,
                                   hold_s=args.hold if args.hold is not None else base.hold_s)
    ports = DemoPorts(operator=args.operator_port, bus=args.bus_port, plant=args.plant_port)
    result = run_demo(args.out, scenario, args.transport,
                      say=lambda s: print(s, flush=True), ports=ports)
    return 0 if result.settling_s is not None else 1
