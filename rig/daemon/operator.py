"""The zenoh operator interface of the rig daemon (docs/operator.md).

:class:`OperatorInterface` runs one thread beside the control loop, on its own zenoh
session. It answers commands on queryables (so the caller gets "accepted" or
"refused" with the reason), publishes telemetry, heartbeat and events, and holds a
liveliness token. None of it runs on the loop thread: commands reach the loop through
the daemon's handoffs (:meth:`rig.daemon.Daemon.submit`, a deque, and
:meth:`rig.daemon.Daemon.set_reference`, a single-slot latest value), and a command
that needs the loop's decision (enable, disable, quickstop, reset, estop) is answered
when the loop has decided, or refused after ``command_timeout_s``.

Key expressions, ``P`` = ``[operator] key_prefix`` (default ``rig/daemon``):

=====================  =========  =====================================================
``P/cmd/<command>``    queryable  enable, disable, quickstop, reset, estop, ref, record
``P/status``           queryable  the full status document
``P/telemetry/state``  publisher  state, torques, references, measurement (20 Hz)
``P/telemetry/loop``   publisher  loop statistics summary (1 Hz)
``P/telemetry/recorder`` publisher recorder status (1 Hz and on every change of state)
``P/telemetry/bus``    publisher  bus health (1 Hz)
``P/events/transition`` publisher every state transition with its reason
``P/events/warning``   publisher  loop warnings, recorder failures
``P/heartbeat``        publisher  application heartbeat with the loop's cycle count
``P/alive``            liveliness the daemon's token
=====================  =========  =====================================================

Payloads are JSON objects (UTF-8). :class:`rig.daemon.client.OperatorClient` is the
other side, used by ``rig ctl``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from roller_rig.drivers.zenoh_session import Grant, open_session
from roller_rig.rig.daemon.config import OperatorConfig
from roller_rig.rig.daemon.cycle import LoopCommand
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.errors import OperationError, RigError
from roller_rig.rig.runtime.rt import set_helper_rt

LOOP_COMMANDS: Mapping[str, Request] = {
    "enable": Request.ENABLE,
    "disable": Request.DISABLE,
    "quickstop": Request.QUICKSTOP,
    "reset": Request.RESET,
    "estop": Request.ESTOP,
}
"""Commands the loop decides (through the safety state machine)."""
COMMANDS = (*LOOP_COMMANDS, "ref", "record")
"""Every command word of ``P/cmd/<command>``."""
BRIDGES = ("f", "r", "both")
READ_KEYS = ("telemetry/**", "events/**", "heartbeat")
"""Publishers every authenticated operator or observer may subscribe to."""


def operator_grants(cfg: OperatorConfig) -> tuple[Grant, ...]:
    """Access control of the daemon's operator session (docs/security.md): the
    operator role may send commands (``P/cmd/*``); operator and observer may read the
    status, subscribe to telemetry, events and heartbeat, and see the liveliness token.
    Any other peer gets nothing."""
    both = ("operator", "observer")
    queries = ("query", "declare_queryable", "reply")
    return (
        Grant(("operator",), queries, (cfg.key("cmd/*"),)),
        Grant(both, queries, (cfg.key("status"),)),
        Grant(both, ("put", "declare_subscriber"), tuple(cfg.key(k) for k in READ_KEYS)),
        Grant(
            both,
            ("liveliness_token", "declare_liveliness_subscriber", "liveliness_query"),
            (cfg.key("alive"),),
        ),
    )


@dataclass(frozen=True, slots=True)
class Answer:
    """The answer to one operator command.

    accepted: the command was carried out; reason: why (or what was done); state: the
    safety state after it; extra: command-specific values (e.g. the new reference).
    """

    command: str
    accepted: bool
    reason: str
    state: str
    extra: Mapping[str, Any]

    def to_json(self) -> str:
        return json.dumps(
            {
                "command": self.command,
                "accepted": self.accepted,
                "reason": self.reason,
                "state": self.state,
                **self.extra,
            }
        )

    def __str__(self) -> str:
        return ("accepted: " if self.accepted else "refused: ") + self.reason


def check_reference(
    cfg: OperatorConfig,
    current: tuple[float, float],
    bridge: str,
    y: object,
    relative: bool = False,
) -> tuple[bool, str, tuple[float, float]]:
    """Validate a reference command against the range limit.

    current: the operator's present reference (y_ref_f, y_ref_r) [m]; bridge: "f", "r"
    or "both"; y: the requested lateral reference [m], or with ``relative`` the step
    added to the present one [m]. Returns (accepted, reason, new reference). The slew
    limit is not a refusal: the loop ramps to the new reference at ``y_ref_rate_m_s``
    and the reason says how long that takes.
    """
    if bridge not in BRIDGES:
        return False, f"bridge must be one of {', '.join(BRIDGES)}, got {bridge!r}", current
    if isinstance(y, bool) or not isinstance(y, (int, float)) or not math.isfinite(y):
        return False, f"y must be a finite number in metres, got {y!r}", current
    y = float(y)
    lim = cfg.y_ref_limit_m
    new = (
        (current[0] + y if relative else y) if bridge in ("f", "both") else current[0],
        (current[1] + y if relative else y) if bridge in ("r", "both") else current[1],
    )
    bad = [
        f"{name} = {v * 1e3:.3f} mm"
        for name, v, b in (("y_ref_f", new[0], "f"), ("y_ref_r", new[1], "r"))
        if bridge in (b, "both") and abs(v) > lim
    ]
    if bad:
        return (
            False,
            f"{' and '.join(bad)} would be outside the reference range "
            f"+-{lim * 1e3:.3f} mm (operator.y_ref_limit_m)",
            current,
        )
    change = max(abs(new[0] - current[0]), abs(new[1] - current[1]))
    rate = cfg.y_ref_rate_m_s
    reason = (
        f"y_ref_f {current[0] * 1e3:.3f} -> {new[0] * 1e3:.3f} mm, "
        f"y_ref_r {current[1] * 1e3:.3f} -> {new[1] * 1e3:.3f} mm; "
        f"slew-limited to {rate * 1e3:.1f} mm/s, reached in {change / rate:.3f} s"
    )
    return True, reason, new


def _payload_text(query: Any) -> str:
    p = query.payload
    return p.to_string() if p is not None else ""


def parse_arguments(text: str) -> dict[str, Any]:
    """A command's JSON payload as a dict ("" = no arguments); ValueError if malformed."""
    if not text.strip():
        return {}
    value = json.loads(text)
    if not isinstance(value, dict):
        raise ValueError(f"the payload must be a JSON object, got {text!r}")
    return value


class _Pending:
    __slots__ = ("arguments", "cmd", "deadline", "name", "query")

    def __init__(
        self, query: Any, name: str, arguments: str, cmd: LoopCommand, deadline: float
    ) -> None:
        self.query = query
        self.name = name
        self.arguments = arguments
        self.cmd = cmd
        self.deadline = deadline


class OperatorInterface:
    """The daemon's operator interface: one thread, one zenoh session.

    daemon: the running daemon; config: the ``[operator]`` table (default: the daemon's).
    :meth:`open` declares everything and starts the thread; :meth:`close` stops it and
    closes the session (always call it, in ``finally``: a process with an open session
    hangs at exit).
    """

    def __init__(self, daemon: Daemon, config: OperatorConfig | None = None) -> None:
        self.daemon = daemon
        self.cfg = config if config is not None else daemon.config.operator
        self.session: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pending: list[_Pending] = []
        self._pubs: dict[str, Any] = {}
        self._decls: list[Any] = []
        self._heartbeat_seq = 0
        self._recorder_state = ""
        self.errors = 0
        """Exceptions caught in the operator thread (each also an event)."""

    # -- lifecycle ----------------------------------------------------------------------
    def open(self) -> None:
        """Open the session, declare queryables, publishers and the token, start the thread.

        Raises :class:`rig.errors.InitializationError` when the session cannot be opened
        (e.g. the listen port is taken).
        """
        cfg = self.cfg
        self.session = open_session(cfg.zenoh, operator_grants(cfg))
        try:
            s = self.session
            self._cmd_q = s.declare_queryable(cfg.key("cmd/*"))
            self._status_q = s.declare_queryable(cfg.key("status"))
            self._decls += [self._cmd_q, self._status_q]
            for name in (
                "telemetry/state",
                "telemetry/loop",
                "telemetry/recorder",
                "telemetry/bus",
                "events/transition",
                "events/warning",
                "heartbeat",
            ):
                pub = s.declare_publisher(cfg.key(name))
                self._pubs[name] = pub
                self._decls.append(pub)
            self._token = s.liveliness().declare_token(cfg.key("alive"))
            self._decls.append(self._token)
        except Exception:
            self.session.close()
            self.session = None
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rig-operator", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread, answer what is pending, undeclare and close the session."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        session, self.session = self.session, None
        if session is None:
            return
        try:
            for p in self._pending:
                p.cmd.cancelled = True
                self._reply(
                    p.query,
                    Answer(
                        p.name, False, "the daemon is shutting down", self.daemon.state().name, {}
                    ),
                )
            self._pending.clear()
            for d in reversed(self._decls):
                try:
                    d.undeclare()
                except Exception:  # already gone with the session; closing anyway
                    self.errors += 1
            self._decls.clear()
        finally:
            session.close()

    # -- the thread ---------------------------------------------------------------------
    def _run(self) -> None:
        d = self.daemon
        if d.loop.apply_rt:
            r = set_helper_rt(d.config.loop, "operator thread")
            if r is not None:
                d.events.append(f"rt: {r}")
        cfg = self.cfg
        tel_period = 1.0 / cfg.telemetry_rate_hz
        now = time.monotonic()
        next_tel = now
        next_stats = now + cfg.loop_stats_period_s
        next_hb = now
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                self._serve(now)
                self._answer_pending(now)
                self._publish_transitions()
                self._watch_recorder()
                if now >= next_tel:
                    self._publish("telemetry/state", self.daemon.telemetry())
                    next_tel = (
                        next_tel + tel_period if now - next_tel < tel_period else (now + tel_period)
                    )
                if now >= next_hb:
                    self._heartbeat()
                    next_hb = now + cfg.heartbeat_period_s
                if now >= next_stats:
                    self._periodic()
                    next_stats = now + cfg.loop_stats_period_s
            except Exception as exc:  # never let the operator thread die silently
                self.errors += 1
                self.daemon.events.append(f"operator interface error: {type(exc).__name__}: {exc}")
            self._stop.wait(cfg.poll_interval_s)

    def _publish(self, name: str, doc: Mapping[str, Any]) -> None:
        self._pubs[name].put(json.dumps(doc))

    def _heartbeat(self) -> None:
        d = self.daemon
        self._heartbeat_seq += 1
        self._publish(
            "heartbeat",
            {
                "seq": self._heartbeat_seq,
                "cycles": d.cycle.cycles,
                "state": d.state().name,
                "loop_running": d.loop_alive,
                "wall_time": time.time(),
            },
        )

    def _periodic(self) -> None:
        d = self.daemon
        summary = d.stats_summary()
        if summary is not None:
            self._publish("telemetry/loop", summary.as_dict())
            d.record_loop_stats(summary)
            for w in d.loop_warnings(summary):
                self._warn(w)
        self._publish("telemetry/recorder", asdict(d.recorder_status()))
        bus = d.bus_health()
        if bus is not None:
            self._publish("telemetry/bus", bus)

    def _warn(self, text: str) -> None:
        self._publish("events/warning", {"warning": text, "wall_time": time.time()})
        self.daemon.events.append(f"warning: {text}")

    def _watch_recorder(self) -> None:
        st = self.daemon.recorder_status()
        if st.state != self._recorder_state:
            self._recorder_state = st.state
            self._publish("telemetry/recorder", asdict(st))
            if st.state == "failed":
                self._warn(f"recording failed, the rig keeps running: {st.error}")

    def _publish_transitions(self) -> None:
        q = self.daemon.transitions
        while q:
            t_ns, tr = q.popleft()
            doc = {
                "t_ns": t_ns,
                "from_state": tr.from_state.name,
                "to_state": tr.to_state.name,
                "reason": tr.reason,
            }
            self._publish("events/transition", doc)
            self.daemon.events.append(
                f"state {tr.from_state.name} -> {tr.to_state.name}: {tr.reason}"
            )

    # -- queries ------------------------------------------------------------------------
    def _reply(self, query: Any, answer: Answer, arguments: str = "") -> None:
        try:
            query.reply(query.key_expr, answer.to_json())
        finally:
            query.drop()
        self.daemon.record_operator(answer.command, arguments, answer.accepted, answer.reason)

    def _serve(self, now: float) -> None:
        while True:
            q = self._status_q.try_recv()
            if q is None:
                break
            try:
                q.reply(q.key_expr, json.dumps(self.daemon.status(), default=str))
            finally:
                q.drop()
        while True:
            q = self._cmd_q.try_recv()
            if q is None:
                break
            self._command(q, now)

    def _command(self, query: Any, now: float) -> None:
        name = str(query.key_expr).rsplit("/", 1)[-1]
        d = self.daemon
        text = _payload_text(query)
        try:
            args = parse_arguments(text)
        except ValueError as exc:
            self._reply(query, Answer(name, False, f"bad payload: {exc}", d.state().name, {}))
            return
        if name in LOOP_COMMANDS:
            if not d.loop_alive:
                self._reply(
                    query,
                    Answer(name, False, "the control loop is not running", d.state().name, {}),
                )
                return
            cmd = d.submit(LOOP_COMMANDS[name])
            self._pending.append(_Pending(query, name, text, cmd, now + self.cfg.command_timeout_s))
            return
        if name == "ref":
            answer = self._ref(args)
        elif name == "record":
            answer = self._record(args)
        else:
            answer = Answer(
                name,
                False,
                f"unknown command {name!r}; known: {', '.join(COMMANDS)}",
                d.state().name,
                {},
            )
        self._reply(query, answer, text)

    def _answer_pending(self, now: float) -> None:
        if not self._pending:
            return
        keep: list[_Pending] = []
        for p in self._pending:
            result = p.cmd.result
            if result is not None:
                state = p.cmd.state
                self._reply(
                    p.query,
                    Answer(
                        p.name,
                        result.accepted,
                        result.reason if not result.accepted or result.reason else "ok",
                        state.name if state is not None else self.daemon.state().name,
                        {},
                    ),
                    p.arguments,
                )
            elif now >= p.deadline:
                p.cmd.cancelled = True
                self._reply(
                    p.query,
                    Answer(
                        p.name,
                        False,
                        f"no decision from the control loop within {self.cfg.command_timeout_s} s",
                        self.daemon.state().name,
                        {},
                    ),
                    p.arguments,
                )
            else:
                keep.append(p)
        self._pending = keep

    def _ref(self, args: Mapping[str, Any]) -> Answer:
        d = self.daemon
        unknown = sorted(set(args) - {"y", "bridge", "relative"})
        if unknown or "y" not in args:
            return Answer(
                "ref",
                False,
                'expected arguments {"y": metres, "bridge": '
                '"f"|"r"|"both", "relative": false}'
                + (f"; unknown: {', '.join(unknown)}" if unknown else ""),
                d.state().name,
                {},
            )
        ok, reason, new = check_reference(
            self.cfg,
            d.reference_target,
            str(args.get("bridge", "both")),
            args["y"],
            bool(args.get("relative", False)),
        )
        if ok:
            d.set_reference(*new)
            state = d.state()
            if state is not State.RUNNING:
                reason += f" (state {state.name}: no torque until enabled)"
        return Answer("ref", ok, reason, d.state().name, {"y_ref_f": new[0], "y_ref_r": new[1]})

    def _record(self, args: Mapping[str, Any]) -> Answer:
        d = self.daemon
        rec = d.recorder
        action = args.get("action")
        state = d.state().name
        if action == "start":
            tag = args.get("tag")
            if tag is not None and not isinstance(tag, str):
                return Answer("record", False, f"tag must be a string, got {tag!r}", state, {})
            try:
                path = rec.start(tag=tag)
            except RigError as exc:
                return Answer("record", False, str(exc), state, {})
            return Answer("record", True, f"recording to {path}", state, {"path": str(path)})
        if action == "stop":
            if not rec.recording:
                st = rec.status()
                why = f": {st.error}" if st.error else ""
                return Answer(
                    "record", False, f"not recording (recorder {st.state}{why})", state, {}
                )
            try:
                st = rec.stop()
            except OperationError as exc:
                return Answer("record", False, str(exc), state, {})
            return Answer(
                "record",
                st.state == "stopped",
                f"recording {st.state}: {st.path}, {st.written} messages written, "
                f"{st.dropped} dropped" + (f"; {st.error}" if st.error else ""),
                state,
                {"path": st.path},
            )
        return Answer(
            "record", False, f"action must be 'start' or 'stop', got {action!r}", state, {}
        )
