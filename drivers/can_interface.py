"""The lifecycle shared by the CAN hardware interfaces of both ends of the rig's bus.

:class:`CanInterface` is a :class:`drivers.interface.HardwareInterface` around one
:class:`drivers.can_link.CanLink`: ``configure`` opens the bus (behind :class:`TapBus`
when a :data:`FrameTap` is set), ``activate(t)`` resets the subclass's per-run data and
the link's receivers and counters at loop time ``t``, ``cleanup`` closes the bus. A
subclass (:class:`drivers.can_rig.RigCanInterface`,
:class:`drivers.can_plant.PlantCanInterface`) names the frames it consumes and sends and
holds only its own frames' handling: ``_reset_data(t)``, ``_on_frame(id, data)``,
``on_deactivate(t)``, ``read`` (through :meth:`CanInterface._drain`) and ``write``.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable, Iterable
from typing import Any, cast

import can

from roller_rig.drivers.can_link import BusFactory, CanLink, OtherHandler
from roller_rig.drivers.codec import Codec
from roller_rig.drivers.interface import CommandT, HardwareInterface
from roller_rig.drivers.registry import BusConfig

FrameTap = Callable[[can.Message, bool], None]
"""Observer of the raw frames: ``tap(msg, sent)``; ``sent`` is False for a frame read
from the bus (before its E2E check, error frames included), True for a frame sent
(injected error frames included). Called on the thread that calls read/write; it must
not block, raise or keep ``msg`` (the transmit messages are reused)."""


class TapBus:
    """A bus wrapper that shows every received and successfully sent frame to a tap.

    Everything else (``cork``, ``uncork``, ``state``, ...) goes to the wrapped bus.
    """

    def __init__(self, bus: can.BusABC, tap: FrameTap) -> None:
        self.bus = bus
        """The wrapped bus."""
        self.tap = tap

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.tap(msg, False)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        self.tap(msg, True)

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.bus, name)


class CanInterface(HardwareInterface[CommandT]):
    """A hardware interface on the rig's CAN bus; see the module docstring.

    cfg: the ``[bus]`` configuration; codec: the compiled DBC (default: from
    ``cfg.dbc_path``); rx / tx: names of the frames consumed / sent (the link's receive
    filters are exactly the consumed ids); bus_factory: builds the bus from the receive
    filters instead of :func:`drivers.registry.open_bus` (tests); watch: names of frames
    received without an E2E check (:class:`drivers.can_link.CanLink`).

    A subclass that wants the frames failing their E2E check, and the watched ones, sets
    :attr:`_on_other` (a :data:`drivers.can_link.OtherHandler`) in its ``__init__``.

    A subclass calls ``self._reset_data(0.0)`` at the end of its ``__init__``, once its
    own attributes exist.
    """

    def __init__(
        self,
        cfg: BusConfig,
        codec: Codec | None,
        rx: Iterable[str],
        tx: Iterable[str],
        bus_factory: BusFactory | None = None,
        watch: Iterable[str] = (),
    ) -> None:
        super().__init__()
        self.codec = codec if codec is not None else Codec.from_file(cfg.dbc_path)
        self.link = CanLink(cfg, self.codec, rx, tx, bus_factory, watch)
        self._on_other: OtherHandler | None = None
        self.frame_tap: FrameTap | None = None
        """Optional observer of every raw frame in and out (:data:`FrameTap`), e.g. for
        recording; set it before :meth:`configure`. None (the default) costs nothing."""
        self._receivers = tuple(self.link.receivers.values())
        self._t = 0.0

    # -- lifecycle -----------------------------------------------------------------------

    def on_configure(self) -> None:
        self.link.open()
        if self.frame_tap is not None and self.link.bus is not None:
            self.link.bus = cast(can.BusABC, TapBus(self.link.bus, self.frame_tap))

    def on_activate(self, t: float) -> None:
        self._t = t
        self._reset_data(t)
        self.link.reset(t)
        self.link.reset_counters()

    def on_cleanup(self) -> None:
        self.link.close()

    # -- for the subclasses --------------------------------------------------------------

    @abstractmethod
    def _reset_data(self, t: float) -> None:
        """Set the per-run data to its state at activation at loop time ``t`` [s]."""

    @abstractmethod
    def _on_frame(self, frame_id: int, data: bytearray) -> None:
        """Take in one frame that passed its end-to-end check (loop time in ``_t``)."""

    def _drain(self, t: float) -> bool:
        """Take in everything queued at loop time ``t`` [s] through :meth:`_on_frame`,
        then run every receiver's timeout check (counts timeout episodes as they
        happen). False if receiving failed. Never raises."""
        self._t = t
        ok = self.link.drain(t, self._on_frame, self._on_other)
        for r in self._receivers:
            r.stale(t)
        return ok
