"""CAN frames over zenoh: a python-can interface plugin.

``can.Bus(interface="zenoh", channel="rig0", listen=[...], connect=[...])`` (entry point
``can.interface: zenoh = drivers.zenoh_can:ZenohBus`` in pyproject.toml) gives a bus that
carries the same frames as kernel CAN between processes on one machine or several, so the
same driver code (drivers/can_rig.py, drivers/can_plant.py) serves both transports.

Key expressions: every frame is published on ``rig/can/<channel>/<id>``, ``<id>`` the
arbitration id in upper-case hex (3 digits for 11-bit ids, 8 for 29-bit ids, e.g.
``rig/can/rig0/100``); error frames on ``rig/can/<channel>/err``. A bus subscribes to
``rig/can/<channel>/**``.

Payload (little-endian, no JSON): ``<Q d I B B`` = sender id (random 64-bit per bus),
timestamp [s, wall clock ``time.time()`` at the sender], arbitration id, flags (bit 0
extended id, 1 remote, 2 error frame, 3 FD, 4 bit-rate switch, 5 error-state
indicator), DLC in bytes; then the data bytes. 22 bytes of header.

Batches: between :meth:`ZenohBus.cork` and :meth:`ZenohBus.uncork` the frames sent are
packed into one sample on ``rig/canb/<channel>``, published at ``uncork``: a cycle's
frames then cost one zenoh put instead of one each (the plant simulator sends eight
frames every 10 ms; eight puts took 0.7 ms of its 1 ms period, and a put that waited
for the GIL could stretch that to several ms). Batch payload: ``<Q H`` = sender id,
number of frames; then per frame ``<d I B B`` = timestamp, arbitration id, flags, DLC,
and the data bytes. A receiver takes the frames of a batch in order, as if they had
arrived one by one.

Semantics: a bus does not receive its own frames (the sender id is compared); received
samples wait in a bounded zenoh ring channel (``zenoh.handlers.RingChannel``: when it is
full the oldest sample is dropped, which the receiver's E2E sequence check counts as lost
frames) and are decoded in the thread that calls ``recv(timeout)``. No Python callback
runs on zenoh's threads, so receiving never takes the GIL away from the control loop:
with a callback subscriber each frame cost the loop thread a GIL hand-over, which made
the 1 kHz loop overrun on a 2-core machine. The receive timestamp of a frame is the
sender's timestamp (the instant it went on the "bus"). ``can_filters`` are applied in
``recv``, before a frame is returned.
"""

from __future__ import annotations

import collections
import contextlib
import os
import struct
import time
from collections.abc import Sequence
from typing import Any

import can
import can.typechecking
import zenoh

from roller_rig.drivers.zenoh_session import Grant, ZenohSessionConfig, open_session
from roller_rig.rig.errors import RigError

KEY_PREFIX = "rig/can"
BATCH_PREFIX = "rig/canb"
HEADER = struct.Struct("<QdIBB")
BATCH_HEADER = struct.Struct("<QH")
BATCH_ITEM = struct.Struct("<dIBB")
MAX_BATCH = 0xFFFF
"""Most frames in one batch sample (the count is 16 bits); more are sent at once."""
F_EXTENDED = 0x01
F_REMOTE = 0x02
F_ERROR = 0x04
F_FD = 0x08
F_BRS = 0x10
F_ESI = 0x20
BUS_PEERS = {"daemon": ("gateway",), "gateway": ("daemon",)}
"""Bus access control: the remote role each bus role exchanges frames with. The
controller (daemon) and the plant side (gateway: the plant simulator or a real CAN
gateway) grant each other put and subscribe on the channel's keys; any other remote
peer, and a bus session of any other role, gets nothing."""


def bus_grants(channel: str, role: str) -> tuple[Grant, ...]:
    """The access-control grants of a bus session of ``role`` on ``channel``."""
    peers = BUS_PEERS.get(role, ())
    if not peers:
        return ()
    keys = (f"{KEY_PREFIX}/{channel}/**", f"{BATCH_PREFIX}/{channel}")
    return (Grant(peers, ("put", "declare_subscriber"), keys),)


def frame_key(channel: str, arbitration_id: int, extended: bool, error: bool = False) -> str:
    """The key expression a frame is published on."""
    if error:
        return f"{KEY_PREFIX}/{channel}/err"
    return (
        f"{KEY_PREFIX}/{channel}/{arbitration_id:08X}"
        if extended
        else (f"{KEY_PREFIX}/{channel}/{arbitration_id:03X}")
    )


def _flags(msg: can.Message) -> int:
    return (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ESI if msg.error_state_indicator else 0)
    )


def pack_frame(sender: int, msg: can.Message) -> bytes:
    """The zenoh payload of ``msg`` (see the module docstring)."""
    stamp = msg.timestamp if msg.timestamp else time.time()
    return HEADER.pack(sender, stamp, msg.arbitration_id, _flags(msg), msg.dlc) + bytes(msg.data)


def _message(
    stamp: float, arb: int, flags: int, dlc: int, data: bytes, channel: str
) -> can.Message:
    return can.Message(
        timestamp=stamp,
        arbitration_id=arb,
        is_extended_id=bool(flags & F_EXTENDED),
        is_remote_frame=bool(flags & F_REMOTE),
        is_error_frame=bool(flags & F_ERROR),
        is_fd=bool(flags & F_FD),
        bitrate_switch=bool(flags & F_BRS),
        error_state_indicator=bool(flags & F_ESI),
        dlc=dlc,
        data=data,
        channel=channel,
        is_rx=True,
        check=False,
    )


def unpack_batch(payload: bytes, channel: str) -> tuple[int, list[can.Message]]:
    """(sender id, messages) from a batch payload; ValueError if malformed."""
    if len(payload) < BATCH_HEADER.size:
        raise ValueError(f"zenoh CAN batch of {len(payload)} bytes is too short")
    sender, n = BATCH_HEADER.unpack_from(payload)
    off = BATCH_HEADER.size
    out: list[can.Message] = []
    for i in range(n):
        if off + BATCH_ITEM.size > len(payload):
            raise ValueError(f"zenoh CAN batch: frame {i + 1} of {n} is cut off")
        stamp, arb, flags, dlc = BATCH_ITEM.unpack_from(payload, off)
        off += BATCH_ITEM.size
        size = 0 if flags & F_REMOTE else dlc
        if off + size > len(payload):
            raise ValueError(f"zenoh CAN batch: data of frame {i + 1} of {n} is cut off")
        out.append(_message(stamp, arb, flags, dlc, payload[off : off + size], channel))
        off += size
    if off != len(payload):
        raise ValueError(f"zenoh CAN batch: {len(payload) - off} bytes after {n} frames")
    return sender, out


def unpack_frame(payload: bytes, channel: str) -> tuple[int, can.Message]:
    """(sender id, message) from a zenoh payload; ValueError if malformed."""
    if len(payload) < HEADER.size:
        raise ValueError(f"zenoh CAN payload of {len(payload)} bytes is too short")
    sender, stamp, arb, flags, dlc = HEADER.unpack_from(payload)
    data = payload[HEADER.size :]
    if len(data) != dlc and not flags & F_REMOTE:
        raise ValueError(f"zenoh CAN payload: DLC {dlc} but {len(data)} data bytes")
    return sender, _message(stamp, arb, flags, dlc, data, channel)


def _as_tuple(value: object, name: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    if isinstance(value, Sequence):
        return tuple(str(v) for v in value)
    raise can.CanInitializationError(f"zenoh bus: {name} must be a list of endpoints")


class ZenohBus(can.BusABC):
    """A CAN bus whose frames travel over zenoh (see the module docstring).

    channel: the bus name in the key expressions (default "rig0").
    session: an open zenoh session to use (not closed by :meth:`shutdown`); otherwise
    a session is opened from ``zenoh_config`` (a :class:`ZenohSessionConfig`) or from
    the keyword arguments ``mode``, ``listen``, ``connect``, ``multicast_scouting``,
    ``gossip_scouting``, ``security``, ``keys``, ``role`` (of
    :class:`ZenohSessionConfig`), and closed by :meth:`shutdown`. An opened session
    enforces :func:`bus_grants` (with security "mtls": only the peer role may exchange
    frames with it).
    fd: announce CAN FD (``protocol``); frames keep their own FD flag either way.
    rx_queue_size: capacity of the receive ring channel [frames].
    """

    def __init__(
        self,
        channel: Any = "rig0",
        can_filters: Any = None,
        *,
        session: Any = None,
        zenoh_config: ZenohSessionConfig | None = None,
        fd: bool = False,
        rx_queue_size: int = 4096,
        mode: str = "peer",
        listen: Any = None,
        connect: Any = None,
        multicast_scouting: bool = False,
        gossip_scouting: bool = False,
        security: str = "mtls",
        keys: str = "",
        role: str = "daemon",
        **kwargs: object,
    ) -> None:
        self.channel = str(channel or "rig0")
        if "/" in self.channel or "*" in self.channel:
            raise can.CanInitializationError(
                f"zenoh bus: channel {self.channel!r} must not contain '/' or '*'"
            )
        if rx_queue_size < 1:
            raise can.CanInitializationError("zenoh bus: rx_queue_size must be >= 1")
        self.channel_info = f"zenoh {KEY_PREFIX}/{self.channel}"
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self._sender = int.from_bytes(os.urandom(8), "little")
        self._publishers: dict[str, Any] = {}
        self._corked = False
        self._batch = bytearray()
        self._batch_n = 0
        self._pending: collections.deque[can.Message] = collections.deque()
        self._flt: tuple[tuple[int, int, bool | None], ...] | None = None
        self.rx_malformed = 0
        """Payloads on the channel's keys that were not valid frames."""
        self._owns_session = session is None
        if session is None:
            if zenoh_config is None:
                try:
                    zenoh_config = ZenohSessionConfig(
                        mode=mode,
                        listen=_as_tuple(listen, "listen"),
                        connect=_as_tuple(connect, "connect"),
                        multicast_scouting=bool(multicast_scouting),
                        gossip_scouting=bool(gossip_scouting),
                        security=security,
                        keys=keys,
                        role=role,
                    )
                except RigError as exc:
                    raise can.CanInitializationError(str(exc)) from exc
            try:
                session = open_session(
                    zenoh_config, bus_grants(self.channel, zenoh_config.role)
                )
            except RigError as exc:
                raise can.CanInitializationError(str(exc)) from exc
        self._session = session
        try:
            self._subscriber = session.declare_subscriber(
                f"{KEY_PREFIX}/{self.channel}/**", zenoh.handlers.RingChannel(rx_queue_size)
            )
            self._batch_subscriber = session.declare_subscriber(
                f"{BATCH_PREFIX}/{self.channel}",
                zenoh.handlers.RingChannel(max(16, rx_queue_size // 4)),
            )
        except Exception as exc:
            if self._owns_session:
                session.close()
            raise can.CanInitializationError(f"zenoh bus: cannot subscribe: {exc}") from exc
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    @property
    def session(self) -> Any:
        """The zenoh session the bus uses (e.g. to watch its links)."""
        return self._session

    # -- receive -------------------------------------------------------------------------

    def _take(self, sample: Any) -> can.Message | None:
        """Decode one sample; None for our own frames, filtered-out and malformed ones."""
        try:
            sender, msg = unpack_frame(sample.payload.to_bytes(), self.channel)
        except (ValueError, struct.error):
            self.rx_malformed += 1
            return None
        if sender == self._sender:
            return None
        return self._passes(msg)

    def _take_batch(self, sample: Any) -> None:
        """Decode a batch sample into the pending frames (ours and malformed ones not)."""
        try:
            sender, msgs = unpack_batch(sample.payload.to_bytes(), self.channel)
        except (ValueError, struct.error):
            self.rx_malformed += 1
            return
        if sender != self._sender:
            self._pending.extend(msgs)

    def _passes(self, msg: can.Message) -> can.Message | None:
        flt = self._flt
        if flt is not None and not msg.is_error_frame:
            arb, ext = msg.arbitration_id, msg.is_extended_id
            for can_id, mask, f_ext in flt:
                if (f_ext is None or f_ext == ext) and (can_id ^ arb) & mask == 0:
                    break
            else:
                return None
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try_recv = self._subscriber.try_recv
        try_batch = self._batch_subscriber.try_recv
        pending = self._pending
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while True:
                while pending:
                    msg = self._passes(pending.popleft())
                    if msg is not None:
                        return msg, True
                batch = try_batch()
                if batch is None:
                    break
                self._take_batch(batch)
            sample = try_recv()
            while sample is not None:
                msg = self._take(sample)
                if msg is not None:
                    return msg, True
                sample = try_recv()
            if deadline is not None and time.monotonic() >= deadline:
                return None, True
            # only with a timeout (never on the loop's non-blocking drain): poll
            time.sleep(2e-4)

    def _apply_filters(self, filters: Any) -> None:
        """Filters act in ``recv`` (error frames always pass, as on SocketCAN)."""
        if not filters:
            self._flt = None
            return
        self._flt = tuple(
            (int(f["can_id"]), int(f["can_mask"]), f.get("extended")) for f in filters
        )

    # -- transmit ------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish ``msg`` (or, corked, add it to the batch); a zenoh failure raises
        ``can.CanOperationError``."""
        if self._is_shutdown:
            raise can.CanOperationError("zenoh bus is shut down")
        if self._corked:
            stamp = msg.timestamp if msg.timestamp else time.time()
            self._batch += BATCH_ITEM.pack(stamp, msg.arbitration_id, _flags(msg), msg.dlc)
            self._batch += msg.data
            self._batch_n += 1
            if self._batch_n == MAX_BATCH:
                self.uncork()
                self.cork()
            return
        key = frame_key(self.channel, msg.arbitration_id, msg.is_extended_id, msg.is_error_frame)
        self._put(key, pack_frame(self._sender, msg))

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        try:
            if pub is None:
                pub = self._session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA_HIGH,
                    express=True,
                )
                self._publishers[key] = pub
            pub.put(payload)
        except Exception as exc:  # zenoh.ZError
            raise can.CanOperationError(f"zenoh bus: put on {key} failed: {exc}") from exc

    def cork(self) -> None:
        """Collect the frames sent from now on into one batch (see the module docstring)."""
        if not self._corked:
            self._corked = True
            self._batch[:] = bytes(BATCH_HEADER.size)
            self._batch_n = 0

    @property
    def corked_frames(self) -> int:
        """Frames collected since :meth:`cork` and not yet published."""
        return self._batch_n if self._corked else 0

    def uncork(self) -> int:
        """Publish the batch collected since :meth:`cork` as one sample; returns the
        number of frames in it (0: nothing was sent, nothing published). A zenoh
        failure raises ``can.CanOperationError``: then none of them went out."""
        if not self._corked:
            return 0
        self._corked = False
        n = self._batch_n
        if n == 0:
            return 0
        BATCH_HEADER.pack_into(self._batch, 0, self._sender, n)
        self._put(f"{BATCH_PREFIX}/{self.channel}", bytes(self._batch))
        return n

    def flush_tx_buffer(self) -> None:
        """Nothing is buffered on the transmit side (express publishers)."""

    def shutdown(self) -> None:
        """Undeclare everything and close the session if this bus opened it."""
        if self._is_shutdown:
            return
        super().shutdown()
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()
        with contextlib.suppress(Exception):
            self._batch_subscriber.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self._session.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "zenoh", "channel": "rig0"}]
