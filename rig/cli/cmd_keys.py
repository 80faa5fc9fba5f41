"""``rig keys``: development keys for the zenoh sessions (docs/security.md).

``rig keys init [DIR]`` creates a CA and one certificate and key per role in DIR
(default: $ROLLER_RIG_KEYS, else ~/.config/roller-rig/keys, the folder the default
configuration reads). ``rig keys check [DIR]`` reports loose file permissions.
"""

from __future__ import annotations

import argparse

from roller_rig.drivers.zenoh_session import ROLES, resolve_keys_dir
from roller_rig.rig.tools.keys import check_permissions, init_keys

NAME = "keys"
HELP = "create (init) or check the development CA and per-role certificates of the zenoh sessions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``rig keys init|check [DIR]``."""
    parser.add_argument(
        "action", choices=("init", "check"), help="init: create; check: permissions"
    )
    parser.add_argument(
        "dir", nargs="?", default="",
        help="keys folder (default: $ROLLER_RIG_KEYS, else ~/.config/roller-rig/keys)",
    )
    parser.add_argument(
        "--days", type=int, default=365, help="certificate validity [days], 1..3650 (default 365)"
    )
    parser.add_argument(
        "--force", action="store_true", help="replace existing keys (every peer needs the new ones)"
    )


def run(args: argparse.Namespace) -> int:
    """Create or check the keys; 1 if check finds a problem."""
    folder = resolve_keys_dir(args.dir)
    if args.action == "check":
        problems = check_permissions(folder)
        for p in problems:
            print(f"keys: {p}")
        if not problems:
            print(f"keys: {folder}: permissions ok")
        return 1 if problems else 0
    report = init_keys(folder, days=args.days, force=args.force)
    print(f"keys: wrote {len(report.written)} files to {report.folder} (mode 0700)")
    print(f"keys: CA ca.pem (its key ca.key: move it off the rig), roles: {', '.join(ROLES)}")
    return 0
