"""rig params: print the resolved plant parameters keyed by the paper's symbols."""

from __future__ import annotations

import argparse
import json

from roller_rig.plant.params import load_plant_params

NAME = "params"
HELP = "print the resolved plant parameters (M, m, B, C, k, d, f, r0, rR, e, g, mu, G, c11, ...)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="plant TOML file (default config/plant.toml)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    params = load_plant_params(args.config)
    data = params.as_json()
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        for k, v in data.items():
            print(f"{k:>13} = {v:.6g}" if isinstance(v, float) else f"{k:>13} = {v}")
    return 0
