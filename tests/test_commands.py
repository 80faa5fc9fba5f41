"""The operator command parser (rig/daemon/commands.py): every input gets a Command or a
Refusal naming the problem, limits are checked before parsing, and only valid commands
are accepted (hypothesis properties)."""

from __future__ import annotations

import json
import re
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from roller_rig.rig.daemon.commands import (
    COMMANDS,
    Command,
    Refusal,
    parse_command,
)
from roller_rig.rig.daemon.config import OperatorConfig

CFG = OperatorConfig()


def refused(name: str, payload: bytes | str) -> str:
    raw = payload.encode() if isinstance(payload, str) else payload
    r = parse_command(name, raw, CFG)
    assert isinstance(r, Refusal), r
    return r.reason


def test_valid_commands() -> None:
    assert parse_command("enable", b"", CFG) == Command("enable", {})
    assert parse_command("reset", b"{}", CFG) == Command("reset", {})
    assert parse_command("ref", b'{"y": 0.001}', CFG) == Command(
        "ref", {"y": 0.001, "bridge": "both", "relative": False}
    )
    assert parse_command("ref", b'{"y": 1, "bridge": "f", "relative": true}', CFG) == Command(
        "ref", {"y": 1.0, "bridge": "f", "relative": True}
    )
    assert parse_command("record", b'{"action": "start", "tag": "run-1.a_b"}', CFG) == Command(
        "record", {"action": "start", "tag": "run-1.a_b"}
    )
    assert parse_command("record", b'{"action": "stop"}', CFG) == Command(
        "record", {"action": "stop", "tag": None}
    )
    # a stop is never refused for its payload
    assert parse_command("estop", b"[[[[[[garbage", CFG) == Command("estop", {})


def test_limits_are_checked_before_parsing() -> None:
    assert refused("ref", "[" * 100_000) == (
        "bad payload: payload of 100000 bytes is over the limit of 1024 bytes "
        "(operator.max_payload_bytes)"
    )
    assert refused("ref", "[" * 500) == (
        "bad payload: JSON nested deeper than 4 levels (operator.max_json_depth)"
    )
    assert refused("ref", '{"y": ' + "4" * 400 + "}") == (
        "bad payload: a number with more than 32 digits (operator.max_number_digits)"
    )
    # brackets and digits inside a string are not structure
    assert "tag" in refused("record", '{"action": "start", "tag": "[[[[[[[[' + "1" * 60 + '"}')


def test_strict_types_and_keys() -> None:
    assert refused("ref", '{"y": 0.001, "relative": "false"}') == (
        "relative must be JSON true or false, got 'false'"
    )
    assert refused("ref", '{"y": 0.001, "relative": 0}') == (
        "relative must be JSON true or false, got 0"
    )
    assert refused("ref", '{"y": true}') == "y must be a finite number in metres, got True"
    assert refused("ref", '{"y": NaN}').startswith("bad payload: the payload is not valid JSON")
    assert refused("ref", '{"y": 1e400}') == "y must be a finite number in metres, got inf"
    assert refused("ref", '{"y": 0.001, "y": 0.002}').endswith("duplicate key 'y'")
    assert refused("ref", '{"z": 1}').startswith("unknown argument(s) 'z'")
    assert refused("ref", "{}").startswith("missing argument 'y'")
    assert refused("ref", '{"y": 0.001, "bridge": "x"}').startswith("bridge must be one of")
    assert refused("enable", '{"force": true}') == "enable takes no arguments, got 'force'"
    assert refused("enable", "[1]") == "bad payload: the payload must be a JSON object, got list"
    assert refused("enable", b"\xff\xfe").startswith("bad payload: the payload is not UTF-8")
    assert refused("launch", "").startswith("unknown command 'launch'; known: estop")


def test_tags_are_matched_in_full_and_limited_in_length() -> None:
    assert refused("record", '{"action": "start", "tag": "run\\n"}') == (
        "tag 'run\\n' may hold only A-Z a-z 0-9 _ . -"
    )
    assert refused("record", '{"action": "start", "tag": "../x"}').endswith("_ . -")
    long = json.dumps({"action": "start", "tag": "a" * 300})
    assert refused("record", long) == (
        "tag of 300 characters is over the limit of 64 (operator.max_tag_length)"
    )
    assert refused("record", '{"action": "stop", "tag": "x"}') == "tag applies to 'start' only"
    assert refused("record", '{"action": "pause"}') == (
        "action must be 'start' or 'stop', got 'pause'"
    )


def _valid(name: str, args: Any) -> bool:
    """The specification, written independently of the parser."""
    if name in ("estop", "quickstop"):
        return True
    if not isinstance(args, dict):
        return False
    if name in ("enable", "disable", "reset"):
        return args == {}
    if name == "ref":
        y = args.get("y")
        return (
            set(args) <= {"y", "bridge", "relative"}
            and isinstance(y, (int, float)) and not isinstance(y, bool)
            and abs(y) < float("inf") and y == y
            and args.get("bridge", "both") in ("f", "r", "both")
            and isinstance(args.get("relative", False), bool)
        )
    if name == "record":
        tag = args.get("tag")
        return (
            set(args) <= {"action", "tag"}
            and args.get("action") in ("start", "stop")
            and (tag is None or (args["action"] == "start" and isinstance(tag, str)
                                 and re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", tag) is not None))
        )
    return False


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                  max_size=4),
    max_leaves=12,
)
arguments = st.one_of(
    json_values,
    st.fixed_dictionaries(
        {"y": st.floats() | st.integers() | st.booleans() | st.text(max_size=4)},
        optional={"bridge": st.sampled_from(["f", "r", "both", "x", ""]),
                  "relative": st.booleans() | st.sampled_from(["false", "true", 0, 1, None])},
    ),
    st.fixed_dictionaries(
        {"action": st.sampled_from(["start", "stop", "pause", 1])},
        optional={"tag": st.text(max_size=80) | st.sampled_from(["run\n", "a" * 64, "a" * 65])},
    ),
)
names = st.sampled_from([*COMMANDS, "launch", "", "ref/x"])


@settings(max_examples=600, deadline=None)
@given(names, arguments)
def test_only_valid_commands_are_accepted(name: str, args: Any) -> None:
    raw = json.dumps(args).encode()
    r = parse_command(name, raw, CFG)
    small = len(raw) <= CFG.max_payload_bytes
    if isinstance(r, Command):
        assert r.name == name and _valid(name, args), (name, args)
    else:
        assert isinstance(r.reason, str) and r.reason
        assert not (_valid(name, args) and small and _shallow(raw)), (name, args, r)


def _shallow(raw: bytes) -> bool:
    depth = 0
    deepest = 0
    run = 0
    longest = 0
    in_str = esc = False
    for ch in raw.decode():
        if in_str:
            esc, in_str = (False, True) if esc else (ch == "\\", ch != '"')
            continue
        run = run + 1 if ch.isdigit() else 0
        longest = max(longest, run)
        if ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest <= CFG.max_json_depth and longest <= CFG.max_number_digits


@settings(max_examples=600, deadline=None)
@given(names, st.binary(max_size=2000))
def test_every_input_gets_a_well_formed_answer(name: str, raw: bytes) -> None:
    r = parse_command(name, raw, CFG)
    assert isinstance(r, (Command, Refusal))
    if isinstance(r, Refusal):
        assert r.reason and len(r.reason) < 400
        json.dumps({"reason": r.reason})  # serialisable as an answer
    else:
        assert name in COMMANDS
