"""The zenoh operator interface of the rig daemon (docs/operator.md).

:class:`OperatorInterface` serves the operator beside the control loop, on its own zenoh
session. Nothing of it runs on the loop thread, and nothing an operator sends can make
the emergency stop wait:

* ``P/cmd/estop`` and ``P/cmd/quickstop`` have queryables of their own whose callbacks
  run on zenoh's network thread (``indirect=False``), read no payload, take no lock and
  only store a request number into the daemon's stop slot
  (:meth:`rig.daemon.Daemon.request_stop`), which the loop reads at the start of every
  cycle before its command queue. A thread of their own ("rig-stop") answers them
  once the loop has decided (the slot's decision count advanced), at most
  ``command_timeout_s`` later.
* Every other command arrives on ``P/cmd/**``, whose callback also runs on the network
  thread and only queues the query (up to :data:`COMMAND_BACKLOG`) for one thread
  ("rig-commands"). It lets a stop's key go at once: a stop's query reaches this
  queryable too, and a ``get`` with the default consolidation holds the stop's answer
  until every queryable it reached has finished with it (measured: behind a flood of
  10 000 commands in a channel, estop answers took 184 ms median, 1.6 s p99, though
  the loop had decided within 1.2 ms). "rig-commands" does bounded work per query:
  the sender's rate limit, the payload limits and the parse (rig/daemon/commands.py),
  then either an answer at once (``ref``, refusals), a queued loop command (enable,
  disable, reset: answered by the operator thread when the loop has decided), or a
  recording action handed to the recording worker ("rig-record": Recorder.start and
  Recorder.stop do file I/O and join threads, so they never run on a zenoh or
  operator thread; the answer says "starting"/"stopping" and the status shows the
  outcome).
* ``P/status`` queries are rate-limited in their callback and served by the operator
  thread ("rig-operator"), which also answers queued loop commands and publishes
  telemetry, heartbeat and events.

zenoh runs each callback queryable's callbacks one after the other on one thread (a
callback that blocks delays every later query on that queryable, from any session),
and a callback channel that fills blocks the network link it is fed from: hence the
stop path has its own queryables, and no callback here waits for anything.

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

import collections
import json
import math
import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from zenoh.handlers import Callback

from roller_rig.drivers.zenoh_session import Grant, open_session
from roller_rig.rig.daemon.commands import (
    BRIDGES,
    COMMANDS,
    QUEUED_COMMANDS,
    STOP_COMMANDS,
    Command,
    Refusal,
    parse_command,
)
from roller_rig.rig.daemon.config import OperatorConfig
from roller_rig.rig.daemon.cycle import LoopCommand, StopSlot
from roller_rig.rig.daemon.daemon import Daemon
from roller_rig.rig.daemon.ratelimit import RateLimiter
from roller_rig.rig.daemon.safety import Request, State
from roller_rig.rig.errors import RigError
from roller_rig.rig.runtime.rt import set_helper_rt

__all__ = ["BRIDGES", "COMMANDS", "Answer", "OperatorInterface", "check_reference"]

LOOP_COMMANDS: Mapping[str, Request] = {
    "enable": Request.ENABLE,
    "disable": Request.DISABLE,
    "quickstop": Request.QUICKSTOP,
    "reset": Request.RESET,
    "estop": Request.ESTOP,
}
"""Commands the loop decides (through the safety state machine)."""
COMMAND_BACKLOG = 16384
"""Command queries waiting for the "rig-commands" thread; more are refused as busy at
once (on zenoh's network thread)."""
ANONYMOUS = "anonymous"
"""The sender of a query that carries no source info."""
READ_KEYS = ("telemetry/**", "events/**", "heartbeat")
"""Publishers every authenticated operator or observer may subscribe to."""


def operator_grants(cfg: OperatorConfig) -> tuple[Grant, ...]:
    """Access control of the daemon's operator session (docs/security.md): the
    operator role may send commands (``P/cmd/**``); operator and observer may read the
    status, subscribe to telemetry, events and heartbeat, and see the liveliness token.
    Any other peer gets nothing."""
    both = ("operator", "observer")
    queries = ("query", "declare_queryable", "reply")
    return (
        Grant(("operator",), queries, (cfg.key("cmd/**"),)),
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

    accepted: the command was carried out (or, for a recording action, started);
    reason: why (or what was done); state: the safety state after it; extra:
    command-specific values (e.g. the new reference).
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
        if bridge in (b, "both") and not abs(v) <= lim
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


def query_sender(query: Any) -> str:
    """The sender of a query: the zenoh session id the querier put in its source info
    (:class:`rig.daemon.client.OperatorClient` always does), else ``anonymous``.

    This identity is declared by the querier, not authenticated: a peer may claim any
    session id. It names the sender in logs and keys the rate limit; the rate limit's
    overflow bucket (rig/daemon/ratelimit.py) keeps invented identities from gaining
    anything.
    """
    try:
        info = query.source_info
    except Exception:  # the unstable API may change; the sender is then unknown
        return ANONYMOUS
    if info is None:
        return ANONYMOUS
    return str(info.source_id.zid)


def _payload_bytes(query: Any, limit: int) -> bytes | int:
    """The query's payload, or its length when over ``limit`` (not copied then)."""
    p = query.payload
    if p is None:
        return b""
    n = len(p)
    if n > limit:
        return n
    raw: bytes = p.to_bytes()
    return raw


class _Pending:
    __slots__ = ("arguments", "cmd", "deadline", "name", "query", "sender")

    def __init__(
        self, query: Any, name: str, arguments: str, cmd: LoopCommand, deadline: float,
        sender: str,
    ) -> None:
        self.query = query
        self.name = name
        self.arguments = arguments
        self.cmd = cmd
        self.deadline = deadline
        self.sender = sender


class _StopWait:
    __slots__ = ("arrived", "before", "deadline", "name", "query", "sender", "slot")

    def __init__(
        self, query: Any, name: str, slot: StopSlot, before: int, arrived: float,
        deadline: float, sender: str,
    ) -> None:
        self.arrived = arrived
        self.query = query
        self.name = name
        self.slot = slot
        self.before = before
        self.deadline = deadline
        self.sender = sender


class _RefusalLog:
    """Refused commands into the daemon's events, naming the sender: at most one line
    per sender and second, with the count of those left out."""

    def __init__(self, events: collections.deque[str]) -> None:
        self._events = events
        self._last: dict[str, tuple[float, int]] = {}
        self._lock = threading.Lock()

    def note(self, sender: str, command: str, reason: str) -> None:
        now = time.monotonic()
        with self._lock:
            t, skipped = self._last.get(sender, (-math.inf, 0))
            if now - t < 1.0:
                self._last[sender] = (t, skipped + 1)
                return
            if len(self._last) > 1024:
                self._last.clear()
            self._last[sender] = (now, 0)
        more = f" ({skipped} more refused from this sender in the second before)" if skipped else ""
        self._events.append(f"refused {command} from {sender}: {reason}{more}")


@dataclass(frozen=True, slots=True)
class RecordOutcome:
    """The newest recording action of the operator and how it ended.

    action: start or stop; done: finished; accepted: it did what was asked;
    result: what happened (the path, the counts, or the error).
    """

    action: str
    done: bool
    accepted: bool
    result: str


class _RecordWorker:
    """Runs Recorder.start and Recorder.stop on a thread of its own, one at a time."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.outcome: RecordOutcome | None = None
        self._jobs: queue.Queue[tuple[str, str | None] | None] = queue.Queue()
        self.busy = False
        self._thread = threading.Thread(target=self._run, name="rig-record", daemon=True)
        self._thread.start()

    def submit(self, action: str, tag: str | None) -> bool:
        """Hand an action over; False when one is still running (only the command
        callback thread calls this)."""
        if self.busy:
            return False
        self.busy = True
        self.outcome = RecordOutcome(action, False, False, f"{action} in progress")
        self._jobs.put((action, tag))
        return True

    def close(self, timeout_s: float) -> None:
        self._jobs.put(None)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        rec = self.daemon.recorder
        while True:
            job = self._jobs.get()
            if job is None:
                return
            action, tag = job
            try:
                if action == "start":
                    path = rec.start(tag=tag)
                    outcome = RecordOutcome(action, True, True, f"recording to {path}")
                else:
                    st = rec.stop()
                    outcome = RecordOutcome(
                        action,
                        True,
                        st.state == "stopped",
                        f"recording {st.state}: {st.path}, {st.written} messages written, "
                        f"{st.dropped} dropped" + (f"; {st.error}" if st.error else ""),
                    )
            except RigError as exc:
                outcome = RecordOutcome(action, True, False, str(exc))
            except Exception as exc:  # reported, never kills the worker
                outcome = RecordOutcome(action, True, False, f"{type(exc).__name__}: {exc}")
            self.outcome = outcome
            self.busy = False
            word = "done" if outcome.accepted else "failed"
            self.daemon.events.append(f"record {action} {word}: {outcome.result}")


class OperatorInterface:
    """The daemon's operator interface: its zenoh session, queryables and threads.

    daemon: the running daemon; config: the ``[operator]`` table (default: the daemon's).
    :meth:`open` declares everything and starts the threads; :meth:`close` stops them
    and closes the session (always call it, in ``finally``: a process with an open
    session hangs at exit).
    """

    def __init__(self, daemon: Daemon, config: OperatorConfig | None = None) -> None:
        self.daemon = daemon
        self.cfg = config if config is not None else daemon.config.operator
        cfg = self.cfg
        self.session: Any = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._cmd_prefix = cfg.key("cmd/")
        self._stop_keys = {cfg.key(f"cmd/{n}"): n for n in STOP_COMMANDS}
        self._incoming: collections.deque[_Pending] = collections.deque()
        """Loop commands handed from the command callback to the operator thread."""
        self._pending: list[_Pending] = []
        self._cmd_incoming: collections.deque[Any] = collections.deque()
        """Command queries from the network thread to "rig-commands"."""
        self._cmd_wake = threading.Event()
        self._stop_incoming: collections.deque[_StopWait] = collections.deque()
        self._stop_wake = threading.Event()
        self._status_incoming: collections.deque[tuple[Any, str]] = collections.deque()
        self._limiter = RateLimiter(
            cfg.rate_limit_per_s, cfg.rate_limit_burst, cfg.rate_limit_senders
        )
        self._refusals = _RefusalLog(daemon.events)
        self._record: _RecordWorker | None = None
        self._pubs: dict[str, Any] = {}
        self._decls: list[Any] = []
        self._heartbeat_seq = 0
        self._recorder_state = ""
        self.errors = 0
        """Exceptions caught in the operator's threads and callbacks (each also an event)."""
        self.last_estop = -math.inf
        """time.monotonic() of the newest estop request (resets are held off after it)."""
        self.stop_latencies: collections.deque[float] = collections.deque(maxlen=10_000)
        """Seconds from a stop query's arrival in its callback to its answer being sent,
        newest last (benchmarks, tests)."""

    # -- lifecycle ----------------------------------------------------------------------
    def open(self) -> None:
        """Open the session, declare queryables, publishers and the token, start the
        threads.

        Raises :class:`rig.errors.InitializationError` when the session cannot be opened
        (e.g. the listen port is taken).
        """
        cfg = self.cfg
        self._stop.clear()
        self._record = _RecordWorker(self.daemon)
        self.session = open_session(cfg.zenoh, operator_grants(cfg))
        try:
            s = self.session
            for key, name in self._stop_keys.items():
                slot = self.daemon.estop if name == "estop" else self.daemon.quickstop
                self._decls.append(
                    s.declare_queryable(
                        key, Callback(self._stop_callback(key, name, slot), indirect=False)
                    )
                )
            self._decls.append(
                s.declare_queryable(
                    cfg.key("cmd/**"), Callback(self._on_command_arrival, indirect=False)
                )
            )
            self._decls.append(s.declare_queryable(cfg.key("status"), Callback(self._on_status)))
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
            self._decls.append(s.liveliness().declare_token(cfg.key("alive")))
        except Exception:
            self.session.close()
            self.session = None
            self._record.close(1.0)
            raise
        for target, name in (
            (self._run, "rig-operator"),
            (self._answer_stops, "rig-stop"),
            (self._serve_commands, "rig-commands"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Stop the threads, answer what is pending, undeclare and close the session."""
        session, self.session = self.session, None
        if session is not None:
            for d in reversed(self._decls):  # no new queries from here on
                try:
                    d.undeclare()
                except Exception:  # already gone with the session; closing anyway
                    self.errors += 1
            self._decls.clear()
        self._stop.set()
        self._stop_wake.set()
        self._cmd_wake.set()
        for t in self._threads:
            t.join(5.0)
        self._threads.clear()
        if self._record is not None:
            self._record.close(1.0)
            self._record = None
        if session is None:
            return
        try:
            state = self.daemon.state().name
            bye = "the daemon is shutting down"
            while self._incoming:
                self._pending.append(self._incoming.popleft())
            for p in self._pending:
                p.cmd.cancelled = True
                self._reply(p.query, Answer(p.name, False, bye, state, {}))
            self._pending.clear()
            while self._stop_incoming:
                w = self._stop_incoming.popleft()
                self._reply(w.query, Answer(w.name, False, bye, state, {}))
            while self._status_incoming:
                q, _ = self._status_incoming.popleft()
                q.drop()
        finally:
            session.close()

    # -- the stop path (zenoh network thread, then "rig-stop") -----------------------------
    def _stop_callback(self, key: str, name: str, slot: StopSlot) -> Any:
        d = self.daemon
        incoming = self._stop_incoming
        wake = self._stop_wake
        timeout = self.cfg.command_timeout_s

        def on_stop(query: Any) -> None:
            # No payload, no lock, no queue ahead of the slot: the request is stored
            # first, everything else follows.
            if str(query.key_expr) != key:
                query.drop()  # a wildcard query: answered once, by the command queryable
                return
            before = slot.ask()
            if name == "estop":
                self.last_estop = time.monotonic()
            arrived = time.perf_counter()
            sender = query_sender(query)
            if not d.loop_alive:
                self._reply(
                    query,
                    Answer(name, False, "the control loop is not running", d.state().name, {}),
                )
                return
            incoming.append(
                _StopWait(
                    query, name, slot, before, arrived, time.monotonic() + timeout, sender
                )
            )
            wake.set()

        on_stop.__name__ = f"on_{name}"
        return on_stop

    def _answer_stops(self) -> None:
        """The "rig-stop" thread: answer each stop once the loop has decided it."""
        waiting: list[_StopWait] = []
        incoming = self._stop_incoming
        wake = self._stop_wake
        poll = self.cfg.stop_poll_s
        while not self._stop.is_set():
            try:
                wake.clear()
                while incoming:
                    waiting.append(incoming.popleft())
                if not waiting:
                    wake.wait(0.1)
                    continue
                now = time.monotonic()
                keep: list[_StopWait] = []
                for w in waiting:
                    slot = w.slot
                    if slot.taken > w.before:
                        result = slot.result
                        state = slot.state
                        ok = result is not None and result.accepted
                        why = result.reason if result is not None else "no decision"
                        self._reply(
                            w.query,
                            Answer(w.name, ok, why, state.name if state else "", {}),
                        )
                        self.stop_latencies.append(time.perf_counter() - w.arrived)
                        if not ok:
                            self._refusals.note(w.sender, w.name, why)
                    elif now >= w.deadline:
                        why = (
                            f"{w.name} requested, no decision from the control loop within "
                            f"{self.cfg.command_timeout_s} s; it stays requested"
                        )
                        self._reply(
                            w.query, Answer(w.name, False, why, self.daemon.state().name, {})
                        )
                        self._refusals.note(w.sender, w.name, why)
                    else:
                        keep.append(w)
                waiting = keep
                if waiting:
                    time.sleep(poll)
            except Exception as exc:  # never let the stop answerer die silently
                self._error(exc)
        for w in waiting:
            incoming.append(w)  # answered by close()

    # -- commands (the "rig-commands" thread) ----------------------------------------------
    def _on_command_arrival(self, query: Any) -> None:
        """zenoh's network thread: a stop's key is let go at once (its own queryable
        answers it; the default consolidation of a get holds the stop's answer until
        every queryable it reached has finished with it), everything else is queued."""
        try:
            if str(query.key_expr) in self._stop_keys:
                query.drop()
                return
            if len(self._cmd_incoming) >= COMMAND_BACKLOG:
                self._reply_status_refusal(
                    query, f"busy: {COMMAND_BACKLOG} commands waiting to be read"
                )
                return
            self._cmd_incoming.append(query)
            self._cmd_wake.set()
        except Exception as exc:
            self._error(exc)
            query.drop()

    def _serve_commands(self) -> None:
        incoming = self._cmd_incoming
        wake = self._cmd_wake
        while not self._stop.is_set():
            wake.clear()
            if not incoming:
                wake.wait(0.1)
                continue
            while incoming and not self._stop.is_set():
                self._on_command(incoming.popleft())
        while incoming:
            incoming.popleft().drop()

    def _on_command(self, query: Any) -> None:
        try:
            self._command(query)
        except Exception as exc:  # an answer for every input, whatever went wrong
            self._error(exc)
            try:
                self._reply(
                    query,
                    Answer("?", False, f"internal error: {type(exc).__name__}", "", {}),
                )
            except Exception:
                self.errors += 1

    def _refuse(self, query: Any, name: str, reason: str, sender: str, text: str = "") -> None:
        self._reply(query, Answer(name, False, reason, self.daemon.state().name, {}), text)
        self._refusals.note(sender, name, reason)

    def _command(self, query: Any) -> None:
        key = str(query.key_expr)
        if key in self._stop_keys:
            query.drop()  # answered by the stop queryable
            return
        cfg = self.cfg
        name = key[len(self._cmd_prefix):] if key.startswith(self._cmd_prefix) else key
        sender = query_sender(query)
        if any(c in name for c in "*$?#/"):
            self._refuse(
                query, name, f"a command needs its own key, got the key expression {key!r}",
                sender,
            )
            return
        if not self._limiter.allow(sender):
            # the cheapest answer there is: a flood costs this thread as little as it can
            reason = (
                f"rate limit: more than {cfg.rate_limit_burst} commands at once or "
                f"{cfg.rate_limit_per_s:g}/s from {sender} (operator.rate_limit_per_s)"
            )
            try:
                query.reply(query.key_expr, json.dumps(
                    {"command": name[:40], "accepted": False, "reason": reason}
                ))
            finally:
                query.drop()
            self._refusals.note(sender, name[:40], reason)
            return
        raw = _payload_bytes(query, cfg.max_payload_bytes)
        if isinstance(raw, int):
            self._refuse(
                query, name,
                f"bad payload: payload of {raw} bytes is over the limit of "
                f"{cfg.max_payload_bytes} bytes (operator.max_payload_bytes)",
                sender,
            )
            return
        parsed = parse_command(name, raw, cfg)
        text = raw.decode("utf-8", "replace")
        if isinstance(parsed, Refusal):
            self._refuse(query, name, parsed.reason, sender, text)
            return
        self._dispatch(query, parsed, text, sender)

    def _dispatch(self, query: Any, c: Command, text: str, sender: str) -> None:
        d = self.daemon
        name = c.name
        if name in STOP_COMMANDS:  # reached only through a wildcard-free key (above)
            query.drop()
            return
        if name in QUEUED_COMMANDS:
            hold = self.cfg.estop_reset_hold_s
            since = time.monotonic() - self.last_estop
            if name == "reset" and since < hold:
                self._refuse(
                    query, name,
                    f"reset refused {since:.3f} s after an estop request: resets are held "
                    f"off for {hold:g} s after one (operator.estop_reset_hold_s)",
                    sender, text,
                )
                return
            if not d.loop_alive:
                self._refuse(query, name, "the control loop is not running", sender, text)
                return
            if len(self._incoming) + len(self._pending) >= self.cfg.max_waiting:
                self._refuse(
                    query, name,
                    f"busy: {self.cfg.max_waiting} commands are waiting for the control "
                    "loop (operator.max_waiting)",
                    sender, text,
                )
                return
            cmd = d.submit(LOOP_COMMANDS[name])
            self._incoming.append(
                _Pending(query, name, text, cmd, time.monotonic() + self.cfg.command_timeout_s,
                         sender)
            )
            return
        answer = self._ref(c.args) if name == "ref" else self._record_action(c.args)
        self._reply(query, answer, text)
        if not answer.accepted:
            self._refusals.note(sender, name, answer.reason)

    def _ref(self, args: Mapping[str, Any]) -> Answer:
        d = self.daemon
        ok, reason, new = check_reference(
            self.cfg, d.reference_target, args["bridge"], args["y"], args["relative"]
        )
        if ok:
            d.set_reference(*new)
            state = d.state()
            if state is not State.RUNNING:
                reason += f" (state {state.name}: no torque until enabled)"
        return Answer("ref", ok, reason, d.state().name, {"y_ref_f": new[0], "y_ref_r": new[1]})

    def _record_action(self, args: Mapping[str, Any]) -> Answer:
        d = self.daemon
        rec = d.recorder
        worker = self._record
        action: str = args["action"]
        tag: str | None = args["tag"]
        state = d.state().name
        if worker is None:
            return Answer("record", False, "the operator interface is closing", state, {})
        if worker.busy:
            busy = worker.outcome.action if worker.outcome is not None else "an action"
            return Answer(
                "record", False, f"a recording {busy} is still in progress; see the status",
                state, {},
            )
        st = rec.status()
        if action == "start":
            if rec.recording:
                return Answer("record", False, f"already recording to {st.path}", state, {})
            worker.submit("start", tag)
            return Answer(
                "record", True,
                f"starting a recording (tag {tag or rec.config.default_tag}); "
                "the status shows the outcome",
                state, {"status": "starting"},
            )
        if not rec.recording:
            why = f": {st.error}" if st.error else ""
            return Answer("record", False, f"not recording (recorder {st.state}{why})", state, {})
        worker.submit("stop", None)
        return Answer(
            "record", True, f"stopping the recording {st.path}; the status shows the outcome",
            state, {"status": "stopping", "path": st.path},
        )

    # -- status (the status queryable's callback thread, then the operator thread) --------
    def _on_status(self, query: Any) -> None:
        try:
            sender = query_sender(query)
            if not self._limiter.allow(sender):
                self._reply_status_refusal(
                    query,
                    f"rate limit: more than {self.cfg.rate_limit_burst} queries at once or "
                    f"{self.cfg.rate_limit_per_s:g}/s from {sender} (operator.rate_limit_per_s)",
                )
                self._refusals.note(sender, "status", "rate limit")
                return
            if len(self._status_incoming) >= self.cfg.max_waiting:
                self._reply_status_refusal(
                    query,
                    f"busy: {self.cfg.max_waiting} status queries waiting "
                    "(operator.max_waiting)",
                )
                return
            self._status_incoming.append((query, sender))
        except Exception as exc:
            self._error(exc)
            query.drop()

    def _reply_status_refusal(self, query: Any, reason: str) -> None:
        try:
            query.reply(query.key_expr, json.dumps({"accepted": False, "reason": reason}))
        finally:
            query.drop()

    def status(self) -> dict[str, Any]:
        """The daemon's status document with the newest recording action's outcome."""
        doc = self.daemon.status()
        worker = self._record
        outcome = worker.outcome if worker is not None else None
        doc["record_action"] = asdict(outcome) if outcome is not None else None
        return doc

    # -- the operator thread -------------------------------------------------------------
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
                self._serve_status()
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
                self._error(exc)
            self._stop.wait(cfg.poll_interval_s)

    def _error(self, exc: BaseException) -> None:
        self.errors += 1
        self.daemon.events.append(f"operator interface error: {type(exc).__name__}: {exc}")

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

    def _reply(self, query: Any, answer: Answer, arguments: str = "") -> None:
        try:
            query.reply(query.key_expr, answer.to_json())
        finally:
            query.drop()
        self.daemon.record_operator(answer.command, arguments, answer.accepted, answer.reason)

    def _serve_status(self) -> None:
        incoming = self._status_incoming
        while incoming:
            q, _ = incoming.popleft()
            try:
                q.reply(q.key_expr, json.dumps(self.status(), default=str))
            finally:
                q.drop()

    def _answer_pending(self, now: float) -> None:
        incoming = self._incoming
        while incoming:
            self._pending.append(incoming.popleft())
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
                if not result.accepted:
                    self._refusals.note(p.sender, p.name, result.reason)
            elif now >= p.deadline:
                p.cmd.cancelled = True
                why = f"no decision from the control loop within {self.cfg.command_timeout_s} s"
                self._reply(
                    p.query, Answer(p.name, False, why, self.daemon.state().name, {}), p.arguments
                )
                self._refusals.note(p.sender, p.name, why)
            else:
                keep.append(p)
        self._pending = keep
