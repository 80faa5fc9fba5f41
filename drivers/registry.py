"""Choosing the bus transport by name, from the ``[bus]`` configuration table.

``interface`` is any python-can interface name: its built-in ones (``socketcan`` for
vcan and real adapters, ``virtual`` for in-process tests, ...) and the plug-ins of the
``can.interface`` entry-point group, among them this project's ``zenoh``
(:mod:`drivers.zenoh_can`). An unknown name is refused with the list of known ones.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import can.interfaces

from roller_rig.drivers.zenoh_session import ZenohSessionConfig
from roller_rig.rig.config import CONFIG_DIR, bounded, config_file, from_table, load_toml
from roller_rig.rig.errors import ConfigError, InitializationError

DEFAULT_BUS_TOML = CONFIG_DIR / "bus.toml"


def known_interfaces() -> tuple[str, ...]:
    """Every interface name python-can can open here (entry-point plug-ins included)."""
    return tuple(sorted(can.interfaces.VALID_INTERFACES))


@dataclass(frozen=True, slots=True)
class E2EConfig:
    """Receive-side end-to-end parameters.

    timeout_cycles: a frame is stale after this many of its DBC cycle times without a
    valid copy. max_delta_counter: largest accepted alive-counter step.
    """

    timeout_cycles: float = bounded(gt=1.0, le=1000.0, default=5.0)
    max_delta_counter: int = bounded(ge=1, le=14, default=2)


@dataclass(frozen=True, slots=True)
class BusConfig:
    """The ``[bus]`` table: which transport carries the rig's CAN frames.

    interface: python-can interface name ("socketcan", "virtual", "zenoh", ...).
    channel: "vcan0"/"can0" for socketcan, any name for virtual and zenoh.
    fd: use CAN FD frames. bitrate / data_bitrate: nominal and FD data-phase rates
    [bit/s] (passed to adapters that set them; socketcan takes them from `ip link`).
    dbc: the protocol file, relative to the folder of the bus file unless absolute
    (:func:`bus_config_from_table`; a BusConfig built in code: the package's config/).
    zenoh: the zenoh session of the controller side (the plant side mirrors it).
    """

    interface: str = bounded(choices=known_interfaces(), default="zenoh")
    channel: str = bounded(default="rig0")
    fd: bool = bounded(default=False)
    bitrate: int = bounded(gt=0, le=1_000_000, unit="bit/s", default=1_000_000)
    data_bitrate: int = bounded(gt=0, le=12_000_000, unit="bit/s", default=5_000_000)
    dbc: str = bounded(default="rig.dbc")
    rx_queue_size: int = bounded(ge=16, le=1_000_000, default=4096)
    tx_batch: bool = bounded(default=True)
    """Send each cycle's frames as one transport message where the transport can
    (zenoh); SocketCAN sends frame by frame either way."""
    e2e: E2EConfig = dataclasses.field(default_factory=E2EConfig)
    zenoh: ZenohSessionConfig = dataclasses.field(default_factory=ZenohSessionConfig)

    def __post_init__(self) -> None:
        known = known_interfaces()
        if self.interface not in known:
            raise ConfigError(
                f"unknown bus interface {self.interface!r}; known interfaces: {', '.join(known)}"
            )

    @property
    def dbc_path(self) -> Path:
        """The DBC file as a path (a missing file is a ConfigError)."""
        return config_file(self.dbc, DEFAULT_BUS_TOML, "[bus] dbc")

    def for_plant(self) -> BusConfig:
        """The plant simulator's side of the same bus: zenoh endpoints mirrored, role
        "gateway"."""
        return dataclasses.replace(self, zenoh=self.zenoh.mirrored("gateway"))


def bus_config_from_table(table: Any, source: Path, where: str) -> BusConfig:
    """The BusConfig of a ``[bus]`` table read from file ``source``: its ``dbc`` made
    absolute, relative to the folder of ``source``. ``where`` names the file and table
    for error messages."""
    cfg = from_table(BusConfig, table, where)
    return dataclasses.replace(cfg, dbc=str(config_file(cfg.dbc, source, "[bus] dbc")))


def load_bus_config(path: str | Path | None = None, table: str = "bus") -> BusConfig:
    """Read the ``[bus]`` table of ``path`` (default config/bus.toml)."""
    p = Path(path) if path is not None else DEFAULT_BUS_TOML
    doc = load_toml(p)
    if table not in doc:
        raise ConfigError(f"{p}: missing table [{table}]")
    return bus_config_from_table(doc[table], p, f"{p} [{table}]")


def open_bus(cfg: BusConfig, can_filters: Any = None, **extra: Any) -> can.BusABC:
    """Open the python-can bus ``cfg`` names; failure is an InitializationError."""
    kwargs: dict[str, Any] = {"fd": cfg.fd}
    if cfg.interface == "zenoh":
        kwargs.update(zenoh_config=cfg.zenoh, rx_queue_size=cfg.rx_queue_size)
    elif cfg.interface == "virtual":
        kwargs.update(receive_own_messages=False, rx_queue_size=cfg.rx_queue_size)
        kwargs["protocol"] = can.CanProtocol.CAN_FD if cfg.fd else can.CanProtocol.CAN_20
        del kwargs["fd"]
    elif cfg.interface not in ("socketcan",):
        kwargs.update(bitrate=cfg.bitrate)
        if cfg.fd:
            kwargs.update(data_bitrate=cfg.data_bitrate)
    kwargs.update(extra)
    try:
        bus: can.BusABC = can.Bus(
            interface=cfg.interface, channel=cfg.channel, can_filters=can_filters, **kwargs
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise InitializationError(
            f"cannot open CAN bus {cfg.interface}:{cfg.channel}: {exc}"
        ) from exc
    return bus
