"""``rig busload``: worst-case CAN bus load of the protocol in the DBC."""

from __future__ import annotations

import argparse

from roller_rig.drivers.busload import bus_load, specs_from_codec
from roller_rig.drivers.codec import Codec

NAME = "busload"
HELP = "worst-case CAN bus load from the DBC's cycle times and the bit rates"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``rig busload``."""
    parser.add_argument("--dbc", default=None, help="DBC file (default: config/rig.dbc)")
    parser.add_argument(
        "--bitrate",
        type=float,
        default=1_000_000.0,
        help="(nominal) bit rate [bit/s], default 1000000",
    )
    parser.add_argument("--fd", action="store_true", help="send every frame as CAN FD with BRS")
    parser.add_argument(
        "--data-bitrate",
        type=float,
        default=5_000_000.0,
        help="CAN FD data-phase bit rate [bit/s], default 5000000 (only with --fd)",
    )
    parser.add_argument(
        "--limit",
        type=float,
        default=50.0,
        help="exit status 1 if the load exceeds this percentage (default 50)",
    )


def run(args: argparse.Namespace) -> int:
    """Print the per-frame and total load; return 1 above ``--limit``."""
    codec = Codec.from_file(args.dbc)
    load = bus_load(
        specs_from_codec(codec.frames),
        bitrate=args.bitrate,
        fd=args.fd,
        data_bitrate=args.data_bitrate if args.fd else None,
    )
    if args.fd:
        mode = f"CAN FD, {load.bitrate:.0f} bit/s nominal, {load.data_bitrate:.0f} bit/s data"
    else:
        mode = f"classic CAN, {load.bitrate:.0f} bit/s"
    print(f"{mode}, worst-case bit stuffing")
    print(
        f"{'frame':<16}{'id':>7}{'bytes':>6}{'bits':>6}{'time/us':>9}{'period/ms':>11}{'load/%':>8}"
    )
    for f in load.frames:
        print(
            f"{f.name:<16}{f'0x{f.frame_id:03X}':>7}{f.n_bytes:>6}{f.bits:>6}"
            f"{f.time * 1e6:>9.2f}{f.period * 1e3:>11.1f}{f.load * 100:>8.2f}"
        )
    if load.event_frames:
        print(f"not cyclic (not counted): {', '.join(load.event_frames)}")
    print(f"total load: {load.total * 100:.2f} % (limit {args.limit:.0f} %)")
    return 0 if load.total * 100 <= args.limit else 1
