"""A fast frame codec compiled from the DBC at start-up.

cantools is the reference (strict encode takes about 14 us a frame on this machine);
on the 1 kHz hot path that is too slow. At start-up, :class:`Codec` reads every frame's
layout from the DBC and generates, per frame, a straight-line Python function that packs
the raw integers into one ``int`` with precomputed shifts and masks and converts it with
``int.to_bytes`` (and the reverse for decoding). No cantools call happens per frame.

The conversion formulas are exactly cantools' (``round((value - offset) / scale)`` to
encode, ``raw * scale + offset`` to decode, and its range check with the tolerance of
``abs(scale) * 1e-6``), so the bytes are identical: tests/test_codec_cantools.py proves
it with hypothesis over every frame and the whole signal ranges.

Only little-endian (Intel) integer signals without multiplexing are supported, which is
what config/rig.dbc uses; any other layout is refused at start-up, naming the signal.

Values are SI quantities in the DBC's units (m, rad, N m, rad/s, m/s); decoded values are
plain floats.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roller_rig.drivers.dbc import e2e_data_ids, load_dbc
from roller_rig.rig.errors import ConfigError, OperationError


class SignalRangeError(OperationError):
    """A value handed to the encoder is outside its DBC range (or NaN)."""


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """Where and how one signal sits in a frame (from the DBC).

    start: bit position of the least significant bit (Intel numbering); length in bits.
    Physical value = raw * scale + offset, in ``unit``; ``minimum``/``maximum`` bound it.
    ``choices`` are the value-table entries (raw value, label).
    """

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    choices: tuple[tuple[int, str], ...]

    @property
    def mask(self) -> int:
        """All-ones mask of the signal's width."""
        return (1 << self.length) - 1


EncodeFn = Callable[[Sequence[float]], int]
DecodeFn = Callable[[bytes | bytearray | memoryview], tuple[float, ...]]


def _range_error(frame: str, sig: SignalLayout, value: object) -> SignalRangeError:
    return SignalRangeError(
        f"frame {frame}: signal {sig.name} = {value!r} {sig.unit} is outside "
        f"[{sig.minimum!r}, {sig.maximum!r}]"
    )


def _encode_source(fn: str, signals: Sequence[SignalLayout]) -> str:
    """Source of a function ``fn(v) -> int`` packing ``len(signals)`` values."""
    n = len(signals)
    names = ", ".join(f"v{k}" for k in range(n))
    lines = [f"def {fn}(v):"]
    if n == 0:
        lines.append("    if len(v) != 0: raise _count_error(0, v)")
        lines.append("    return 0")
        return "\n".join(lines) + "\n"
    lines.append(f"    if len(v) != {n}: raise _count_error({n}, v)")
    lines.append(f"    {names}, = v" if n == 1 else f"    {names} = v")
    terms = []
    for k, s in enumerate(signals):
        tol = abs(s.scale) * 1e-6
        lo = s.minimum - tol
        hi = s.maximum + tol
        lines.append(f"    if not ({lo!r} <= v{k} <= {hi!r}): raise _rerr(_S[{k}], v{k})")
        if s.scale == 1 and s.offset == 0:
            raw = f"round(v{k})"
        elif s.offset == 0:
            raw = f"round(v{k} / {s.scale!r})"
        else:
            raw = f"round((v{k} - {s.offset!r}) / {s.scale!r})"
        terms.append(f"(({raw} & {s.mask}) << {s.start})")
    lines.append("    return " + " | ".join(terms))
    return "\n".join(lines) + "\n"


def _decode_source(fn: str, signals: Sequence[SignalLayout]) -> str:
    """Source of a function ``fn(data) -> tuple[float, ...]`` unpacking all signals."""
    lines = [f"def {fn}(data):", "    x = _from_bytes(data, 'little')"]
    outs = []
    for k, s in enumerate(signals):
        lines.append(f"    r{k} = (x >> {s.start}) & {s.mask}")
        if s.signed:
            lines.append(f"    r{k} -= (r{k} >> {s.length - 1}) << {s.length}")
        outs.append(f"r{k} * {float(s.scale)!r} + {float(s.offset)!r}")
    if not outs:
        lines.append("    return ()")
    else:
        lines.append("    return (" + ", ".join(outs) + ",)")
    return "\n".join(lines) + "\n"


def _count_error(n: int, v: Sequence[float]) -> ValueError:
    return ValueError(f"expected {n} values, got {len(v)}")


class FrameCodec:
    """Encoder and decoder of one frame, generated from its DBC layout.

    ``names`` lists every signal (start-bit order, E2E fields included);
    ``payload_names`` the signals without the E2E CRC and counter, which
    :class:`drivers.e2e.E2ESender` fills in.
    """

    __slots__ = (
        "_decode",
        "_encode_all",
        "_encode_payload",
        "_index",
        "cycle_time",
        "data_ids",
        "frame_id",
        "is_extended",
        "is_fd",
        "length",
        "name",
        "names",
        "payload_names",
        "payload_signals",
        "signals",
    )

    def __init__(
        self,
        *,
        frame_id: int,
        name: str,
        length: int,
        is_extended: bool,
        is_fd: bool,
        cycle_time: float | None,
        signals: tuple[SignalLayout, ...],
        data_ids: tuple[int, ...] | None,
    ) -> None:
        self.frame_id = frame_id
        self.name = name
        self.length = length
        self.is_extended = is_extended
        self.is_fd = is_fd
        self.cycle_time = cycle_time
        """Transmission period from GenMsgCycleTime [s], or None for event frames."""
        self.signals = signals
        self.data_ids = data_ids
        """Profile-2 DataIDList (16 values) or None if the frame carries no E2E fields."""
        self.names = tuple(s.name for s in signals)
        self._index = {n: k for k, n in enumerate(self.names)}
        if data_ids is not None:
            self.payload_signals = tuple(s for s in signals if s.start not in (0, 8))
        else:
            self.payload_signals = signals
        self.payload_names = tuple(s.name for s in self.payload_signals)
        ns: dict[str, Any] = {
            "_rerr": lambda sig, v: _range_error(name, sig, v),
            "_count_error": _count_error,
            "_from_bytes": int.from_bytes,
        }
        ns_all = dict(ns, _S=signals)
        exec(_encode_source("enc", signals), ns_all)  # source generated from the DBC layout
        ns_pay = dict(ns, _S=self.payload_signals)
        exec(_encode_source("enc", self.payload_signals), ns_pay)
        ns_dec = dict(ns)
        exec(_decode_source("dec", signals), ns_dec)
        self._encode_all: EncodeFn = ns_all["enc"]
        self._encode_payload: EncodeFn = ns_pay["enc"]
        self._decode: DecodeFn = ns_dec["dec"]

    def __repr__(self) -> str:
        return f"FrameCodec({self.name}, id=0x{self.frame_id:X}, length={self.length})"

    def index(self, signal: str) -> int:
        """Position of ``signal`` in :attr:`names` (and in :meth:`decode`'s tuple)."""
        try:
            return self._index[signal]
        except KeyError:
            raise ConfigError(
                f"frame {self.name} has no signal {signal!r}; it has {', '.join(self.names)}"
            ) from None

    def _ordered(self, values: Mapping[str, float] | Sequence[float]) -> Sequence[float]:
        if isinstance(values, Mapping):
            missing = [n for n in self.names if n not in values]
            extra = [n for n in values if n not in self._index]
            if missing or extra:
                raise ValueError(
                    f"frame {self.name}: missing signal(s) {missing}, unknown signal(s) {extra}"
                )
            return [values[n] for n in self.names]
        return values

    def encode(self, values: Mapping[str, float] | Sequence[float]) -> bytes:
        """All signals (E2E fields included, as given) to the frame's bytes.

        ``values`` is a mapping by signal name or a sequence in :attr:`names` order.
        Raises :class:`SignalRangeError` for a value outside its DBC range or NaN.
        """
        return self._encode_all(self._ordered(values)).to_bytes(self.length, "little")

    def encode_payload_into(self, buf: bytearray, values: Sequence[float]) -> None:
        """Hot path: pack the payload signals (:attr:`payload_names` order) into ``buf``.

        ``buf`` must be ``length`` bytes long; its CRC and counter bytes become zero (an
        :class:`drivers.e2e.E2ESender` then protects it). Raises
        :class:`SignalRangeError` for a value outside its range or NaN.
        """
        buf[:] = self._encode_payload(values).to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray | memoryview) -> tuple[float, ...]:
        """Bytes to every signal's physical value, in :attr:`names` order.

        ``data`` must be ``length`` bytes long (the caller checks the DLC).
        """
        return self._decode(data)

    def decode_dict(self, data: bytes | bytearray | memoryview) -> dict[str, float]:
        """Like :meth:`decode`, as a dict by signal name (not for the hot path)."""
        return dict(zip(self.names, self._decode(data), strict=True))


def _layout(message: Any, where: str) -> FrameCodec:
    sigs: list[SignalLayout] = []
    if getattr(message, "is_multiplexed", lambda: False)():
        raise ConfigError(f"{where}: frame {message.name}: multiplexed frames are not supported")
    for s in sorted(message.signals, key=lambda s: s.start):
        if s.byte_order != "little_endian":
            raise ConfigError(
                f"{where}: frame {message.name}: signal {s.name} is big-endian; the codec "
                "supports little-endian (Intel) signals only"
            )
        if s.is_float:
            raise ConfigError(
                f"{where}: frame {message.name}: signal {s.name} is a float signal; "
                "only integer signals are supported"
            )
        if s.minimum is None or s.maximum is None:
            raise ConfigError(
                f"{where}: frame {message.name}: signal {s.name} has no [min|max] range"
            )
        if s.start + s.length > 8 * message.length:
            raise ConfigError(
                f"{where}: frame {message.name}: signal {s.name} ends beyond the frame"
            )
        raw_lo = -(1 << (s.length - 1)) if s.is_signed else 0
        raw_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        tol = abs(s.scale) * 1e-6
        for bound in (s.minimum - tol, s.maximum + tol):
            raw = round((bound - s.offset) / s.scale)
            if not raw_lo <= raw <= raw_hi:
                raise ConfigError(
                    f"{where}: frame {message.name}: signal {s.name}: range "
                    f"[{s.minimum}|{s.maximum}] does not fit in {s.length} bits at scale "
                    f"{s.scale}"
                )
        choices = tuple((int(k), str(v)) for k, v in (s.choices or {}).items())
        sigs.append(
            SignalLayout(
                name=s.name,
                start=s.start,
                length=s.length,
                signed=s.is_signed,
                scale=s.scale,
                offset=s.offset,
                minimum=s.minimum,
                maximum=s.maximum,
                unit=s.unit or "",
                choices=choices,
            )
        )
    data_ids = e2e_data_ids(message, where)
    if data_ids is not None:
        by_start = {s.start: s for s in sigs}
        crc, ctr = by_start.get(0), by_start.get(8)
        if (
            crc is None
            or ctr is None
            or crc.length != 8
            or ctr.length != 4
            or crc.signed
            or ctr.signed
            or message.length < 2
        ):
            raise ConfigError(
                f"{where}: frame {message.name}: profile P02 needs an unsigned 8-bit CRC "
                "signal at bit 0 and an unsigned 4-bit counter at bit 8"
            )
    cycle = message.cycle_time
    return FrameCodec(
        frame_id=message.frame_id,
        name=message.name,
        length=message.length,
        is_extended=bool(message.is_extended_frame),
        is_fd=bool(message.is_fd),
        cycle_time=None if not cycle else cycle / 1000.0,
        signals=tuple(sigs),
        data_ids=data_ids,
    )


class Codec:
    """Every frame of a DBC, compiled. Look frames up by name or by frame id."""

    def __init__(self, db: Any, where: str = "DBC") -> None:
        """Compile the frames of a loaded cantools database; ``where`` names its file."""
        self.frames: tuple[FrameCodec, ...] = tuple(_layout(m, where) for m in db.messages)
        self._by_name = {f.name: f for f in self.frames}
        self._by_id = {f.frame_id: f for f in self.frames}

    @classmethod
    def from_file(cls, path: str | Path | None = None) -> Codec:
        """Load and compile a DBC file (default: config/rig.dbc)."""
        db = load_dbc(path)
        return cls(db, str(path) if path is not None else "config/rig.dbc")

    def frame(self, key: str | int) -> FrameCodec:
        """The frame called ``key`` (name) or with frame id ``key``."""
        found = self._by_name.get(key) if isinstance(key, str) else self._by_id.get(key)
        if found is None:
            known = ", ".join(f"{f.name} (0x{f.frame_id:X})" for f in self.frames)
            shown = key if isinstance(key, str) else f"0x{key:X}"
            raise ConfigError(f"unknown frame {shown!r}; known frames: {known}")
        return found

    def get(self, frame_id: int) -> FrameCodec | None:
        """The frame with ``frame_id``, or None (no exception: usable on the hot path)."""
        return self._by_id.get(frame_id)

    def encode(self, key: str | int, values: Mapping[str, float] | Sequence[float]) -> bytes:
        """Encode every signal of frame ``key`` (see :meth:`FrameCodec.encode`)."""
        return self.frame(key).encode(values)

    def decode(self, key: str | int, data: bytes | bytearray | memoryview) -> tuple[float, ...]:
        """Decode frame ``key`` into floats in its :attr:`FrameCodec.names` order."""
        return self.frame(key).decode(data)
