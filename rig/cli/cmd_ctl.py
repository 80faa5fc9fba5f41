"""``rig ctl``: the operator's command line for a running rig daemon (docs/operator.md).

Connects to the daemon's zenoh operator interface (the endpoints of config/rig.toml
[operator.zenoh], mirrored, or ``--connect``), sends one command, prints the answer.
Exit status: 0 accepted, 1 refused, 2 when no daemon answers within the wait
("no rig daemon answering on <key> within 2 s") or on a configuration error.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

NAME = "ctl"
HELP = "send an operator command to the running rig daemon (status, enable, step, ...)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="rig.toml whose [operator] table names the daemon "
                             "(default config/rig.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="operator.KEY=VALUE",
                        help="override an [operator] value (repeatable)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="zenoh endpoint of the daemon, e.g. tls/127.0.0.1:7470 "
                             "(default: the daemon's listen endpoints from the config)")
    parser.add_argument("--role", choices=("operator", "observer"), default="operator",
                        help="the identity (certificate) to connect with: an observer may "
                             "only read (docs/security.md; default operator)")
    parser.add_argument("--wait", type=float, default=2.0, metavar="S",
                        help="how long to wait for a daemon to answer [s] (default 2)")
    parser.add_argument("--json", action="store_true", help="print the answer as JSON")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    sub.add_parser("status", help="state, torques, references, loop, recorder, bus")
    sub.add_parser("enable", help="READY -> RUNNING (torque limit ramps up)")
    sub.add_parser("disable", help="RUNNING -> READY (torque off at once)")
    sub.add_parser("quickstop", help="RUNNING -> QUICKSTOP (torque ramps down) -> DISABLED")
    sub.add_parser("reset", help="FAULT/ESTOP -> DISABLED (refused while the cause persists)")
    sub.add_parser("estop", help="any state -> ESTOP (latched; torque zero)")
    for name, what in (("step", "add Y to the lateral reference"),
                       ("ref", "set the lateral reference to Y")):
        p = sub.add_parser(name, help=f"{what} [m] (range- and slew-limited)")
        p.add_argument("y", type=float, metavar="Y", help="metres, e.g. 0.002")
        p.add_argument("--bridge", choices=("f", "r", "both"), default="both",
                       help="which axle bridge (default both)")
    rec = sub.add_parser("record", help="start or stop an MCAP recording (answered at once: "
                                        "'starting'/'stopping'; `status` shows the outcome)")
    rec.add_argument("record_action", choices=("start", "stop"), metavar="start|stop")
    rec.add_argument("--tag", help="tag in the file name (start only)")


def _print_status(doc: dict[str, Any]) -> None:
    tel = doc.get("telemetry") or {}

    def mm(key: str) -> str:
        v = tel.get(key)
        return "-" if v is None else f"{v * 1e3:+.3f}"

    fault = f" ({tel['fault']})" if tel.get("fault") else ""
    print(f"state:      {tel.get('state')}{fault}")
    print(f"torque:     tau_f {tel.get('tau_f', 0.0):+.3f} N m, tau_r {tel.get('tau_r', 0.0):+.3f}"
          f" N m, limit {tel.get('torque_limit_Nm', 0.0):.3f} N m")
    print(f"reference:  y_ref_f {mm('y_ref_f')} mm (target {mm('y_target_f')}), "
          f"y_ref_r {mm('y_ref_r')} mm (target {mm('y_target_r')})")
    print(f"measured:   y_f {mm('y_f')} mm, y_r {mm('y_r')} mm")
    loop = doc.get("loop")
    if loop:
        print(f"loop:       {loop['cycles']} cycles, lateness p50/p99/max "
              f"{loop['lateness_p50_s'] * 1e6:.0f}/{loop['lateness_p99_s'] * 1e6:.0f}/"
              f"{loop['lateness_max_s'] * 1e6:.0f} us, overruns {loop['overruns_window']} "
              f"in window, {loop['overruns_total']} total")
    print(f"loop running: {doc.get('loop_running')}"
          + (f" ({doc['loop_error']})" if doc.get("loop_error") else ""))
    for w in doc.get("loop_warnings") or []:
        print(f"warning:    {w}")
    rec = doc.get("recorder") or {}
    print(f"recorder:   {rec.get('state')} {rec.get('path', '')} written {rec.get('written')}"
          f" dropped {rec.get('dropped')}" + (f" error: {rec['error']}" if rec.get("error")
                                               else ""))
    act = doc.get("record_action")
    if act:
        how = ("done" if act.get("accepted") else "failed") if act.get("done") else "running"
        print(f"record {act.get('action')}: {how}: {act.get('result')}")
    bus = doc.get("bus")
    if bus:
        print(f"bus:        e2e errors {bus['e2e_errors']}, bus-off {bus['bus_off']}, "
              f"plant state {bus['plant_state']}, tx drops {bus['tx_drops']}")


def run(args: argparse.Namespace) -> int:
    from roller_rig.rig.daemon.client import OperatorClient
    from roller_rig.rig.daemon.config import load_operator_config
    from roller_rig.rig.errors import ConfigError

    if not args.wait > 0:
        raise ConfigError(f"--wait must be > 0 s, got {args.wait}")
    cfg = load_operator_config(args.config, args.set)
    with OperatorClient(cfg, tuple(args.connect), role=args.role) as client:
        if args.action == "status":
            doc = client.status(args.wait)
            if args.json:
                print(json.dumps(doc, indent=2))
            else:
                _print_status(doc)
            return 0
        if args.action in ("step", "ref"):
            answer = client.command("ref", {"y": args.y, "bridge": args.bridge,
                                            "relative": args.action == "step"}, args.wait)
        elif args.action == "record":
            rec_args: dict[str, Any] = {"action": args.record_action}
            if args.tag is not None:
                rec_args["tag"] = args.tag
            answer = client.command("record", rec_args, args.wait)
        else:
            answer = client.command(args.action, None, args.wait)
    if args.json:
        print(json.dumps(answer, indent=2))
    else:
        word = "accepted" if answer.get("accepted") else "refused"
        print(f"{args.action}: {word}: {answer.get('reason')} (state {answer.get('state')})")
    return 0 if answer.get("accepted") else 1
