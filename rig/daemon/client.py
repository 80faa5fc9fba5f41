"""The operator's side of the daemon's zenoh interface (docs/operator.md), used by
``rig ctl``, the demo and the tests: find the daemon, send commands, read the status,
subscribe to telemetry. The key expressions and payloads are those of
rig/daemon/operator.py.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from roller_rig.drivers.zenoh_session import ACL_MESSAGES, Grant, open_session
from roller_rig.rig.daemon.commands import COMMANDS, STOP_COMMANDS
from roller_rig.rig.daemon.config import OperatorConfig
from roller_rig.rig.errors import OperationError


class OperatorClient:
    """The operator's side: find the daemon, send commands, read the status.

    config: the daemon's ``[operator]`` table; its zenoh endpoints are mirrored (the
    client connects to what the daemon listens on) unless ``connect`` is given.
    role: the client's identity (its certificate, docs/security.md): "operator" may
    command, "observer" may only read. The session accepts traffic on the operator
    keys only from a peer with the daemon's certificate.

    Every query carries the session's id as its source info: the daemon names the
    sender by it in its logs and rate-limits per sender (a declared identity, not an
    authenticated one).
    """

    def __init__(
        self, config: OperatorConfig, connect: tuple[str, ...] = (), role: str = "operator"
    ) -> None:
        self.cfg = config
        z = config.zenoh.mirrored(role)
        if connect:
            z = dataclasses.replace(z, connect=connect)
        self.zenoh = z
        self.session: Any = open_session(
            z, (Grant(("daemon",), ACL_MESSAGES, (config.key("**"),)),)
        )
        self._sn = itertools.count(1)

    def close(self) -> None:
        """Close the session (always, in ``finally``)."""
        session, self.session = self.session, None
        if session is not None:
            session.close()

    def __enter__(self) -> OperatorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _no_daemon(self, key: str, wait_s: float) -> OperationError:
        return OperationError(
            f"no rig daemon answering on {key} within {wait_s:g} s "
            f"(connecting to {', '.join(self.zenoh.connect) or 'nothing'}; is `rig run` up?)"
        )

    def wait_for_daemon(self, wait_s: float = 2.0) -> None:
        """Wait until the daemon's liveliness token is visible; OperationError if not."""
        key = self.cfg.key("alive")
        deadline = time.monotonic() + wait_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise self._no_daemon(key, wait_s)
            for reply in self.session.liveliness().get(key, timeout=min(left, 0.5)):
                if reply.ok is not None:
                    return
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))

    def _get(self, key: str, payload: str, timeout_s: float) -> dict[str, Any]:
        info = zenoh.SourceInfo(self.session.id, next(self._sn))
        for reply in self.session.get(key, payload=payload, timeout=timeout_s, source_info=info):
            if reply.ok is not None:
                doc = json.loads(reply.ok.payload.to_string())
                if not isinstance(doc, dict):
                    raise OperationError(f"{key}: unexpected answer {doc!r}")
                return doc
            raise OperationError(f"{key}: error reply: {reply.err.payload.to_string()}")
        raise self._no_daemon(key, timeout_s)

    def command(
        self, name: str, arguments: Mapping[str, Any] | None = None, wait_s: float = 2.0
    ) -> dict[str, Any]:
        """Send command ``name`` (see :data:`COMMANDS`) and return the daemon's answer
        (keys: command, accepted, reason, state, ...). OperationError if no daemon
        answers within ``wait_s`` [s] (plus the daemon's command timeout). A stop
        (estop, quickstop) is sent at once, without waiting for the daemon's token
        first."""
        if name not in COMMANDS:
            raise OperationError(f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
        if name not in STOP_COMMANDS:
            self.wait_for_daemon(wait_s)
        return self._get(
            self.cfg.key(f"cmd/{name}"),
            json.dumps(dict(arguments or {})),
            wait_s + self.cfg.command_timeout_s,
        )

    def status(self, wait_s: float = 2.0) -> dict[str, Any]:
        """The daemon's status document; OperationError if the daemon refused the
        query (e.g. the rate limit)."""
        self.wait_for_daemon(wait_s)
        doc = self._get(self.cfg.key("status"), "", wait_s)
        if doc.get("accepted") is False:
            raise OperationError(f"status refused: {doc.get('reason')}")
        return doc

    def subscribe(self, suffix: str, callback: Callable[[dict[str, Any]], None]) -> Any:
        """Subscribe to ``P/<suffix>`` (e.g. "telemetry/state") with a JSON callback."""

        def on_sample(sample: Any) -> None:
            callback(json.loads(sample.payload.to_string()))

        return self.session.declare_subscriber(self.cfg.key(suffix), on_sample)
