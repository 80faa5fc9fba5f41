"""The ``rig`` command line: one module per subcommand.

Every module ``rig/cli/cmd_<name>.py`` defines ``NAME`` (the subcommand), ``HELP``
(one line), ``add_arguments(parser)`` and ``run(args) -> int``. They are found by
name at start-up and imported lazily, so ``rig --help`` stays fast and one broken
optional dependency does not take down unrelated subcommands.

Expected failures raise :class:`rig.errors.RigError`; ``main`` prints
``error: ...`` and exits 2 for them. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType

from roller_rig.rig.errors import RigError

# One BLAS thread, set before any subcommand imports numpy: the models' matrices are
# 12 x 12, and OpenBLAS's worker threads (one per CPU) only compete with the real-time
# loops of `rig run` and `rig plant` for the two cores. An explicit setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


DISTRIBUTION = "roller-rig"
"""The name of the installed distribution whose metadata ``rig --version`` prints."""


def version() -> str:
    """The installed distribution's version (its metadata), or a note that there is none."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return f"unknown ({DISTRIBUTION} is not installed)"


def _command_modules() -> dict[str, str]:
    """Map subcommand name to module name, from the files in this package."""
    names: dict[str, str] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("cmd_"):
            names[info.name[4:].replace("_", "-")] = f"{__name__}.{info.name}"
    return dict(sorted(names.items()))


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, ModuleType]]:
    """Build the top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="rig",
        description="Roller-rig HIL controller for the DLR 1:5 Experimental Running Gear.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {version()}",
        help="print the installed version and exit",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    modules: dict[str, ModuleType] = {}
    for name, modname in _command_modules().items():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        modules[name] = mod
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rig`` console script; returns the exit status."""
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    try:
        status: int = modules[args.command].run(args)
        return status
    except RigError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
