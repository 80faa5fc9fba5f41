"""Loading the CAN database (config/rig.dbc), the protocol's single source of truth.

The DBC is read once, at start-up, with cantools. Everything on the hot path is compiled
from it by :mod:`drivers.codec`; nothing here runs per frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cantools

from roller_rig.rig.config import CONFIG_DIR
from roller_rig.rig.errors import ConfigError

DEFAULT_DBC = CONFIG_DIR / "rig.dbc"
"""The project's protocol definition."""

E2E_PROFILE_ATTRIBUTE = "E2EProfile"
"""Message attribute naming the end-to-end profile ("P02" or empty for none)."""

E2E_DATA_IDS_ATTRIBUTE = "E2EDataIDList"
"""Message attribute with the 16 comma-separated profile-2 DataIDs (one per counter value)."""


def load_dbc(path: str | Path | None = None) -> Any:
    """Load a DBC file with cantools (strict: overlapping signals are refused).

    Returns a ``cantools.database.can.Database``. A missing, unreadable or malformed
    file raises :class:`ConfigError` naming the file.
    """
    p = Path(path) if path is not None else DEFAULT_DBC
    if not p.is_file():
        raise ConfigError(f"{p}: DBC file not found")
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types on bad input
        raise ConfigError(f"{p}: not a valid DBC file: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database) or not db.messages:
        raise ConfigError(f"{p}: the DBC file defines no CAN frames")
    return db


def message_attribute(message: Any, name: str, default: Any = None) -> Any:
    """The value of a DBC message attribute (``BA_ ... BO_``), or ``default`` if unset."""
    dbc = getattr(message, "dbc", None)
    if dbc is None:
        return default
    attr = dbc.attributes.get(name)
    if attr is None:
        return default
    return attr.value


def e2e_data_ids(message: Any, where: str) -> tuple[int, ...] | None:
    """The profile-2 DataIDList of ``message``, or None if the frame is not protected.

    ``where`` names the DBC file for error messages.
    """
    profile = message_attribute(message, E2E_PROFILE_ATTRIBUTE, "") or ""
    if profile == "":
        return None
    if profile != "P02":
        raise ConfigError(
            f"{where}: frame {message.name}: E2E profile {profile!r} is not supported (only 'P02')"
        )
    raw = message_attribute(message, E2E_DATA_IDS_ATTRIBUTE, "") or ""
    try:
        ids = tuple(int(part, 0) for part in str(raw).split(","))
    except ValueError:
        raise ConfigError(
            f"{where}: frame {message.name}: {E2E_DATA_IDS_ATTRIBUTE} {raw!r} is not a "
            "comma-separated list of integers"
        ) from None
    if len(ids) != 16 or not all(0 <= i <= 255 for i in ids):
        raise ConfigError(
            f"{where}: frame {message.name}: {E2E_DATA_IDS_ATTRIBUTE} must hold 16 values "
            f"in 0..255, got {len(ids)}"
        )
    return ids
