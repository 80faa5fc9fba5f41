"""``rig replay``: re-run the controller on a recording, or play its frames onto a bus.

    rig replay LOG.mcap [--config OTHER.toml] [--plot FILE.png] [--json FILE]
    rig replay LOG.mcap --to-bus [--bus FILE] [--interface NAME] [--channel NAME]
                        [--set bus.KEY=VALUE ...] [--mirror] [--speed 1.0]
                        [--direction rx|tx|both]

Controller replay (rig/tools/replay.py) prints the compared cycles, how the start state was
found, max |diff| and RMS per bridge and the first diverging cycle. Exit status: 0 when
the log's own configuration reproduces the logged commands exactly (or, with
``--config``, after evaluating the other tuning), 1 when the log's own configuration
does not reproduce them (the controller changed), 2 on an error.

``--to-bus`` (rig/tools/playback.py) sends the recorded frames with python-can's
``MessageSync`` timing and prints how many it sent, the wall time and the largest
lateness; exit status 0, or 2 on an error.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path
from types import FrameType

NAME = "replay"
HELP = "re-run the controller on a recording (diff against the logged commands), or play "\
       "its CAN frames onto a bus"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="LOG.mcap")
    parser.add_argument("--config", type=Path, metavar="OTHER.toml",
                        help="a control.toml-style file ([controller] table): evaluate this "
                             "tuning on the recorded data (default: the log's own config)")
    parser.add_argument("--plot", type=Path, metavar="FILE.png",
                        help="plot the logged and replayed torque histories")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the report as JSON")
    bus = parser.add_argument_group("playing the recorded frames onto a bus (--to-bus)")
    bus.add_argument("--to-bus", action="store_true",
                     help="send the recorded CAN frames with their original timing")
    bus.add_argument("--bus", type=Path, metavar="FILE",
                     help="bus TOML with a [bus] table (default config/bus.toml)")
    bus.add_argument("--interface", help="python-can interface (socketcan, zenoh, virtual, ...)")
    bus.add_argument("--channel", help="bus channel, e.g. vcan0 or the zenoh channel name")
    bus.add_argument("--set", action="append", default=[], metavar="bus.KEY=VALUE",
                     help="override a key of [bus] (value parsed as TOML), e.g. "
                          "'bus.zenoh.connect=[\"tls/127.0.0.1:7460\"]' (repeatable)")
    bus.add_argument("--mirror", action="store_true",
                     help="zenoh: connect to the endpoints the bus file listens on (take "
                          "the plant's side of the bus, as rig plant does)")
    bus.add_argument("--speed", type=float, default=1.0,
                     help="playback speed factor (2 = twice as fast; default 1)")
    bus.add_argument("--direction", choices=("rx", "tx", "both"), default="both",
                     help="which recorded frames: rx (received by the daemon), tx (sent "
                          "by it) or both (default)")


def run(args: argparse.Namespace) -> int:
    if args.to_bus:
        return _to_bus(args)
    return _controller(args)


def _controller(args: argparse.Namespace) -> int:
    from roller_rig.control.cascade import load_controller_params
    from roller_rig.rig.tools.replay import load_replay_log, plot_torques, replay

    log = load_replay_log(args.log)
    own = replay(log)
    print(f"{args.log}: {log.cycles} cycles, {log.duration_s:.3f} s"
          + (f", recorder dropped {log.dropped} message(s)" if log.dropped else ""))
    print(f"log config:   {own.summary()}")
    results = [("replay, log config", own)]
    other = None
    if args.config is not None:
        other = replay(log, load_controller_params(args.config))
        print(f"{args.config}: {other.summary()}")
        results.append((f"replay, {args.config.name}", other))
    if args.json is not None:
        doc = {"log_config": own.as_dict()}
        if other is not None:
            doc["other_config"] = {"file": str(args.config), **other.as_dict()}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot is not None:
        plot_torques(results, args.plot)
        print(f"wrote {args.plot}")
    if own.exact:
        print("replay with the log's config: exact (every compared torque equal)")
        return 0
    print("replay with the log's config: DIFFERS from the logged commands "
          "(the controller is not the one that made this log)")
    return 1


def _to_bus(args: argparse.Namespace) -> int:
    import dataclasses

    from roller_rig.drivers.registry import DEFAULT_BUS_TOML, BusConfig, open_bus
    from roller_rig.rig.config import apply_overrides, from_table, load_toml
    from roller_rig.rig.errors import ConfigError
    from roller_rig.rig.tools.playback import check_speed, play_frames, recorded_frames

    path = args.bus if args.bus is not None else DEFAULT_BUS_TOML
    doc = load_toml(path)
    if "bus" not in doc:
        raise ConfigError(f"{path}: missing table [bus]")
    bad = [s for s in args.set if not s.strip().startswith("bus.")]
    if bad:
        raise ConfigError(f"override(s) {', '.join(map(repr, bad))}: only bus.* applies here")
    doc = apply_overrides(doc, args.set)
    table = dict(doc["bus"])
    if args.interface is not None:
        table["interface"] = args.interface
    if args.channel is not None:
        table["channel"] = args.channel
    cfg = from_table(BusConfig, table, f"{path} [bus]")
    if args.mirror:
        cfg = dataclasses.replace(cfg, zenoh=cfg.zenoh.mirrored("gateway"))
    check_speed(args.speed)
    frames = recorded_frames(args.log, args.direction)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = open_bus(cfg)
    try:
        span = (frames[-1].t_ns - frames[0].t_ns) * 1e-9
        print(f"playing {len(frames)} {args.direction} frame(s) of {args.log} "
              f"({span:.3f} s at speed {args.speed:g}) onto {cfg.interface}:{cfg.channel}",
              flush=True)
        res = play_frames(frames, bus, args.speed, should_stop=stop.is_set)
    finally:
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    word = "stopped after" if stop.is_set() else "sent"
    print(f"{word} {res.frames} frame(s) in {res.wall_s:.3f} s (log span {res.span_s:.3f} s), "
          f"largest lateness {res.max_late_s * 1e6:.0f} us")
    return 0
