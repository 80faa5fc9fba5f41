"""MCAP recorder: a non-blocking push API in the recording process, the file work in a
writer process.

Producers (the control loop, the plant simulator, the operator interface) register
channels before :meth:`Recorder.start` and then call :meth:`Recorder.push` or
:meth:`Recorder.push_frame` with a channel id, a time stamp in nanoseconds on the
``time.monotonic_ns`` clock and a tuple of values. Those calls never block, never
encode and never raise on a full queue or a failed file: they append a tuple to the
queue and return ``True``, or count a drop and return ``False``.

The queue
    An unbounded :class:`collections.deque` used as a bounded queue: ``push`` checks
    ``len(queue) >= queue_capacity`` first and, when full, counts a drop and returns
    ``False``; the newest message is the one dropped and nothing already queued is
    overwritten. ``deque.append`` and ``deque.popleft`` are atomic under the GIL, so
    any thread may push. With a single producing thread the counters are exact
    (``pushed == written + dropped + invalid``).

The writer process
    A shipper thread pickles batches of queued tuples onto a socket pair
    (:mod:`multiprocessing.connection`) to ``python -m rig.recording.writer_proc``,
    which encodes the messages, writes the MCAP file with the mcap library
    (:mod:`rig.recording.mcapfile`: chunks closed at ``chunk_size`` or after
    ``flush_interval_s`` and handed to the OS at once, so a kill loses only the open
    chunk) and reports its counters back. The writer of a recording that stopped
    cleanly serves the next one.

Failures
    Any error writing the file (a full disk, an I/O error) stops the recording: the
    state becomes ``failed`` with the error text, later pushes return ``False`` and
    the caller's thread never sees an exception. :meth:`Recorder.status` reports the
    state, the counts and the error.

Time stamps
    ``t_ns`` is on the monotonic clock; the file holds Unix epoch log times (the
    offset is taken once at the start of the recording, :mod:`rig.recording.mcapfile`).
"""

from __future__ import annotations

import collections
import contextlib
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Final, Literal

from roller_rig.rig.errors import InitializationError, OperationError
from roller_rig.rig.recording.mcapfile import Counters, FileContext
from roller_rig.rig.recording.schema import (
    CAN_FRAME_SCHEMA,
    FIELD_RE,
    FRAME_FIELDS,
    FRAME_JSON_SCHEMA,
    JSON_TYPES,
    RECORDER_STATUS_SCHEMA,
    RECORDER_STATUS_TOPIC,
    TOPIC_RE,
    ChannelSpec,
    Field,
    FixedLayout,
    fixed_layout,
    record_schema,
)
from roller_rig.rig.recording.settings import TAG_RE, RecorderConfig, load_recorder_config
from roller_rig.rig.runtime.rt import LoopConfig, RtResult, set_affinity, set_sched_fifo

__all__ = [
    "CAN_FRAME_SCHEMA",
    "FRAME_FIELDS",
    "RECORDER_STATUS_SCHEMA",
    "RECORDER_STATUS_TOPIC",
    "ChannelSpec",
    "Field",
    "Recorder",
    "RecorderConfig",
    "RecorderStatus",
    "load_recorder_config",
    "shipper_rt",
    "wait_for_gap",
]

RecorderState = Literal["idle", "recording", "stopped", "failed"]


@dataclass(frozen=True)
class RecorderStatus:
    """A snapshot of the recorder, safe to publish as telemetry.

    state: idle (never started), recording, stopped (cleanly), failed (error holds why).
    written: messages written to the file; durable: of those, messages in chunks
    already handed to the operating system (they survive a process kill);
    dropped: pushes refused because the queue was full; invalid: messages the writer
    could not encode (wrong arity, unknown channel, unserialisable value);
    queue_depth: messages waiting; bytes_written: file size so far [B].
    """

    state: RecorderState
    path: str
    error: str
    written: int
    durable: int
    dropped: int
    invalid: int
    queue_depth: int
    chunks: int
    bytes_written: int


RECORDER_THREAD_STACK_BYTES: Final = 512 * 1024
"""Stack of the recorder's shipper thread [bytes]. The default is the
stack ulimit, 8 MiB here, and under the daemon's ``mlockall(MCL_FUTURE)`` the kernel
populates and locks all of it when the thread starts, milliseconds of work under the
process's memory lock. The thread needs little: pickle, orjson and the mcap
writer recurse over flat tuples."""

_STACK_LOCK: Final = threading.Lock()


def _start_small_stack(thread: threading.Thread) -> None:
    """Start ``thread`` with :data:`RECORDER_THREAD_STACK_BYTES` of stack.
    ``threading.stack_size`` is process-wide: it is set only around this start, under a
    lock, and restored at once."""
    with _STACK_LOCK:
        old = threading.stack_size(RECORDER_THREAD_STACK_BYTES)
        try:
            thread.start()
        finally:
            threading.stack_size(old)


WRITER_MODULE: Final = "roller_rig.rig.recording.writer_proc"
"""The writer process's module, run with ``python -m``."""


def recv_within(conn: Connection, timeout_s: float | None) -> Any | None:
    """The next message on ``conn``, or None when none arrives within ``timeout_s``
    [s] (None: wait as long as it takes). A closed peer raises EOFError."""
    return conn.recv() if conn.poll(timeout_s) else None


class Recorder:
    """MCAP recorder with a non-blocking push API and its own writer process.

    ``dbc_text`` and ``resolved_config`` (the configuration the run uses, a nested
    mapping) are stored in every file this recorder writes, as attachments
    ``rig.dbc`` and ``config.json`` and as metadata ``rig.config``; :meth:`start` may
    replace them. Register channels before the first :meth:`start`.

    The writer process of a recording that stopped cleanly serves the next one too
    (:meth:`_spawn_writer`); :meth:`close` ends it.
    """

    def __init__(
        self,
        config: RecorderConfig | None = None,
        *,
        dbc_text: str | None = None,
        resolved_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config if config is not None else RecorderConfig()
        self._dbc_text = dbc_text
        self._resolved_config = resolved_config
        self._specs: list[ChannelSpec] = []  # channel id = index + 1
        self._queue: collections.deque[tuple[int, int, tuple[Any, ...]]] = collections.deque()
        self._phase: tuple[Callable[[], int], int] | None = None
        self._capacity = self.config.queue_capacity
        self._accepting = False
        self._stop_requested = False
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # start/stop only, never taken by push
        self._state: RecorderState = "idle"
        self._path = ""
        self._error = ""
        self._dropped = 0
        self._counters = Counters()
        self._ship_invalid = 0
        self._ship_last_invalid = ""
        self._stop_timeout_s = 30.0
        self._ship_rt: tuple[int, tuple[int, ...]] = (0, ())
        self._writer_rt: tuple[RtResult, ...] = ()
        self.writer_pid = 0
        """Process id of the newest writer process (0: none started yet)."""
        self._idle_writer: tuple[subprocess.Popen[bytes], Connection] | None = None
        """The writer process of the last recording that stopped cleanly, waiting for
        the next set-up (see :meth:`start`); None when there is none."""
        self.ship_rt_results: tuple[RtResult, ...] = ()
        """What the operating system said to the shipper thread's real-time settings
        (see :meth:`align_to_loop`); empty until a recording has started."""

    # ------------------------------------------------------------------ set-up
    def _add_spec(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        fields: tuple[str, ...],
        kind: Literal["record", "frame", "fixed"],
        metadata: Mapping[str, str],
        layout: FixedLayout | None = None,
    ) -> int:
        if self._thread is not None:
            raise InitializationError(f"channel {topic!r}: register channels before start()")
        if not TOPIC_RE.match(topic):
            raise InitializationError(f"channel topic {topic!r} is not a valid topic name")
        if topic == RECORDER_STATUS_TOPIC or any(s.topic == topic for s in self._specs):
            raise InitializationError(f"channel topic {topic!r} is registered twice")
        if not schema_name:
            raise InitializationError(f"channel {topic!r}: empty schema name")
        cid = len(self._specs) + 1
        self._specs.append(
            ChannelSpec(cid, topic, schema_name, schema, fields, kind, dict(metadata), layout)
        )
        return cid

    @staticmethod
    def _field_names(topic: str, fields: Sequence[Field]) -> tuple[str, ...]:
        """The names of ``fields``, checked: at least one, valid, no duplicate."""
        names = tuple(f.name for f in fields)
        if not names:
            raise InitializationError(f"channel {topic!r}: no fields")
        for name in names:
            if not FIELD_RE.match(name):
                raise InitializationError(f"channel {topic!r}: bad field name {name!r}")
        if len(set(names)) != len(names):
            raise InitializationError(f"channel {topic!r}: duplicate field names in {names}")
        return names

    def register_channel(
        self,
        topic: str,
        schema_name: str,
        fields: Sequence[str | Field],
        *,
        description: str = "",
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a record channel; returns its id for :meth:`push`.

        ``fields`` are the ordered field names of the value tuples, each a
        :class:`Field` or a plain name (a number). The JSON Schema is generated
        with ``title = schema_name`` and one typed property per field, so Foxglove
        plots ``/topic.field`` directly.
        """
        specs = [f if isinstance(f, Field) else Field(f) for f in fields]
        names = self._field_names(topic, specs)
        for f in specs:
            if f.type not in JSON_TYPES:
                raise InitializationError(
                    f"channel {topic!r}: field {f.name!r} has type {f.type!r}, "
                    f"expected one of {', '.join(JSON_TYPES)}"
                )
        schema = record_schema(schema_name, specs, description)
        return self._add_spec(topic, schema_name, schema, names, "record", metadata or {})

    def register_fixed_channel(
        self,
        topic: str,
        schema_name: str,
        fields: Sequence[Field],
        *,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a fixed-layout channel (CDR, schema ``ros2msg``, see
        :mod:`rig.recording.schema`); returns its id for :meth:`push`.

        ``fields``: types ``number`` (float64), ``integer`` (int64) or ``boolean``
        (bool); ``schema_name`` a ros2msg name ``pkg/msg/Type``. Every message has the
        same length, so a reader decodes a topic in one numpy call
        (:func:`rig.recording.reader.read_fixed`). A value tuple of the wrong length
        or type is counted invalid.
        """
        names = self._field_names(topic, fields)
        try:
            layout = fixed_layout(schema_name, fields)
        except ValueError as exc:
            raise InitializationError(f"channel {topic!r}: {exc}") from exc
        # the same fields as a JSON Schema, for the reader's and the catalogue's view of
        # the channel (the file holds the ros2msg schema)
        schema = record_schema(schema_name, fields, "")
        return self._add_spec(topic, schema_name, schema, names, "fixed", metadata or {}, layout)

    def register_frame_channel(
        self, topic: str, *, bus: str = "can0", direction: Literal["rx", "tx"] = "rx"
    ) -> int:
        """Register a CAN frame channel (schema ``rig.CanFrame``); returns its id.

        ``bus`` (the interface name, e.g. ``can0``) and ``direction`` go into the
        channel metadata; ``rig log export --format candump`` uses them.
        """
        if direction not in ("rx", "tx"):
            raise InitializationError(f"frame channel {topic!r}: direction must be rx or tx")
        if not bus or any(c.isspace() for c in bus):
            raise InitializationError(f"frame channel {topic!r}: bad bus name {bus!r}")
        return self._add_spec(
            topic,
            CAN_FRAME_SCHEMA,
            FRAME_JSON_SCHEMA,
            FRAME_FIELDS,
            "frame",
            {"bus": bus, "direction": direction},
        )

    @property
    def channels(self) -> tuple[ChannelSpec, ...]:
        """The registered channels, in id order."""
        return tuple(self._specs)

    # ------------------------------------------------------------------ hot path
    def push(self, channel_id: int, t_ns: int, values: tuple[Any, ...]) -> bool:
        """Queue one message; never blocks, never raises. Call from the control loop.

        ``t_ns``: time stamp [ns]; ``values``: an immutable tuple in the channel's
        field order. Returns ``False`` when not recording, or when the queue is full
        (counted in ``status().dropped``).
        """
        if not self._accepting:
            return False
        queue = self._queue
        if len(queue) >= self._capacity:
            self._dropped += 1
            return False
        queue.append((channel_id, t_ns, values))
        return True

    def push_frame(
        self,
        channel_id: int,
        t_ns: int,
        can_id: int,
        is_fd: bool,
        is_extended: bool,
        is_error: bool,
        dlc: int,
        data_bytes: bytes | bytearray,
        bitrate_switch: bool = False,
        error_state_indicator: bool = False,
    ) -> bool:
        """Queue one CAN frame on a frame channel; never blocks, never raises.

        ``dlc`` is the data length in bytes. A ``bytearray`` is copied (the caller may
        reuse its buffer); ``bytes`` are kept as they are.
        """
        return self.push(
            channel_id,
            t_ns,
            (
                can_id,
                is_fd,
                is_extended,
                is_error,
                bitrate_switch,
                error_state_indicator,
                dlc,
                bytes(data_bytes),
            ),
        )

    # ------------------------------------------------------------------ control
    def make_path(self, tag: str | None = None, now: datetime | None = None) -> Path:
        """The next recording path from the naming scheme (not yet existing)."""
        tag = tag if tag is not None else self.config.default_tag
        if not TAG_RE.match(tag):
            raise OperationError(f"recording tag {tag!r} may hold only A-Z a-z 0-9 _ . -")
        when = now or datetime.now()
        name = tag.join(when.strftime(part) for part in self.config.file_name.split("{tag}"))
        base = Path(self.config.directory) / name
        path = base
        n = 1
        while path.exists():
            path = base.with_name(f"{base.stem}-{n}{base.suffix}")
            n += 1
        return path

    def align_to_loop(
        self,
        t0_ns: Callable[[], int],
        period_ns: int,
        *,
        sched_fifo_priority: int = 0,
        cpu_affinity: tuple[int, ...] = (),
        cycle_end_ns: Callable[[], int] | None = None,
    ) -> None:
        """Let the shipper thread and the writer process work only in the gap between
        two control cycles.

        ``t0_ns()`` gives the loop's deadline 0 on the ``time.monotonic_ns`` clock (0
        while the loop has not started), ``period_ns`` its period. The shipper then
        pickles and sends only from ``loop_gap_after_s`` after a deadline until
        ``loop_gap_before_s`` before the next, so it holds the GIL while the loop
        sleeps, not while it runs; the writer process closes its chunks in the same gap.

        ``sched_fifo_priority`` (1..99, below the loop's) and
        ``cpu_affinity`` (the loop's CPUs) put the shipper thread on the loop's core
        under SCHED_FIFO, beneath the loop: it then runs only while the loop sleeps,
        and no ordinary process can preempt it while it holds the GIL (a descheduled
        GIL holder would keep a waking loop waiting for a whole time slice). The writer
        process is then kept off the loop's CPUs (on a kernel without full preemption,
        its file writes would otherwise delay the loop's wake-up). What the operating
        system refuses is reported in :attr:`ship_rt_results`; 0 and ``()`` leave the
        threads alone.

        ``cycle_end_ns()``, when given, is the time the loop's newest cycle ended
        (:attr:`rig.loop.Loop.cycle_end_ns`): the threads of this process then start
        only once the current cycle has really ended, however long it runs (a plant
        cycle that sends eight frames takes 0.7 ms, longer than ``loop_gap_after_s``),
        not merely ``loop_gap_after_s`` after its deadline.
        """
        self._phase = (t0_ns, period_ns)
        self._cycle_end = cycle_end_ns
        self._ship_rt = (sched_fifo_priority, tuple(cpu_affinity))

    def start(
        self,
        path: str | Path | None = None,
        *,
        tag: str | None = None,
        dbc_text: str | None = None,
        resolved_config: Mapping[str, Any] | None = None,
    ) -> Path:
        """Open a new recording and start the shipper thread; returns the file path.

        ``path`` defaults to the naming scheme with ``tag``. Raises
        :class:`InitializationError` when the file cannot be created and
        :class:`OperationError` when already recording. Errors writing the file
        after this returns are reported in :meth:`status`, not raised.
        """
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                raise OperationError(f"already recording to {self._path}")
            if not self._specs:
                raise InitializationError("no channel registered before start()")
            if dbc_text is not None:
                self._dbc_text = dbc_text
            if resolved_config is not None:
                self._resolved_config = resolved_config
            p = Path(path) if path is not None else self.make_path(tag)
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                p.open("wb").close()  # the writer process opens it again
            except OSError as exc:
                self._state = "failed"
                self._error = f"cannot create {p}: {exc}"
                raise InitializationError(self._error) from exc
            self._queue.clear()
            self._path = str(p)
            self._error = ""
            self._dropped = 0
            self._counters = Counters()
            self._ship_invalid = 0
            self._ship_last_invalid = ""
            self._stop_requested = False
            self._state = "recording"
            self._accepting = True
            context = FileContext(
                path=p,
                tag=tag if tag is not None else self.config.default_tag,
                dbc_text=self._dbc_text,
                resolved_config=self._resolved_config,
            )
            proc, link = self._spawn_writer(context)
            self._thread = threading.Thread(
                target=self._ship, args=(proc, link), name="rig-recorder-ship", daemon=True
            )
            _start_small_stack(self._thread)
            return p

    def _keep_off_loop_cpus(self, pid: int) -> tuple[RtResult, ...]:
        """Pin the writer process to the CPUs the loop does not use (when it uses some)."""
        loop_cpus = set(self._ship_rt[1])
        if not loop_cpus or not hasattr(os, "sched_setaffinity"):
            return ()
        others = sorted(os.sched_getaffinity(0) - loop_cpus)
        ok, what = False, f"shares the loop's CPUs {sorted(loop_cpus)}: no other CPU is allowed"
        if others:
            try:
                os.sched_setaffinity(pid, others)
                ok, what = True, f"pinned to CPUs {others}, off the loop's {sorted(loop_cpus)}"
            except OSError as exc:
                what = f"not moved off the loop's CPUs: {exc}"
        return (RtResult("cpu_affinity", ok, f"recorder writer process {what}"),)

    def _spawn_writer(self, context: FileContext) -> tuple[subprocess.Popen[bytes], Connection]:
        """The writer process for a new recording, sent its set-up: the idle one of the
        previous recording when it is still alive, else a new ``python -m
        rig.recording.writer_proc``. A new process starts Python and imports the mcap and zstd
        modules, about 0.1 s of CPU at whatever phase of the control loop (``time python
        -c 'import rig.recording.writer_proc'``: 0.09-0.14 s); on the 2-vCPU VM that made
        the loop's p99 2-3 ms for half a second after an operator's start (BENCHMARKS.md,
        "transients"), so a process once started serves every later recording."""
        try:
            setup = pickle.dumps(
                ("setup", self.config, self.channels, context), protocol=pickle.HIGHEST_PROTOCOL
            )
        except Exception as exc:
            self._state = "failed"
            self._error = f"recording set-up cannot be sent to the writer process: {exc}"
            raise InitializationError(self._error) from exc
        idle, self._idle_writer = self._idle_writer, None
        if idle is not None:
            proc, link = idle
            if proc.poll() is None:
                try:
                    link.send_bytes(setup)
                    return proc, link
                except OSError:
                    pass  # it went away meanwhile: a new one below
            _end_writer(proc, link, 1.0)
        proc, link = self._new_writer()
        try:
            link.send_bytes(setup)
        except OSError as exc:
            _end_writer(proc, link, 0.0)
            self._state = "failed"
            self._error = f"the writer process did not take its set-up: {exc}"
            raise InitializationError(self._error) from exc
        return proc, link

    def _new_writer(self) -> tuple[subprocess.Popen[bytes], Connection]:
        """Start ``python -m rig.recording.writer_proc`` on its end of a new socket pair."""
        ours, theirs = socket.socketpair()
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", WRITER_MODULE, str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
            )
        except OSError as exc:
            ours.close()
            self._state = "failed"
            self._error = f"cannot start the writer process ({sys.executable}): {exc}"
            raise InitializationError(self._error) from exc
        finally:
            theirs.close()
        self._writer_rt = self._keep_off_loop_cpus(proc.pid)
        self.writer_pid = proc.pid
        return proc, Connection(ours.detach())

    def close(self, timeout_s: float = 30.0) -> RecorderStatus:
        """Stop recording (see :meth:`stop`) and end the idle writer process; returns
        the last status. The recorder may start again afterwards (with a new writer
        process). Without it the idle writer ends when this process does (it reads end
        of file on its socket)."""
        status = self.stop(timeout_s)
        with self._lock:
            idle, self._idle_writer = self._idle_writer, None
        if idle is not None:
            _end_writer(*idle, timeout_s)
        return status

    def stop(self, timeout_s: float = 30.0) -> RecorderStatus:
        """Stop accepting, write what is queued, finish the file; returns the status.

        Safe to call when not recording. Raises :class:`OperationError` only if the
        shipper thread does not finish within ``timeout_s`` [s].
        """
        with self._lock:
            self._accepting = False
            self._stop_timeout_s = timeout_s
            self._stop_requested = True
            thread = self._thread
            if thread is not None:
                thread.join(timeout_s)
                if thread.is_alive():
                    raise OperationError(
                        f"recorder writer did not finish {self._path} within {timeout_s} s"
                    )
                self._thread = None
            return self.status()

    def status(self) -> RecorderStatus:
        """A snapshot of state and counters; callable from any thread."""
        c = self._counters
        return RecorderStatus(
            state=self._state,
            path=self._path,
            error=self._error,
            written=c.written,
            durable=c.durable,
            dropped=self._dropped,
            invalid=c.invalid + self._ship_invalid,
            queue_depth=len(self._queue),
            chunks=c.chunks,
            bytes_written=c.bytes,
        )

    @property
    def last_invalid(self) -> str:
        """Why the most recent invalid message was refused ("" when none was)."""
        return self._counters.last_invalid or self._ship_last_invalid

    @property
    def recording(self) -> bool:
        """True while pushes are accepted."""
        return self._accepting

    # ------------------------------------------------------------------ shipper thread
    def _ship(self, proc: subprocess.Popen[bytes], link: Connection) -> None:
        """The shipper thread: batches of queued tuples go to the
        writer process, its counter reports come back into :meth:`status`."""
        queue = self._queue
        popleft = queue.popleft
        batch_max = self.config.ship_batch
        poll_s = self.config.poll_interval_s
        gap = self._gap_wait if self._phase is not None else None
        sleep = time.sleep
        priority, cpus = self._ship_rt
        results: list[RtResult] = []
        if cpus:
            results.append(set_affinity(cpus, "recorder shipper thread"))
        if priority:
            results.append(set_sched_fifo(priority, "recorder shipper thread"))
        self.ship_rt_results = (*self._writer_rt, *results)
        told = 0  # the drop count the writer process was last sent
        try:
            while True:
                if queue or self._dropped != told:
                    # (an empty batch tells the writer a drop count that grew meanwhile,
                    # so its status messages in the file have it)
                    if gap is not None:
                        gap()
                    told = self._dropped
                    items = [popleft() for _ in range(min(len(queue), batch_max))]
                    link.send_bytes(self._pickle_batch(items))
                while link.poll(0.0):  # the reports that have arrived (EOF: writer lost)
                    self._take_report(link.recv())
                if self._state == "failed":
                    return
                if not queue:
                    if self._stop_requested:
                        link.send(("stop", self._dropped))
                        self._await_end(link)
                        return
                    sleep(poll_s)
        except (OSError, EOFError) as exc:
            self._writer_lost(proc, link, exc)
        finally:
            if self._state == "stopped" and proc.poll() is None:
                self._idle_writer = (proc, link)  # it waits for the next set-up
            else:
                _end_writer(proc, link, self._stop_timeout_s)

    def _pickle_batch(self, items: list[tuple[int, int, tuple[Any, ...]]]) -> bytes:
        """One batch message; a tuple that cannot be pickled is counted invalid."""
        head = ("batch", self._dropped, len(self._queue), *self._loop_phase())
        try:
            return pickle.dumps((*head, items), protocol=5)
        except Exception:
            good = []
            for item in items:
                try:
                    pickle.dumps(item, protocol=5)
                except Exception as exc:  # a bad message is counted, not fatal
                    self._ship_invalid += 1
                    self._ship_last_invalid = (
                        f"channel {item[0]!r}: cannot be sent to the writer process: "
                        f"{type(exc).__name__}: {exc}"
                    )
                    continue
                good.append(item)
            return pickle.dumps((*head, good), protocol=5)

    def _take_report(self, msg: Any) -> str:
        """Copy a writer process report into the counters; returns its state."""
        _, state, error, counters = msg
        self._counters = counters  # one assignment: status() sees a consistent snapshot
        if state == "failed":
            self._accepting = False
            self._error = error
            self._state = "failed"
        return str(state)

    def _await_end(self, link: Connection) -> None:
        """After ``stop``: wait for the writer's last report (bounded by stop's timeout)."""
        deadline = time.monotonic() + self._stop_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise EOFError(f"no final report within {self._stop_timeout_s} s")
            msg = recv_within(link, left)
            if msg is not None and self._take_report(msg) in ("stopped", "failed"):
                if self._state != "failed":
                    self._state = "stopped"
                return

    def _writer_lost(
        self, proc: subprocess.Popen[bytes], link: Connection, exc: BaseException
    ) -> None:
        """The socket broke: take the writer's last reports (a failed one says why),
        else report the writer process as lost."""
        self._accepting = False
        with contextlib.suppress(OSError, EOFError):
            while (msg := recv_within(link, 0.5)) is not None:
                self._take_report(msg)
        if self._state == "failed":
            return
        try:
            code: int | None = proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        self._error = (
            f"writer process for {self._path} lost (exit status {code}): "
            f"{type(exc).__name__}: {exc}"
        )
        self._state = "failed"

    def _gap_wait(self) -> None:
        """Sleep until the loop is between two cycles (see :meth:`align_to_loop`)."""
        phase = self._phase
        if phase is None:
            return
        cfg = self.config
        wait_for_gap(
            phase[0](),
            phase[1],
            int(cfg.loop_gap_after_s * 1e9),
            int(cfg.loop_gap_before_s * 1e9),
            self._cycle_end,
        )

    def _loop_phase(self) -> tuple[int, int]:
        """(deadline 0 [ns, monotonic], period [ns]) of the aligned loop; (0, 0) if none."""
        phase = self._phase
        return (phase[0](), phase[1]) if phase is not None else (0, 0)


def _end_writer(proc: subprocess.Popen[bytes], link: Connection, timeout_s: float) -> None:
    """Close the socket to a writer process (it finishes and exits on end of file) and
    reap it; killed after ``timeout_s`` [s]."""
    link.close()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


SHIP_PRIORITY_BELOW_LOOP: Final = 10
"""The shipper thread runs SCHED_FIFO this much below a SCHED_FIFO loop, on its CPUs: it
takes the loop's idle time, never its cycle."""


def shipper_rt(loop: LoopConfig, apply_rt: bool = True) -> tuple[int, tuple[int, ...]]:
    """(sched_fifo_priority, cpu_affinity) for :meth:`Recorder.align_to_loop` that put
    the shipper thread beneath the loop configured by ``loop`` on the loop's CPUs;
    (0, ()) when the loop itself does not ask for them (or ``apply_rt`` is false)."""
    if not apply_rt:
        return 0, ()
    prio = loop.sched_fifo_priority
    return (max(1, prio - SHIP_PRIORITY_BELOW_LOOP) if prio else 0), tuple(loop.cpu_affinity)


def wait_for_gap(
    t0_ns: int,
    period_ns: int,
    after_ns: int,
    before_ns: int,
    cycle_end_ns: Callable[[], int] | None = None,
) -> None:
    """Sleep until a loop with deadline 0 at ``t0_ns`` (``time.monotonic_ns``; 0: no
    loop yet) and period ``period_ns`` is between two cycles, and until ``before_ns``
    before the next deadline at the latest. Between two cycles means: from ``after_ns``
    after a deadline or, with ``cycle_end_ns`` (the end of the loop's newest cycle
    [ns]), from the moment the current cycle has ended. Returns at once when already
    there, when the gap is empty, and after two periods of waiting whatever the loop
    does (a loop that stopped or overruns for long must not stall its recorder). The
    monotonic clock is system-wide, so another process (the writer) can align too."""
    if not t0_ns or after_ns + before_ns >= period_ns:
        return
    clock = time.monotonic_ns
    give_up = clock() + 2 * period_ns
    while True:
        now = clock()
        x = (now - t0_ns) % period_ns
        if now >= give_up:
            return
        if x > period_ns - before_ns:
            # past the gap: wake again `after` into the next cycle, never at its deadline
            # (a thread waking then would ask for the GIL just as the loop starts)
            time.sleep((period_ns - x + after_ns) * 1e-9)
        elif cycle_end_ns is not None and cycle_end_ns() >= now - x:
            return  # the cycle of the newest deadline has ended
        elif x < after_ns:
            time.sleep((after_ns - x) * 1e-9)
        elif cycle_end_ns is None:
            return
        else:
            time.sleep(_CYCLE_POLL_S)  # a long cycle, still running past `after`


_CYCLE_POLL_S: Final = 1e-4
"""How often a waiting thread looks again whether a long cycle has ended [s] (each look
takes the GIL, so not more often than the loop's switch interval)."""
