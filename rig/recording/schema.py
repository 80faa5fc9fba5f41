"""What a recorded channel is: its schema, its fields and how its messages are encoded.

Three kinds of channel (:class:`ChannelSpec` ``kind``):

record
    One JSON object per message (message encoding ``json``, schema encoding
    ``jsonschema``), one typed property per :class:`Field`; Foxglove plots
    ``/topic.field`` directly.
frame
    One CAN frame per message (schema ``rig.CanFrame``, JSON).
fixed
    A fixed-layout message (message encoding ``cdr``, schema encoding ``ros2msg``):
    only fixed-size fields (``float64``, ``int64``, ``bool``), so every payload has
    the same length and the joined payloads of a topic decode in one
    ``np.frombuffer`` with :attr:`FixedLayout.dtype`. Foxglove reads it natively.
    The CDR layout: a 4-byte encapsulation header (``00 01 00 00``: plain CDR,
    little endian), then the fields in order, each aligned to its own size counted
    from the end of the header.
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, Literal

import orjson

if TYPE_CHECKING:
    import numpy as np

CAN_FRAME_SCHEMA: Final = "rig.CanFrame"
"""Schema name of CAN frame channels (see :meth:`Recorder.register_frame_channel`)."""
TRANSITION_SCHEMA: Final = "rig.StateTransition"
"""Schema name of state-transition channels: fields from_state, to_state, reason."""
FAULT_SCHEMA: Final = "rig.Fault"
"""Schema name of fault channels: fields code, message."""
RECORDER_STATUS_SCHEMA: Final = "rig.RecorderStatus"
"""Schema name of the recorder's own status channel."""
RECORDER_STATUS_TOPIC: Final = "/rig/recorder/status"
"""Topic of the recorder's own status channel, written by the writer process."""
RECORDING_METADATA: Final = "rig.recording"
"""Metadata record written at start: clocks, host, tag, file name."""
CONFIG_METADATA: Final = "rig.config"
"""Metadata record with the resolved configuration, flattened to dotted keys."""
SUMMARY_METADATA: Final = "rig.recorder.summary"
CHANNELS_METADATA: Final = "rig.channels"
"""Metadata record naming every registered channel (topic -> JSON of its schema name,
message encoding, fields and channel metadata), written when the file opens: the MCAP
writer writes a channel's record with its first message, so a channel that never got one
(no fault, no operator command) is known from here."""
"""Metadata record written at a clean stop: written, dropped and invalid counts."""
TIME_BASE_EPOCH: Final = "unix_epoch"
"""``rig.recording`` ``time_base`` of a recording whose log times are Unix epoch [ns]."""
CONFIG_ATTACHMENT: Final = "config.json"
DBC_ATTACHMENT: Final = "rig.dbc"

JsonType = Literal["number", "integer", "boolean", "string"]
JSON_TYPES: Final = ("number", "integer", "boolean", "string")
TOPIC_RE: Final = re.compile(r"^/?[A-Za-z0-9_][A-Za-z0-9_./-]*$")
FIELD_RE: Final = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
MESSAGE_RECORD_OVERHEAD: Final = 31
"""Bytes of an MCAP Message record besides its data: opcode 1, length 8, channel 2,
sequence 4, log time 8, publish time 8."""


@dataclass(frozen=True)
class Field:
    """One field of a channel: JSON name, JSON Schema type, SI unit, description."""

    name: str
    type: JsonType = "number"
    unit: str = ""
    description: str = ""


@dataclass(frozen=True)
class ChannelSpec:
    """A registered channel: topic, schema name, JSON Schema and ordered field names;
    ``layout`` for a fixed-layout (CDR) channel, whose file schema is ``layout.ros2msg``
    (its JSON Schema describes the same fields)."""

    id: int
    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    fields: tuple[str, ...]
    kind: Literal["record", "frame", "fixed"]
    metadata: Mapping[str, str]
    layout: FixedLayout | None = None


def flatten(prefix: str, value: Any, out: dict[str, str]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = json.dumps(value, default=str)


def _to_builtin(obj: Any) -> Any:
    """JSON fallback for numpy scalars and bytes."""
    item = getattr(obj, "item", None)
    if callable(item):
        return item()
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode("ascii")
    raise TypeError(f"value {obj!r} of type {type(obj).__name__} is not JSON serialisable")


def sanitize(values: Sequence[Any]) -> list[Any]:
    """Replace non-finite floats (not valid JSON) by None (JSON null)."""
    return [None if isinstance(v, float) and not math.isfinite(v) else v for v in values]


JSON_ENCODER: Final = json.JSONEncoder(
    allow_nan=False, separators=(",", ":"), default=_to_builtin, ensure_ascii=True
)


def _field_text(f: Field) -> str:
    """A field's description with its unit: ``description [unit]``."""
    return f"{f.description} [{f.unit}]".strip() if f.unit else f.description


def record_schema(schema_name: str, fields: Sequence[Field], description: str) -> dict[str, Any]:
    props: dict[str, Any] = {}
    for f in fields:
        prop: dict[str, Any] = {"type": f.type}
        text = _field_text(f)
        if text:
            prop["description"] = text
        props[f.name] = prop
    schema: dict[str, Any] = {
        "title": schema_name,
        "type": "object",
        "properties": props,
        "required": [f.name for f in fields],
    }
    if description:
        schema["description"] = description
    return schema


FRAME_FIELDS: Final = (
    "timestamp",
    "id",
    "is_fd",
    "is_extended",
    "is_error",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "data",
    "data_hex",
)

FRAME_JSON_SCHEMA: Final[Mapping[str, Any]] = {
    "title": CAN_FRAME_SCHEMA,
    "type": "object",
    "description": "One CAN or CAN FD frame as seen on the bus.",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "Frame time (the message log time split in seconds and nanoseconds)",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "id": {"type": "integer", "description": "Arbitration id (11 or 29 bit)"},
        "is_fd": {"type": "boolean"},
        "is_extended": {"type": "boolean", "description": "29-bit identifier"},
        "is_error": {"type": "boolean", "description": "Error frame"},
        "bitrate_switch": {"type": "boolean", "description": "CAN FD BRS flag"},
        "error_state_indicator": {"type": "boolean", "description": "CAN FD ESI flag"},
        "dlc": {"type": "integer", "description": "Data length [B]"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "data_hex": {"type": "string", "description": "Data as upper-case hex, for humans"},
    },
    "required": list(FRAME_FIELDS),
}

RECORDER_STATUS_FIELDS: Final = (
    Field("written", "integer", description="messages written so far"),
    Field("dropped", "integer", description="pushes refused because the queue was full"),
    Field("invalid", "integer", description="messages that could not be encoded"),
    Field("queue_depth", "integer", description="messages waiting in the queue"),
)


def encode_frame(t_ns: int, values: tuple[Any, ...]) -> bytes:
    can_id, is_fd, is_ext, is_err, brs, esi, dlc, data = values
    sec, nsec = divmod(t_ns, 1_000_000_000)
    obj = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "id": int(can_id),
        "is_fd": bool(is_fd),
        "is_extended": bool(is_ext),
        "is_error": bool(is_err),
        "bitrate_switch": bool(brs),
        "error_state_indicator": bool(esi),
        "dlc": int(dlc),
        "data": base64.b64encode(data).decode("ascii"),
        "data_hex": data.hex().upper(),
    }
    return orjson.dumps(obj)


_ORJSON_OPTIONS: Final = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
"""Dataclasses and datetimes go to ``_to_builtin`` (and are refused), as json refuses them."""


def record_encoder(fields: tuple[str, ...]) -> Callable[[int, tuple[Any, ...]], bytes]:
    """The JSON encoder of one record channel's messages. orjson writes them (about 7x
    faster than json: 1.3 against 9.2 us for the 16 fields of /ctrl/cascade), NaN and
    infinities as null, floats in their shortest form that reads back to the same
    float; what orjson refuses (an integer beyond 64 bits, a lone surrogate, a value
    ``_to_builtin`` cannot turn into JSON) goes to json, which writes it or refuses it
    as before."""
    n = len(fields)
    dumps = orjson.dumps
    refused = orjson.JSONEncodeError
    options = _ORJSON_OPTIONS

    def encode(t_ns: int, values: tuple[Any, ...]) -> bytes:
        if len(values) != n:
            raise ValueError(f"{len(values)} values for {n} fields {fields}")
        obj = dict(zip(fields, values, strict=True))
        try:
            return dumps(obj, default=_to_builtin, option=options)
        except refused:
            pass
        try:
            text = JSON_ENCODER.encode(obj)
        except ValueError:
            text = JSON_ENCODER.encode(dict(zip(fields, sanitize(values), strict=True)))
        return text.encode("ascii")

    return encode


CDR_HEADER: Final = b"\x00\x01\x00\x00"
"""CDR encapsulation header of a fixed-layout message: plain CDR, little endian."""
FIXED_TYPES: Final[Mapping[str, tuple[str, str, int]]] = {
    "number": ("float64", "d", 8),
    "integer": ("int64", "q", 8),
    "boolean": ("bool", "?", 1),
}
"""Field type -> (ros2msg type, struct code, size [B]) of a fixed-layout field."""
_ROS2MSG_NAME: Final = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/msg/[A-Z][A-Za-z0-9]*$")


@dataclass(frozen=True)
class FixedLayout:
    """The CDR layout of a fixed-layout channel.

    fields: names in order; offsets: each field's byte offset in the payload (the
    header included); size: payload length [B]; ros2msg: the schema text;
    struct_format: the ``struct`` format of the payload after the header.
    """

    fields: tuple[str, ...]
    types: tuple[str, ...]
    offsets: tuple[int, ...]
    size: int
    ros2msg: str
    struct_format: str

    @property
    def dtype(self) -> np.dtype[Any]:
        """A numpy structured dtype of one payload (float64, int64 and bool fields)."""
        import numpy as np  # here: the writer process does not need numpy

        codes = {"float64": "<f8", "int64": "<i8", "bool": "?"}
        return np.dtype(
            {
                "names": list(self.fields),
                "formats": [codes[t] for t in self.types],
                "offsets": list(self.offsets),
                "itemsize": self.size,
            }
        )


def fixed_layout(schema_name: str, fields: Sequence[Field]) -> FixedLayout:
    """The CDR layout of ``fields`` (types number, integer, boolean; see
    :data:`FIXED_TYPES`). ``schema_name`` must be a ros2msg name ``pkg/msg/Type``.
    Raises ValueError naming the problem."""
    if not _ROS2MSG_NAME.match(schema_name):
        raise ValueError(
            f"fixed-layout schema name {schema_name!r} must read pkg/msg/Type (ros2msg)"
        )
    names: list[str] = []
    types: list[str] = []
    offsets: list[int] = []
    lines: list[str] = []
    fmt = "<"
    pos = 0  # counted from the end of the CDR header
    for f in fields:
        if f.type not in FIXED_TYPES:
            raise ValueError(
                f"field {f.name!r} has type {f.type!r}; a fixed-layout channel takes "
                f"{', '.join(FIXED_TYPES)}"
            )
        ros_type, code, size = FIXED_TYPES[f.type]
        pad = -pos % size
        fmt += "x" * pad
        pos += pad
        offsets.append(len(CDR_HEADER) + pos)
        fmt += code
        pos += size
        names.append(f.name)
        types.append(ros_type)
        text = _field_text(f)
        lines.append(f"{ros_type} {f.name}" + (f"  # {text}" if text else ""))
    assert struct.calcsize(fmt) == pos
    return FixedLayout(
        fields=tuple(names),
        types=tuple(types),
        offsets=tuple(offsets),
        size=len(CDR_HEADER) + pos,
        ros2msg="\n".join(lines) + "\n",
        struct_format=fmt,
    )


def fixed_encoder(layout: FixedLayout) -> Callable[[int, tuple[Any, ...]], bytes]:
    """The encoder of a fixed-layout channel's messages: the CDR header and the
    values packed in field order (struct refuses a wrong count or type)."""
    pack = struct.Struct(layout.struct_format).pack
    header = CDR_HEADER

    def encode(t_ns: int, values: tuple[Any, ...]) -> bytes:
        return header + pack(*values)

    return encode


_ROS2MSG_TYPES: Final = {ros: name for name, (ros, _, _) in FIXED_TYPES.items()}


def layout_from_ros2msg(schema_name: str, text: str) -> FixedLayout:
    """The layout of a fixed-layout channel from its ros2msg schema text (lines
    ``type name`` with an optional ``# comment``, as :func:`fixed_layout` writes
    them). Raises ValueError for a field type a fixed layout does not take."""
    fields: list[Field] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2 or parts[0] not in _ROS2MSG_TYPES:
            raise ValueError(f"schema {schema_name!r}: {raw!r} is not a fixed-size field")
        fields.append(Field(parts[1], _ROS2MSG_TYPES[parts[0]]))  # type: ignore[arg-type]
    return fixed_layout(schema_name, fields)
