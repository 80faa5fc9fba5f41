"""rig demo: the main job (plant simulator and daemon as two processes, a demo scenario)."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "demo"
HELP = ("the main job: start the plant simulator and the daemon, enable, step the "
        "lateral reference, hold, disable, and plot the run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", choices=("auto", "zenoh", "vcan"), default="auto",
                   help="the bus: vcan0 when the machine has it, else zenoh on loopback (auto)")
    p.add_argument("--v-roller", type=float, default=2.0, help="roller speed v_R [m/s] (default 2)")
    p.add_argument("--step-y", type=float, default=0.002,
                   help="lateral reference step [m] (default 0.002, within the 3 mm limit)")
    p.add_argument("--hold", type=float, default=2.5, help="hold after the step [s] (default 2.5)")
    p.add_argument("--out", type=Path, default=Path("out/demo"),
                   help="directory for the logs, the recording and the plot (default out/demo)")


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.errors import RigError
    from roller_rig.rig.tools.demo import DemoScenario, run_demo

    if not args.v_roller > 0:
        raise RigError(f"--v-roller must be > 0 m/s, got {args.v_roller}")
    scenario = DemoScenario(v_R=args.v_roller, step_y=args.step_y, hold_s=args.hold)
    result = run_demo(args.out, scenario, args.transport,
                      say=lambda s: print(s, flush=True))
    return 0 if result.settling_s is not None else 1
