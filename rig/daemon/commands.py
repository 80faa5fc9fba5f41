"""The operator command parser (docs/operator.md, "Limits"): one payload in, one
:class:`Command` or one :class:`Refusal` out, for every input.

The payload's size, bracket nesting and number lengths are checked on the raw bytes
before ``json.loads`` sees them (a 100 000-deep bracket nest or a 400-digit integer never
reaches the JSON parser); the parsed object is then checked against the command's
arguments strictly: no unknown or duplicate keys, booleans only as JSON ``true``/``false``,
numbers only as finite JSON numbers, the recording tag matched in full and limited in
length before it can reach a file name.

The parser never raises: :func:`parse_command` returns a refusal naming the problem for
anything that is not a valid command.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

from roller_rig.rig.daemon.config import OperatorConfig

STOP_COMMANDS: Final = ("estop", "quickstop")
"""Served on their own queryables past every queue; their payload is not read: a stop
is never refused for its payload."""
QUEUED_COMMANDS: Final = ("enable", "disable", "reset")
"""Decided by the loop through the command queue."""
COMMANDS: Final = (*STOP_COMMANDS, *QUEUED_COMMANDS, "ref", "record")
"""Every command word of ``P/cmd/<command>``."""
BRIDGES: Final = ("f", "r", "both")
RECORD_ACTIONS: Final = ("start", "stop")
TAG_PATTERN: Final = re.compile(r"[A-Za-z0-9_.-]+")
"""A recording tag, matched in full (``re.fullmatch``: no trailing newline)."""
_DIGITS: Final = frozenset(b"0123456789")


@dataclass(frozen=True, slots=True)
class Command:
    """A valid command: its word and its checked arguments.

    ref: ``y`` (float, finite) [m], ``bridge`` (f, r, both), ``relative`` (bool);
    record: ``action`` (start, stop), ``tag`` (str or None, start only); the others: none.
    """

    name: str
    args: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class Refusal:
    """An input that is not a valid command, and why."""

    name: str
    reason: str


def _scan(raw: bytes, cfg: OperatorConfig) -> str:
    """The raw payload's structural problem before parsing, or "" (size, nesting depth,
    digits per number; brackets and digits inside strings do not count)."""
    if len(raw) > cfg.max_payload_bytes:
        return (
            f"payload of {len(raw)} bytes is over the limit of {cfg.max_payload_bytes} "
            "bytes (operator.max_payload_bytes)"
        )
    depth = 0
    run = 0
    in_string = False
    escaped = False
    for b in raw:
        if in_string:
            if escaped:
                escaped = False
            elif b == 0x5C:  # backslash
                escaped = True
            elif b == 0x22:  # quote
                in_string = False
            continue
        if b in _DIGITS:
            run += 1
            if run > cfg.max_number_digits:
                return (
                    f"a number with more than {cfg.max_number_digits} digits "
                    "(operator.max_number_digits)"
                )
            continue
        run = 0
        if b == 0x22:
            in_string = True
        elif b in (0x5B, 0x7B):  # [ {
            depth += 1
            if depth > cfg.max_json_depth:
                return (
                    f"JSON nested deeper than {cfg.max_json_depth} levels "
                    "(operator.max_json_depth)"
                )
        elif b in (0x5D, 0x7D):  # ] }
            depth -= 1
    return ""


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def parse_payload(raw: bytes, cfg: OperatorConfig) -> dict[str, Any] | str:
    """The payload as a JSON object (empty payload: no arguments), or the reason it is
    not one."""
    problem = _scan(raw, cfg)
    if problem:
        return problem
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"the payload is not UTF-8: {exc}"
    if not text.strip():
        return {}
    try:
        value = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_unique)
    except (ValueError, RecursionError) as exc:  # json.JSONDecodeError is a ValueError
        return f"the payload is not valid JSON: {exc}"
    if not isinstance(value, dict):
        return f"the payload must be a JSON object, got {type(value).__name__}"
    return value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _unknown(args: Mapping[str, Any], known: tuple[str, ...], usage: str) -> str:
    unknown = sorted(set(args) - set(known))
    if not unknown:
        return ""
    return f"unknown argument(s) {', '.join(map(_short, unknown))}; expected {usage}"


REF_USAGE: Final = '{"y": metres, "bridge": "f"|"r"|"both", "relative": true|false}'
RECORD_USAGE: Final = '{"action": "start"|"stop", "tag": "A-Z a-z 0-9 _ . -"}'


def _ref(args: Mapping[str, Any]) -> Command | Refusal:
    bad = _unknown(args, ("y", "bridge", "relative"), REF_USAGE)
    if bad:
        return Refusal("ref", bad)
    if "y" not in args:
        return Refusal("ref", f"missing argument 'y'; expected {REF_USAGE}")
    y = args["y"]
    if isinstance(y, bool) or not isinstance(y, (int, float)) or not math.isfinite(y):
        return Refusal("ref", f"y must be a finite number in metres, got {_short(y)}")
    bridge = args.get("bridge", "both")
    if bridge not in BRIDGES:
        return Refusal("ref", f"bridge must be one of {', '.join(BRIDGES)}, got {_short(bridge)}")
    relative = args.get("relative", False)
    if not isinstance(relative, bool):
        return Refusal(
            "ref", f"relative must be JSON true or false, got {_short(relative)}"
        )
    return Command("ref", {"y": float(y), "bridge": bridge, "relative": relative})


def _record(args: Mapping[str, Any], cfg: OperatorConfig) -> Command | Refusal:
    bad = _unknown(args, ("action", "tag"), RECORD_USAGE)
    if bad:
        return Refusal("record", bad)
    action = args.get("action")
    if action not in RECORD_ACTIONS:
        return Refusal("record", f"action must be 'start' or 'stop', got {_short(action)}")
    tag = args.get("tag")
    if tag is not None:
        if action != "start":
            return Refusal("record", "tag applies to 'start' only")
        if not isinstance(tag, str):
            return Refusal("record", f"tag must be a string, got {_short(tag)}")
        if len(tag) > cfg.max_tag_length:
            return Refusal(
                "record",
                f"tag of {len(tag)} characters is over the limit of {cfg.max_tag_length} "
                "(operator.max_tag_length)",
            )
        if TAG_PATTERN.fullmatch(tag) is None:
            return Refusal("record", f"tag {_short(tag)} may hold only A-Z a-z 0-9 _ . -")
    return Command("record", {"action": action, "tag": tag})


def parse_command(name: str, raw: bytes, cfg: OperatorConfig) -> Command | Refusal:
    """Parse command ``name`` with payload ``raw`` (the query's bytes) under the limits
    of ``cfg``. Never raises."""
    if name not in COMMANDS:
        return Refusal(name, f"unknown command {_short(name)}; known: {', '.join(COMMANDS)}")
    if name in STOP_COMMANDS:
        return Command(name, {})
    args = parse_payload(raw, cfg)
    if isinstance(args, str):
        return Refusal(name, f"bad payload: {args}")
    if name == "ref":
        return _ref(args)
    if name == "record":
        return _record(args, cfg)
    if args:
        return Refusal(
            name, f"{name} takes no arguments, got {', '.join(map(_short, sorted(args)))}"
        )
    return Command(name, {})
