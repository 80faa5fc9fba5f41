"""Fault injection for the plant simulator: the fault kinds, scenario files, commands.

A fault is a frozen :class:`Fault`: what (:class:`FaultKind`), when (``at``, seconds of
the plant's loop time since it started; None = as soon as the plant sees it), for how
long (``duration`` [s]) and on which frame (``frame``, a frame the plant sends). The
kinds:

============== ========================================================================
kind           effect while active (docs/plant-sim.md)
============== ========================================================================
drop           ``frame`` is not sent (its schedule keeps running, so it resumes in phase)
corrupt_crc    ``frame`` is sent with its CRC xor 0xFF
freeze_counter ``frame`` is sent with its alive counter frozen
stuck_sensor   the laser of ``frame`` (LASER_F or LASER_R) repeats the value it had
error_burst    ``count`` error frames at ``at`` (duration unused)
bus_off        one bus-off error frame at ``at``; if ``duration`` > 0 a "restarted"
               error frame ``duration`` later
stall          the plant's own cycle stalls for ``duration`` (overrun reporting)
clear          every active fault ends now
============== ========================================================================

Scenario files are TOML, an array of tables ``[[fault]]`` with the keys of
:class:`Fault`::

    [[fault]]
    at = 1.0              # s after the plant started
    fault = "drop"
    frame = "LASER_F"
    duration = 0.05       # s

Commands over zenoh carry the same keys as a JSON object (``at`` optional). Everything
here runs at set-up or on the command thread, never in the plant's loop.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from roller_rig.drivers.can_plant import TX_FRAMES
from roller_rig.drivers.zenoh_session import Grant
from roller_rig.rig.config import load_toml
from roller_rig.rig.errors import ConfigError


class FaultKind(Enum):
    """What a fault does (see the module docstring)."""

    DROP = "drop"
    CORRUPT_CRC = "corrupt_crc"
    FREEZE_COUNTER = "freeze_counter"
    STUCK_SENSOR = "stuck_sensor"
    ERROR_BURST = "error_burst"
    BUS_OFF = "bus_off"
    STALL = "stall"
    CLEAR = "clear"


FRAME_KINDS = frozenset({FaultKind.DROP, FaultKind.CORRUPT_CRC, FaultKind.FREEZE_COUNTER,
                         FaultKind.STUCK_SENSOR})
"""Kinds that act on one frame (``frame`` required)."""

TIMED_KINDS = frozenset({FaultKind.DROP, FaultKind.CORRUPT_CRC, FaultKind.FREEZE_COUNTER,
                         FaultKind.STUCK_SENSOR, FaultKind.STALL})
"""Kinds that need ``duration`` > 0."""

LASER_FRAMES = ("LASER_F", "LASER_R")
MAX_BURST = 100
"""Largest error burst in one fault (error frames sent in one cycle)."""
MAX_STALL_S = 1.0
"""Longest stall [s]."""

_KEYS = ("at", "fault", "duration", "frame", "count")


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault injection.

    at: plant loop time when it starts [s] (None: at the next cycle).
    kind: :class:`FaultKind`. duration: how long it lasts [s] (0 for instantaneous
    kinds). frame: the frame it acts on (a plant-sent frame; None where unused).
    count: error frames of an ``error_burst``.
    """

    at: float | None
    kind: FaultKind
    duration: float = 0.0
    frame: str | None = None
    count: int = 0

    def describe(self) -> str:
        """A one-line description, e.g. ``drop LASER_F for 0.05 s at 1 s``."""
        what = self.kind.value
        if self.frame is not None:
            what += f" {self.frame}"
        if self.kind is FaultKind.ERROR_BURST:
            what += f" x{self.count}"
        if self.duration > 0.0:
            what += f" for {self.duration:g} s"
        when = "now" if self.at is None else f"at {self.at:g} s"
        return f"{what} {when}"


def _number(table: Mapping[str, Any], key: str, where: str) -> float | None:
    if key not in table:
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: '{key}' must be a finite number of seconds, got {v!r}")
    return float(v)


def fault_from_table(table: Any, where: str, *, need_at: bool = True) -> Fault:
    """Build a :class:`Fault` from a TOML table or JSON object, validating every key.

    ``need_at``: scenario entries need ``at``; commands may leave it out (= now).
    Raises :class:`ConfigError` naming ``where`` and the problem.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: a fault must be a table, got {table!r}")
    unknown = sorted(set(table) - set(_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                          f"known keys are {', '.join(_KEYS)}")
    if "fault" not in table:
        raise ConfigError(f"{where}: missing key 'fault' (one of "
                          f"{', '.join(k.value for k in FaultKind)})")
    name = table["fault"]
    try:
        kind = FaultKind(name)
    except ValueError:
        raise ConfigError(f"{where}: unknown fault {name!r}; known faults: "
                          f"{', '.join(k.value for k in FaultKind)}") from None
    at = _number(table, "at", where)
    if at is None and need_at:
        raise ConfigError(f"{where}: missing key 'at' (seconds after the plant started)")
    if at is not None and at < 0.0:
        raise ConfigError(f"{where}: 'at' = {at!r} s must be >= 0")
    duration = _number(table, "duration", where)
    if duration is None:
        duration = 0.0
    if duration < 0.0:
        raise ConfigError(f"{where}: 'duration' = {duration!r} s must be >= 0")
    if kind in TIMED_KINDS and not duration > 0.0:
        raise ConfigError(f"{where}: fault {kind.value!r} needs 'duration' > 0 s")
    if kind is FaultKind.STALL and duration > MAX_STALL_S:
        raise ConfigError(f"{where}: a stall of {duration!r} s is longer than the "
                          f"{MAX_STALL_S} s allowed")
    frame = table.get("frame")
    if kind in FRAME_KINDS:
        allowed = LASER_FRAMES if kind is FaultKind.STUCK_SENSOR else TX_FRAMES
        if frame is None:
            raise ConfigError(f"{where}: fault {kind.value!r} needs 'frame' (one of "
                              f"{', '.join(allowed)})")
        if frame not in allowed:
            raise ConfigError(f"{where}: fault {kind.value!r} cannot act on frame {frame!r}; "
                              f"it takes one of {', '.join(allowed)}")
    elif frame is not None:
        raise ConfigError(f"{where}: fault {kind.value!r} takes no 'frame'")
    count = table.get("count", 10 if kind is FaultKind.ERROR_BURST else 0)
    if isinstance(count, bool) or not isinstance(count, int):
        raise ConfigError(f"{where}: 'count' must be an integer, got {count!r}")
    if kind is FaultKind.ERROR_BURST:
        if not 1 <= count <= MAX_BURST:
            raise ConfigError(f"{where}: 'count' = {count} must be in 1..{MAX_BURST}")
    elif "count" in table:
        raise ConfigError(f"{where}: fault {kind.value!r} takes no 'count'")
    return Fault(at=at, kind=kind, duration=duration, frame=frame, count=count)


def parse_scenario(doc: Mapping[str, Any], where: str) -> tuple[Fault, ...]:
    """The faults of a loaded scenario document (``[[fault]]`` tables), sorted by ``at``."""
    unknown = sorted(set(doc) - {"fault"})
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                          "a scenario holds only [[fault]] tables")
    entries = doc.get("fault")
    if entries is None:
        raise ConfigError(f"{where}: no [[fault]] entries")
    if not isinstance(entries, list):
        raise ConfigError(f"{where}: 'fault' must be an array of tables ([[fault]])")
    faults = [fault_from_table(e, f"{where} fault #{i + 1}") for i, e in enumerate(entries)]
    return tuple(sorted(faults, key=lambda f: f.at if f.at is not None else 0.0))


def load_scenario(path: str | Path) -> tuple[Fault, ...]:
    """Read a scenario TOML file; bad entries raise :class:`ConfigError`."""
    p = Path(path)
    return parse_scenario(load_toml(p), str(p))


def fault_from_json(payload: bytes | str, where: str) -> Fault:
    """A fault command from its JSON payload (``at`` optional: absent = now)."""
    try:
        table = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: not valid JSON: {exc}") from exc
    return fault_from_table(table, where, need_at=False)


def fault_to_json(fault: Fault) -> str:
    """The JSON command for ``fault`` (the inverse of :func:`fault_from_json`)."""
    out: dict[str, Any] = {"fault": fault.kind.value}
    if fault.at is not None:
        out["at"] = fault.at
    if fault.duration > 0.0:
        out["duration"] = fault.duration
    if fault.frame is not None:
        out["frame"] = fault.frame
    if fault.kind is FaultKind.ERROR_BURST:
        out["count"] = fault.count
    return json.dumps(out)


def fault_key(channel: str) -> str:
    """The zenoh key expression of the plant's fault commands on bus ``channel``."""
    return f"rig/plant/{channel}/fault"


def status_key(channel: str) -> str:
    """The zenoh key expression of the plant's status queryable on bus ``channel``."""
    return f"rig/plant/{channel}/status"


def command_grants(channel: str) -> tuple[Grant, ...]:
    """Access control of the plant's command session on bus ``channel``
    (docs/security.md): a peer of role "fault" may inject faults and read the status,
    an "observer" may read the status; any other peer gets nothing."""
    queries = ("query", "declare_queryable", "reply")
    return (
        Grant(("fault",), (*queries, "put", "declare_subscriber"), (fault_key(channel),)),
        Grant(("fault", "observer"), queries, (status_key(channel),)),
    )


def commander_grants(channel: str) -> tuple[Grant, ...]:
    """Access control of a fault-injection session: it talks to the plant ("gateway")
    only, on the command keys of bus ``channel``."""
    return (
        Grant(
            ("gateway",),
            ("query", "declare_queryable", "reply", "put", "declare_subscriber"),
            (fault_key(channel), status_key(channel)),
        ),
    )


def send_fault(session: Any, channel: str, fault: Fault, timeout_s: float = 2.0) -> str:
    """Send ``fault`` to a running plant as a zenoh query; returns its answer.

    The plant answers ``{"ok": "<description>"}`` or ``{"error": "..."}``; an error or no
    answer within ``timeout_s`` raises :class:`ConfigError`. ``session`` must reach the
    plant's command session (``[plant_sim.command.zenoh]``).
    """
    replies = session.get(fault_key(channel), payload=fault_to_json(fault), timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            text: str = reply.ok.payload.to_string()
            answer = json.loads(text)
            if "error" in answer:
                raise ConfigError(f"plant refused the fault: {answer['error']}")
            return str(answer.get("ok", text))
        raise ConfigError(f"plant refused the fault: {reply.err.payload.to_string()}")
    raise ConfigError(f"no plant answered on {fault_key(channel)} within {timeout_s} s")

