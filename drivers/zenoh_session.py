"""Opening a configured zenoh session (shared by the CAN transport and the operator interface).

Defaults for one machine: peer mode, multicast scouting off, explicit loopback
listen/connect endpoints. Peers do not relay for each other: either every pair of peers
is connected explicitly, or gossip scouting is switched on.

Security (docs/security.md): with ``security = "mtls"`` (the default) every link is TLS
with mutual authentication: each side presents the certificate of its role
(``<keys>/<role>.pem`` and ``.key``, the certificate's common name is the role name)
and accepts only peers whose certificate the rig's CA (``<keys>/ca.pem``) signed; a
connecting side also checks the listener's certificate names its address. On top,
each session enforces zenoh access control (default deny) with the :class:`Grant` list
its owner passes to :func:`open_session`: what each remote role may do on which key
expressions, in both directions. A peer without a grant can neither send nor receive
anything through the session. ``security = "none"`` (plain TCP, no access control) is
an explicit choice. A listen endpoint off loopback needs ``allow_remote = true``.

A session that has declared a callback subscriber must be closed (``session.close()``),
or the process hangs at exit; :func:`open_session` returns a plain session, and
:func:`closing_session` is a context manager that always closes it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from roller_rig.rig.config import bounded
from roller_rig.rig.errors import ConfigError, InitializationError

ROLES = ("daemon", "gateway", "operator", "observer", "fault")
"""The identities of the rig's zenoh peers (a certificate's common name is its role):
daemon (the controller: torque frames, controller heartbeat, the operator interface),
gateway (the plant simulator or the real CAN gateway: sensor, converter and error
frames), operator (may command the daemon), observer (may read telemetry and status),
fault (the plant simulator's fault-injection port; tests only)."""
CA_FILE = "ca.pem"
"""The CA certificate in a keys folder."""
KEYS_ENV = "ROLLER_RIG_KEYS"
"""Environment variable naming the keys folder when the configuration leaves it empty."""
DEFAULT_KEYS_DIR = "~/.config/roller-rig/keys"
"""The keys folder when neither the configuration nor ROLLER_RIG_KEYS names one."""
ACL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""zenoh 1.10's access-control message kinds."""
SECURE_PROTOCOLS = ("tls", "quic")
"""Endpoint protocols that carry TLS."""


def key_files(folder: str | Path, role: str) -> tuple[Path, Path]:
    """(certificate, private key) of ``role`` in keys folder ``folder``."""
    d = Path(folder)
    return d / f"{role}.pem", d / f"{role}.key"


def resolve_keys_dir(keys: str) -> Path:
    """The keys folder: ``keys`` if given, else $ROLLER_RIG_KEYS, else DEFAULT_KEYS_DIR
    (``~`` expanded)."""
    return Path(keys or os.environ.get(KEYS_ENV, "") or DEFAULT_KEYS_DIR).expanduser()


def _host(endpoint: str) -> str:
    addr = endpoint.partition("/")[2].split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:].partition("]")[0]
    return addr.rpartition(":")[0] if ":" in addr else addr


def is_loopback(endpoint: str) -> bool:
    """True if ``endpoint`` (``proto/host:port``) names a loopback address or localhost."""
    host = _host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True, slots=True)
class Grant:
    """What remote peers of some roles may do through a session.

    roles: the remote roles (certificate common names, of ROLES); messages: zenoh
    access-control message kinds (of ACL_MESSAGES); keys: key expressions. A grant
    applies in both directions (ingress and egress).
    """

    roles: tuple[str, ...]
    messages: tuple[str, ...]
    keys: tuple[str, ...]

    def __post_init__(self) -> None:
        bad = [r for r in self.roles if r not in ROLES] + [
            m for m in self.messages if m not in ACL_MESSAGES
        ]
        if bad or not self.roles or not self.messages or not self.keys:
            raise ConfigError(
                f"grant {self.roles} {self.messages} {self.keys}: needs roles of "
                f"{', '.join(ROLES)}, messages of {', '.join(ACL_MESSAGES)} and key "
                f"expressions (unknown: {', '.join(bad) or 'none'})"
            )


def acl_document(grants: Sequence[Grant]) -> dict[str, Any]:
    """zenoh's ``access_control`` table for ``grants``: enabled, default deny."""
    roles = sorted({r for g in grants for r in g.roles})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": f"grant{i}",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(g.messages),
                "key_exprs": list(g.keys),
            }
            for i, g in enumerate(grants)
        ],
        "subjects": [{"id": f"role-{r}", "cert_common_names": [r]} for r in roles],
        "policies": [
            {
                "id": f"policy{i}",
                "rules": [f"grant{i}"],
                "subjects": [f"role-{r}" for r in g.roles],
            }
            for i, g in enumerate(grants)
        ],
    }


@dataclass(frozen=True, slots=True)
class ZenohSessionConfig:
    """How a process joins the zenoh network.

    mode: "peer" (direct links, no router) or "client" (through a router).
    listen / connect: zenoh endpoints, e.g. "tls/127.0.0.1:7460" ("tcp/..." only with
        security "none").
    multicast_scouting: discover peers by UDP multicast (off on a shared machine).
    gossip_scouting: let peers tell each other about further peers (relaying discovery).
    tx_queue_size: batches each of zenoh's data_high and data transmit queues holds
        (zenoh's default is 2).
    drop_wait_s: how long a put with congestion control DROP waits for room in a full
        transmit queue before it drops the message [s] (zenoh's default, 1 ms, kept).
    security: "mtls" (TLS with mutual authentication and access control, the default)
        or "none" (plain links, no authentication, no access control: anyone who can
        reach the endpoint can read and write everything).
    keys: the keys folder (absolute or starting with ``~``; "" = $ROLLER_RIG_KEYS, else
        ~/.config/roller-rig/keys); ``rig keys init`` creates it.
    role: this process's identity, of ROLES: its certificate is ``<keys>/<role>.pem``.
    allow_remote: admit listen endpoints off loopback (reachable from other machines).
    """

    mode: str = bounded(choices=("peer", "client"), default="peer")
    listen: tuple[str, ...] = bounded(default=())
    connect: tuple[str, ...] = bounded(default=())
    multicast_scouting: bool = bounded(default=False)
    gossip_scouting: bool = bounded(default=False)
    tx_queue_size: int = bounded(ge=1, le=1024, default=16)
    drop_wait_s: float = bounded(ge=0.0, le=1.0, unit="s", default=1e-3)
    security: str = bounded(choices=("mtls", "none"), default="mtls")
    keys: str = bounded(default="")
    role: str = bounded(choices=ROLES, default="daemon")
    allow_remote: bool = bounded(default=False)

    def __post_init__(self) -> None:
        for ep in (*self.listen, *self.connect):
            proto, sep, addr = ep.partition("/")
            if not sep or not proto or not addr:
                raise ConfigError(
                    f"zenoh endpoint {ep!r} is not of the form <protocol>/<address>, "
                    "e.g. 'tls/127.0.0.1:7460'"
                )
            if self.security == "mtls" and proto not in SECURE_PROTOCOLS:
                raise ConfigError(
                    f"zenoh endpoint {ep!r} is not encrypted but security = 'mtls': use "
                    f"'tls/{addr}', or set security = 'none' to run without "
                    "authentication and access control"
                )
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh mode 'client' needs at least one 'connect' endpoint")
        if self.role not in ROLES:
            raise ConfigError(f"zenoh role {self.role!r} is not one of {', '.join(ROLES)}")
        remote = [ep for ep in self.listen if not is_loopback(ep)]
        if remote and not self.allow_remote:
            raise ConfigError(
                f"zenoh listen endpoint(s) {', '.join(remote)} are not on loopback: other "
                "machines could connect; set allow_remote = true in this zenoh table to "
                "listen there (docs/security.md)"
            )
        if self.keys and not (self.keys.startswith("~") or Path(self.keys).is_absolute()):
            raise ConfigError(
                f"zenoh keys folder {self.keys!r} must be absolute or start with '~'"
            )

    @property
    def keys_dir(self) -> Path:
        """The keys folder this session reads (:func:`resolve_keys_dir`)."""
        return resolve_keys_dir(self.keys)

    def mirrored(self, role: str) -> ZenohSessionConfig:
        """The configuration of the other side of a two-peer link, with identity
        ``role``: it connects to what this side listens on (and listens nowhere)."""
        return dataclasses.replace(
            self,
            listen=(),
            connect=self.listen + self.connect if self.mode == "peer" else self.connect,
            role=role,
        )


def _tls_files(cfg: ZenohSessionConfig) -> tuple[Path, Path, Path]:
    d = cfg.keys_dir
    cert, key = key_files(d, cfg.role)
    missing = [p for p in (d / CA_FILE, cert, key) if not p.is_file()]
    if missing:
        raise InitializationError(
            f"zenoh security 'mtls': missing {', '.join(map(str, missing))} (role "
            f"{cfg.role!r}); create development keys with `rig keys init {d}` "
            "(docs/security.md)"
        )
    return d / CA_FILE, cert, key


def make_config(cfg: ZenohSessionConfig, grants: Sequence[Grant] = ()) -> Any:
    """A ``zenoh.Config`` for ``cfg``; with security "mtls", TLS from the keys folder
    and access control from ``grants`` (no grant: no remote peer may do anything)."""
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
    if cfg.security == "mtls":
        ca, cert, key = _tls_files(cfg)
        tls = {
            "root_ca_certificate": str(ca),
            "listen_certificate": str(cert),
            "listen_private_key": str(key),
            "connect_certificate": str(cert),
            "connect_private_key": str(key),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        conf.insert_json5("transport/link/tls", json.dumps(tls))
        conf.insert_json5("access_control", json.dumps(acl_document(grants)))
    return conf


def open_session(cfg: ZenohSessionConfig, grants: Sequence[Grant] = ()) -> Any:
    """Open a zenoh session; failure (e.g. a listen port in use, missing keys) is an
    InitializationError. ``grants``: what remote roles may do (security "mtls").

    The caller must call ``close()`` on it (see the module docstring).
    """
    conf = make_config(cfg, grants)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError and config errors
        raise InitializationError(
            f"cannot open zenoh session (mode {cfg.mode}, security {cfg.security}, role "
            f"{cfg.role}, listen {list(cfg.listen)}, connect {list(cfg.connect)}): {exc}"
        ) from exc


@contextlib.contextmanager
def closing_session(cfg: ZenohSessionConfig, grants: Sequence[Grant] = ()) -> Iterator[Any]:
    """``with closing_session(cfg) as session:`` -- closed on every exit path."""
    session = open_session(cfg, grants)
    try:
        yield session
    finally:
        session.close()
