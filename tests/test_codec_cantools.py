"""The compiled codec produces exactly cantools' bytes and values, for every frame."""

from __future__ import annotations

import math
from typing import Any

import cantools
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roller_rig.drivers.codec import Codec, SignalLayout, SignalRangeError
from roller_rig.drivers.dbc import DEFAULT_DBC
from roller_rig.drivers.e2e import E2ESender

DB = cantools.database.load_file(str(DEFAULT_DBC))
CODEC = Codec.from_file()
FRAMES = [m.name for m in DB.messages]
SETTINGS = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _value(sig: SignalLayout) -> st.SearchStrategy[Any]:
    """Any value cantools accepts in strict mode, over the whole [min, max] range."""
    if sig.scale == 1 and sig.offset == 0:
        return st.integers(math.ceil(sig.minimum), math.floor(sig.maximum))
    inner = st.floats(sig.minimum, sig.maximum, allow_nan=False, allow_infinity=False)
    edges = st.sampled_from([sig.minimum, sig.maximum, 0.0 if sig.minimum <= 0 else sig.minimum])
    return st.one_of(inner, edges)


def _values(name: str) -> st.SearchStrategy[dict[str, Any]]:
    frame = CODEC.frame(name)
    return st.fixed_dictionaries({s.name: _value(s) for s in frame.signals})


def test_every_dbc_frame_is_compiled() -> None:
    assert sorted(f.name for f in CODEC.frames) == sorted(FRAMES)
    for m in DB.messages:
        f = CODEC.frame(m.frame_id)
        assert f.name == m.name
        assert f.length == m.length
        assert f.names == tuple(s.name for s in sorted(m.signals, key=lambda s: s.start))


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_encode_equals_cantools_strict(name: str, data: st.DataObject) -> None:
    values = data.draw(_values(name))
    ours = CODEC.encode(name, values)
    theirs = DB.get_message_by_name(name).encode(values, strict=True)
    assert ours == theirs
    # sequence form, in the codec's signal order, gives the same bytes
    frame = CODEC.frame(name)
    assert frame.encode([values[n] for n in frame.names]) == theirs


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_decode_equals_cantools(name: str, data: st.DataObject) -> None:
    frame = CODEC.frame(name)
    raw = data.draw(st.binary(min_size=frame.length, max_size=frame.length))
    ours = CODEC.decode(name, raw)
    theirs = DB.get_message_by_name(name).decode(raw, decode_choices=False, scaling=True)
    assert ours == tuple(theirs[n] for n in frame.names)
    assert all(type(v) is float for v in ours)


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_round_trip_within_half_a_step(name: str, data: st.DataObject) -> None:
    frame = CODEC.frame(name)
    values = data.draw(_values(name))
    decoded = frame.decode(frame.encode(values))
    for sig, got in zip(frame.signals, decoded, strict=True):
        assert abs(got - values[sig.name]) <= abs(sig.scale) / 2 * (1 + 1e-9)


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_e2e_protected_payload_equals_cantools_profile2(name: str, data: st.DataObject) -> None:
    frame = CODEC.frame(name)
    assert frame.data_ids is not None
    values = data.draw(_values(name))
    start = data.draw(st.integers(0, 15))
    sender = E2ESender(frame, start_counter=start)
    buf = bytearray(frame.length)
    sender.encode_into(buf, [values[n] for n in frame.payload_names])
    counter = (start + 1) & 0x0F
    assert buf[1] & 0x0F == counter
    crc_name, ctr_name = frame.names[0], frame.names[1]
    ref = dict(values, **{crc_name: 0, ctr_name: counter})
    msg = DB.get_message_by_name(name)
    unprotected = msg.encode(ref, strict=True)
    ref[crc_name] = compute_profile2_crc(unprotected, frame.data_ids[counter])
    assert bytes(buf) == msg.encode(ref, strict=True)


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_out_of_range_is_refused_like_cantools(name: str, data: st.DataObject) -> None:
    frame = CODEC.frame(name)
    values = data.draw(_values(name))
    sig = data.draw(st.sampled_from(frame.signals))
    step = max(abs(sig.scale), 1e-3 * (sig.maximum - sig.minimum))
    bad = data.draw(st.sampled_from([sig.maximum + step, sig.minimum - step]))
    values[sig.name] = bad
    with pytest.raises(SignalRangeError, match=sig.name):
        frame.encode(values)
    with pytest.raises(cantools.database.EncodeError):
        DB.get_message_by_name(name).encode(values, strict=True)


def test_nan_is_refused() -> None:
    frame = CODEC.frame("TORQUE_CMD")
    buf = bytearray(frame.length)
    with pytest.raises(SignalRangeError, match="tau_fl"):
        frame.encode_payload_into(buf, [0.0, math.nan, 0.0, 0.0])


def test_wrong_value_count_is_refused() -> None:
    frame = CODEC.frame("TORQUE_CMD")
    with pytest.raises(ValueError, match="expected 4 values"):
        frame.encode_payload_into(bytearray(8), [0.0, 0.0])
    with pytest.raises(ValueError, match="missing signal"):
        frame.encode({"tau_fr": 1.0})
