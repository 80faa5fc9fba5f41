"""The bus plumbing shared by the controller-side and plant-side CAN interfaces.

:class:`CanLink` opens the configured python-can bus with receive filters for the frames
it consumes, drains it without blocking, runs the end-to-end check of every frame,
watches error frames (bus-off from ``CAN_ERR_BUSOFF``) and sends frames, counting a full
transmit queue (``ENOBUFS``) instead of raising. ``drain`` and ``send`` never raise.
"""

from __future__ import annotations

import errno
from collections.abc import Callable, Iterable
from typing import Any

import can

from roller_rig.drivers.codec import Codec, FrameCodec
from roller_rig.drivers.e2e import E2EReceiver, E2ESender, E2EStatus
from roller_rig.drivers.registry import BusConfig, open_bus
from roller_rig.rig.errors import InitializationError

# linux/can/error.h: error class bits in the can_id of an error frame
CAN_ERR_TX_TIMEOUT = 0x00000001
CAN_ERR_LOSTARB = 0x00000002
CAN_ERR_CRTL = 0x00000004
CAN_ERR_PROT = 0x00000008
CAN_ERR_TRX = 0x00000010
CAN_ERR_ACK = 0x00000020
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_BUSERROR = 0x00000080
CAN_ERR_RESTARTED = 0x00000100

TRANSPORT_FILTERING = frozenset({"socketcan", "zenoh"})
"""Interfaces whose can_filters act below python-can (kernel CAN_RAW_FILTER; zenoh callback)."""

BusFactory = Callable[[list[dict[str, Any]]], can.BusABC]
"""Builds the bus from a list of python-can ``can_filters`` (tests inject fakes)."""

FrameHandler = Callable[[int, bytearray], None]
OtherHandler = Callable[[int, bytearray, E2EStatus | None], None]
"""``on_other(id, data, status)``: a frame that failed its E2E check (``status``), or a
watched frame, which has no check (``status`` None)."""


def error_frame(bus_off: bool = False, restarted: bool = False) -> can.Message:
    """A synthetic SocketCAN-style error frame (bus error, optionally bus-off/restarted)."""
    cls = CAN_ERR_BUSERROR | (CAN_ERR_BUSOFF if bus_off else 0)
    cls |= CAN_ERR_RESTARTED if restarted else 0
    return can.Message(arbitration_id=cls, is_error_frame=True, dlc=8, data=bytes(8))


class CanLink:
    """One endpoint on the rig's bus: filtered receive with E2E checks, counted transmit.

    rx: names of the frames consumed (kernel filters are set for exactly these ids).
    tx: names of the frames sent (each gets an :class:`E2ESender` and a preallocated
    ``can.Message`` in :attr:`tx_messages`).
    watch: names of frames received without an E2E receiver (in the filters too): each
    one goes to ``drain``'s ``on_other`` (the controller watches its own ids for
    another sender).
    """

    def __init__(
        self,
        cfg: BusConfig,
        codec: Codec,
        rx: Iterable[str],
        tx: Iterable[str],
        bus_factory: BusFactory | None = None,
        watch: Iterable[str] = (),
    ) -> None:
        self.cfg = cfg
        self.codec = codec
        self.rx_frames: tuple[FrameCodec, ...] = tuple(codec.frame(n) for n in rx)
        self.tx_frames: tuple[FrameCodec, ...] = tuple(codec.frame(n) for n in tx)
        self.watch_frames: tuple[FrameCodec, ...] = tuple(codec.frame(n) for n in watch)
        self.watched = frozenset(f.frame_id for f in self.watch_frames)
        """Ids received without an E2E check (handed to ``on_other``)."""
        self._factory = bus_factory
        self.bus: can.BusABC | None = None
        self._batching = False
        self.receivers: dict[int, E2EReceiver] = {}
        for f in self.rx_frames:
            if f.cycle_time is None:
                raise InitializationError(f"frame {f.name} has no GenMsgCycleTime")
            self.receivers[f.frame_id] = E2EReceiver(
                f,
                timeout=cfg.e2e.timeout_cycles * f.cycle_time,
                max_delta=cfg.e2e.max_delta_counter,
            )
        self.senders: dict[str, E2ESender] = {f.name: E2ESender(f) for f in self.tx_frames}
        self.tx_messages: dict[str, can.Message] = {
            f.name: can.Message(
                arbitration_id=f.frame_id,
                is_extended_id=f.is_extended,
                is_fd=cfg.fd or f.is_fd,
                bitrate_switch=cfg.fd or f.is_fd,
                dlc=f.length,
                data=bytearray(f.length),
            )
            for f in self.tx_frames
        }
        self.reset_counters()

    def reset_counters(self) -> None:
        """Zero the link counters (not the per-frame E2E counts)."""
        self.error_frames = 0
        """Error frames received."""
        self.bus_off = False
        """True after an error frame with CAN_ERR_BUSOFF, until one with CAN_ERR_RESTARTED."""
        self.bus_off_events = 0
        self.tx_drops = 0
        """Frames not sent because the transmit queue was full (ENOBUFS)."""
        self.tx_errors = 0
        """Other transmit failures."""
        self.rx_errors = 0
        """Failed receive calls."""
        self.unexpected = 0
        """Frames with ids not consumed here (filters not applied by the transport)."""

    @property
    def filters(self) -> list[dict[str, Any]]:
        """python-can ``can_filters`` matching exactly the consumed ids."""
        return [
            {
                "can_id": f.frame_id,
                "can_mask": 0x1FFFFFFF if f.is_extended else 0x7FF,
                "extended": f.is_extended,
            }
            for f in (*self.rx_frames, *self.watch_frames)
        ]

    def open(self) -> None:
        """Open the bus with the receive filters; raises InitializationError."""
        if self._factory is not None:
            try:
                self.bus = self._factory(self.filters)
            except (can.CanError, OSError, ValueError) as exc:
                raise InitializationError(f"cannot open CAN bus: {exc}") from exc
        else:
            # Interfaces that filter before recv() get the filters; on the others python-can
            # filters in recv(), where a rejected frame ends a recv(timeout=0) early, so the
            # id lookup in drain() does the filtering instead.
            use = self.cfg.interface in TRANSPORT_FILTERING
            self.bus = open_bus(self.cfg, can_filters=self.filters if use else None)

    def close(self) -> None:
        """Shut the bus down (idempotent)."""
        bus, self.bus = self.bus, None
        if bus is not None:
            bus.shutdown()

    def reset(self, t: float) -> None:
        """Restart every receiver's counter tracking and timeout at loop time ``t`` [s]."""
        for r in self.receivers.values():
            r.reset(t)

    def drain(self, t: float, on_frame: FrameHandler, on_other: OtherHandler | None = None) -> bool:
        """Read everything queued, without blocking; ``on_frame(id, data)`` for each frame
        that passes its E2E check, ``on_other(id, data, status)`` (if given) for each
        one that fails it and for each watched frame (status None). Returns False if
        receiving failed. Never raises."""
        bus = self.bus
        if bus is None:
            return False
        receivers = self.receivers
        ok_status = E2EStatus.OK
        while True:
            try:
                msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError):
                self.rx_errors += 1
                return False
            if msg is None:
                return True
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            arb = msg.arbitration_id
            rx = receivers.get(arb)
            if rx is None:
                if arb in self.watched and on_other is not None:
                    on_other(arb, msg.data, None)
                else:
                    self.unexpected += 1
                continue
            status = rx.check(msg.data, t)
            if status is ok_status:
                on_frame(arb, msg.data)
            elif on_other is not None:
                on_other(arb, msg.data, status)

    def _on_error_frame(self, msg: can.Message) -> None:
        self.error_frames += 1
        cls = msg.arbitration_id
        if cls & CAN_ERR_BUSOFF:
            if not self.bus_off:
                self.bus_off_events += 1
            self.bus_off = True
        if cls & CAN_ERR_RESTARTED:
            self.bus_off = False

    def send(self, msg: can.Message) -> bool:
        """Send one frame; a full queue (ENOBUFS) or other failure is counted, not raised."""
        bus = self.bus
        if bus is None:
            self.tx_errors += 1
            return False
        try:
            bus.send(msg, timeout=0.0)
        except can.CanOperationError as exc:
            code = getattr(exc, "error_code", None)
            if code == errno.ENOBUFS or "ENOBUFS" in str(exc) or "No buffer space" in str(exc):
                self.tx_drops += 1
            else:
                self.tx_errors += 1
            return False
        except OSError as exc:
            if exc.errno == errno.ENOBUFS:
                self.tx_drops += 1
            else:
                self.tx_errors += 1
            return False
        except can.CanError:
            self.tx_errors += 1
            return False
        return True

    def begin_batch(self) -> None:
        """Collect the frames sent until :meth:`end_batch` into one transport message,
        where the bus can (zenoh: :meth:`drivers.zenoh_can.ZenohBus.cork`) and
        ``[bus] tx_batch`` allows it; elsewhere (SocketCAN) frames go out one by one."""
        cork = getattr(self.bus, "cork", None) if self.cfg.tx_batch else None
        if cork is not None:
            cork()
            self._batching = True

    def end_batch(self) -> bool:
        """Send the batch; a failure counts each of its frames as a transmit error."""
        if not self._batching:
            return True
        self._batching = False
        bus = self.bus
        if bus is None:
            return False
        n = getattr(bus, "corked_frames", 0)
        try:
            bus.uncork()  # type: ignore[attr-defined]
        except (can.CanError, OSError):
            self.tx_errors += max(1, n)
            return False
        return True

    def send_error_frame(self, bus_off: bool = False) -> bool:
        """Put a synthetic error frame on the bus (plant fault injection; zenoh/virtual)."""
        return self.send(error_frame(bus_off=bus_off))
