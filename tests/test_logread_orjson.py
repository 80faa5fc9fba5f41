"""rig/logread.py decodes the columns of json channels with orjson: the arrays must be
bit for bit those of the json path (rig.logread._columns_of on json.loads of each
message), and every message orjson does not decode exactly like json must go to json."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from hypothesis import given, settings
from hypothesis import strategies as st

from roller_rig.rig.recording import reader as logread

FIELDS = {"x": "float", "i": "float", "ok": "bool"}


def _json_columns(datas: list[bytes], fields: dict[str, str]) -> dict[str, np.ndarray] | str:
    """The json path's columns, or its error message."""
    msgs = [logread.LogMessage("/a", k, json.loads(d)) for k, d in enumerate(datas)]
    try:
        return logread._columns_of(Path("f.mcap"), "/a", msgs, fields).values
    except (logread.LogFormatError, OverflowError) as exc:
        return str(exc)


def _assert_same(datas: list[bytes], fields: dict[str, str] = FIELDS) -> bool:
    """orjson's columns equal json's; False when orjson handed the messages to json."""
    want = _json_columns(datas, fields)
    got = logread._orjson_columns(datas, fields)
    if got is None:
        return False
    assert not isinstance(want, str), want  # json refuses what orjson took
    assert got.keys() == want.keys()
    for f, arr in got.items():
        assert arr.dtype == want[f].dtype and arr.tobytes() == want[f].tobytes(), (f, datas)
    return True


def test_recorder_messages_and_nan_zero_signs() -> None:
    datas = [
        b'{"x":0.1,"i":1,"ok":true}',
        b'{"x":-0.0,"i":-0,"ok":false}',
        b'{"x":null,"i":null,"ok":null}',
        b'{"x":5e-324,"i":1.7976931348623157e308,"ok":0}',
        b'{ "ok" : 2 , "x" : -1E-5 }',  # white space, another key order, "i" absent
        b'{"x":1,"x":2.5,"i":"3.25","ok":"no"}',  # duplicate key: the last; a string
    ]
    assert _assert_same(datas)
    assert _assert_same([])  # no message: empty columns


def test_integers_beyond_64_bits_convert_as_floats_of_ints() -> None:
    """orjson gives the nearest float for an integer beyond 64 bits: float() of json's
    int is the same float, halfway cases (round half to even) included."""
    rng = random.Random(6)
    values = [2**64, 2**64 + 2**11, 2**64 + 2**11 + 1, 2**64 + 3 * 2**11, -(2**63) - 1, 10**308]
    for _ in range(2000):
        e = rng.randint(12, 900)
        m = rng.getrandbits(53) | (1 << 52)
        h = (m << e) + (1 << (e - 1))  # halfway between two neighbouring doubles
        values += [h, h - 1, h + 1, -h, rng.getrandbits(rng.randint(65, 1000))]
    datas = [f'{{"x":{v},"i":{v},"ok":{v}}}'.encode() for v in values]
    taken = [d for d in datas if _assert_same([d])]
    assert len(taken) > 0.8 * len(datas)  # orjson refuses only those beyond float range
    assert _assert_same(taken)


def test_what_orjson_refuses_goes_to_json() -> None:
    for datas in (
        [b'{"x":NaN,"i":1,"ok":true}'],  # Python json only
        [b'{"x":Infinity,"i":1,"ok":true}'],
        [b'{"x":1e400,"i":1,"ok":true}'],  # json: inf
        [b'{"x":"\\ud800","i":1,"ok":true}'],  # lone surrogate
        [b'\xef\xbb\xbf{"x":1}'],  # UTF-8 BOM
        ['{"x":1}'.encode("utf-16")],  # json detects UTF-16
        [('{"x":' + "9" * 400 + "}").encode()],  # json: an int float() refuses
        [b'{"x":1}', b"[1,2]"],  # not an object
        [b'{"x":[1]}'],  # not a number: json's path reports it
        [b'{"x":{"a":1}}'],
    ):
        assert logread._orjson_columns(datas, FIELDS) is None, datas


number = st.from_regex(r"\A-?(0|[1-9][0-9]{0,40})(\.[0-9]{1,40})?([eE][+-]?[0-9]{1,3})?\Z")
leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(),
    st.text(max_size=5),
)


@settings(max_examples=500, deadline=None)
@given(st.lists(st.tuples(number, number, leaf), max_size=10))
def test_number_texts_convert_bit_for_bit(rows: list[tuple[str, str, Any]]) -> None:
    datas = [f'{{"x":{x},"i":{i},"ok":{json.dumps(ok)}}}'.encode() for x, i, ok in rows]
    if not _assert_same(datas):  # orjson refused one: json must give something it does not
        for d in datas:
            try:
                orjson.loads(d)
            except orjson.JSONDecodeError:
                obj = json.loads(d)
                assert any(
                    math.isinf(v) or abs(v) > 2**64
                    for v in obj.values()
                    if isinstance(v, (int, float)) and not isinstance(v, bool)
                )
                break
        else:
            raise AssertionError(f"orjson decoded all of {datas} but was not used")


value = st.one_of(
    leaf,
    st.text(alphabet="0123456789.e-+_ ", max_size=6),  # float() of numeric text
    st.recursive(leaf, lambda c: st.lists(c, max_size=3), max_leaves=4),
)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.dictionaries(st.sampled_from(["x", "i", "ok", "other"]), value), max_size=8),
    st.sampled_from([(",", ":"), (", ", ": ")]),
)
def test_any_object_decodes_like_json(rows: list[dict[str, Any]], sep: tuple[str, str]) -> None:
    datas = [json.dumps(r, separators=sep).encode() for r in rows]
    want = _json_columns(datas, FIELDS)
    got = logread._orjson_columns(datas, FIELDS)
    if got is None:
        return  # json's path decodes them (or reports the value float() refuses)
    assert not isinstance(want, str)
    for f, arr in got.items():
        assert arr.tobytes() == want[f].tobytes(), (f, datas)
