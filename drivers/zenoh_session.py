"""Opening a configured zenoh session (shared by the CAN transport and the operator interface).

Defaults follow /work/shared/facts.md for one machine: peer mode, multicast scouting off,
explicit ``tcp/127.0.0.1`` listen/connect endpoints. Peers do not relay for each other:
either every pair of peers is connected explicitly, or gossip scouting is switched on.

A session that has declared a callback subscriber must be closed (``session.close()``),
or the process hangs at exit; :func:`open_session` returns a plain session, and
:func:`closing_session` is a context manager that always closes it.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import zenoh

from roller_rig.rig.config import bounded
from roller_rig.rig.errors import ConfigError, InitializationError


@dataclass(frozen=True, slots=True)
class ZenohSessionConfig:
    """How a process joins the zenoh network.

    mode: "peer" (direct links, no router) or "client" (through a router).
    listen / connect: zenoh endpoints, e.g. "tcp/127.0.0.1:7460".
    multicast_scouting: discover peers by UDP multicast (off on a shared machine).
    gossip_scouting: let peers tell each other about further peers (relaying discovery).
    tx_queue_size: batches each of zenoh's data_high and data transmit queues holds
        (zenoh's default is 2).
    drop_wait_s: how long a put with congestion control DROP waits for room in a full
        transmit queue before it drops the message [s] (zenoh's default, 1 ms, kept).
    """

    mode: str = bounded(choices=("peer", "client"), default="peer")
    listen: tuple[str, ...] = bounded(default=())
    connect: tuple[str, ...] = bounded(default=())
    multicast_scouting: bool = bounded(default=False)
    gossip_scouting: bool = bounded(default=False)
    tx_queue_size: int = bounded(ge=1, le=1024, default=16)
    drop_wait_s: float = bounded(ge=0.0, le=1.0, unit="s", default=1e-3)

    def __post_init__(self) -> None:
        for ep in (*self.listen, *self.connect):
            proto, sep, addr = ep.partition("/")
            if not sep or not proto or not addr:
                raise ConfigError(
                    f"zenoh endpoint {ep!r} is not of the form <protocol>/<address>, "
                    "e.g. 'tcp/127.0.0.1:7460'"
                )
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh mode 'client' needs at least one 'connect' endpoint")

    def mirrored(self) -> ZenohSessionConfig:
        """The configuration of the other side of a two-peer link: it connects to
        what this side listens on (and listens nowhere)."""
        return ZenohSessionConfig(
            mode=self.mode,
            listen=(),
            connect=self.listen + self.connect if self.mode == "peer" else self.connect,
            multicast_scouting=self.multicast_scouting,
            gossip_scouting=self.gossip_scouting,
            tx_queue_size=self.tx_queue_size,
            drop_wait_s=self.drop_wait_s,
        )


def make_config(cfg: ZenohSessionConfig) -> Any:
    """A ``zenoh.Config`` for ``cfg``."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip_scouting))
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    for prio in ("data_high", "data"):
        conf.insert_json5(f"transport/link/tx/queue/size/{prio}", json.dumps(cfg.tx_queue_size))
    conf.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        json.dumps(round(cfg.drop_wait_s * 1e6)),
    )
    return conf


def open_session(cfg: ZenohSessionConfig) -> Any:
    """Open a zenoh session; failure (e.g. a listen port in use) is an InitializationError.

    The caller must call ``close()`` on it (see the module docstring).
    """
    try:
        return zenoh.open(make_config(cfg))
    except Exception as exc:  # zenoh.ZError and config errors
        raise InitializationError(
            f"cannot open zenoh session (mode {cfg.mode}, listen {list(cfg.listen)}, "
            f"connect {list(cfg.connect)}): {exc}"
        ) from exc


@contextlib.contextmanager
def closing_session(cfg: ZenohSessionConfig) -> Iterator[Any]:
    """``with closing_session(cfg) as session:`` -- closed on every exit path."""
    session = open_session(cfg)
    try:
        yield session
    finally:
        session.close()
