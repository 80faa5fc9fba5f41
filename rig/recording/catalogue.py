"""The building blocks of a channel catalogue: each recorded channel declared once.

A recording's channels are declared as subclasses of :class:`RecordChannel` (record
channels: a JSON object per message), :class:`FixedChannel` (a fixed-layout CDR
message) or :class:`FrameChannel` (raw CAN frames). A
declaration is a namespace, never instantiated: its topic, schema name, description
and fields (:class:`rig.recording.recorder.Field` class attributes, in row order),
next to the function that builds its row. The process that records registers it
with :meth:`RecordChannel.register`; the tools that read a recording take the topic
and the field names from the same declaration (``Laser.topic``, ``Laser.y_f.name``),
so renaming a channel or a field is one edit, in the catalogue. The daemon's catalogue
is rig/daemon/channels.py, the plant simulator's rig/sim/channels.py.

:class:`TransitionChannel` and :class:`FaultChannel` are record channels with a schema
of their own (``rig.StateTransition``, ``rig.Fault``): a catalogue declares such a
channel by its topic alone.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from roller_rig.rig.recording.recorder import Field, Recorder
from roller_rig.rig.recording.schema import (
    CAN_FRAME_SCHEMA,
    FAULT_SCHEMA,
    FRAME_FIELDS,
    TRANSITION_SCHEMA,
)


class RecordChannel:
    """A record channel's declaration (subclass it; see the module doc).

    topic: the channel's topic; schema: its schema name (the JSON Schema's title);
    description: the schema's description; fields: the :class:`Field` class attributes
    in the order they are defined (a subclass that defines none keeps its base's, one
    that builds its list some other way assigns ``fields`` itself).
    """

    topic: ClassVar[str]
    schema: ClassVar[str]
    description: ClassVar[str] = ""
    fields: ClassVar[tuple[Field, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = tuple(v for v in vars(cls).values() if isinstance(v, Field))
        if own:
            cls.fields = own

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The field names, in row order."""
        return tuple(f.name for f in cls.fields)

    @classmethod
    def register(cls, recorder: Recorder) -> int:
        """Register the channel on ``recorder``; returns its id for ``Recorder.push``."""
        return recorder.register_channel(
            cls.topic, cls.schema, cls.fields, description=cls.description
        )


class FixedChannel(RecordChannel):
    """A fixed-layout channel's declaration (CDR, schema encoding ros2msg: see
    rig/recording/schema.py): like a record channel, its fields only of types number
    (float64), integer (int64) and boolean, its schema a ros2msg name ``pkg/msg/Type``.
    Every message has the same length; a reader decodes the topic in one numpy call."""

    @classmethod
    def register(cls, recorder: Recorder) -> int:
        """Register the channel on ``recorder``; returns its id for ``Recorder.push``."""
        return recorder.register_fixed_channel(cls.topic, cls.schema, cls.fields)


class TransitionChannel(RecordChannel):
    """A state-transition channel; row ``(from_state, to_state, reason)``."""

    schema = TRANSITION_SCHEMA
    description = "A transition of the safety state machine"
    from_state = Field("from_state", "string")
    to_state = Field("to_state", "string")
    reason = Field("reason", "string")


class FaultChannel(RecordChannel):
    """A fault channel; row ``(code, message)``."""

    schema = FAULT_SCHEMA
    description = "A fault raised by a watchdog or a driver"
    code = Field("code", "string")
    message = Field("message", "string")


class FrameChannel:
    """A raw CAN frame channel's declaration (schema ``rig.CanFrame``, the recorder's
    fields); rows are pushed with ``Recorder.push_frame``.

    topic: the channel's topic; direction: rx (frames read) or tx (frames sent).
    """

    topic: ClassVar[str]
    direction: ClassVar[Literal["rx", "tx"]]
    schema: ClassVar[str] = CAN_FRAME_SCHEMA

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The field names of a frame message."""
        return FRAME_FIELDS

    @classmethod
    def register(cls, recorder: Recorder, bus: str) -> int:
        """Register the channel on ``recorder`` for interface ``bus`` (e.g. ``can0``)."""
        return recorder.register_frame_channel(cls.topic, bus=bus, direction=cls.direction)
