"""Optional real-time set-up for the control loop, and the loop's configuration.

:class:`LoopConfig` holds every loop option (rate, spin window, statistics window,
warning thresholds and the real-time options); it is loaded from ``config/loop.toml``
with :func:`rig.config.from_table`.

:func:`apply_realtime` applies the operating-system options (SCHED_FIFO priority,
CPU affinity, mlockall, timer slack) and never raises: it returns one
:class:`RtResult` per option asked for, with a message that says what the operating
system refused and what would make it accept (a capability, an rlimit, the systemd
unit's ``LimitRTPRIO``/``LimitMEMLOCK``). The caller prints or publishes them.

Scheduling policy, affinity and timer slack apply to the *calling thread* on Linux
(pid 0 is the calling thread), so call :func:`apply_realtime` from the thread that
runs the loop; :meth:`rig.runtime.loop.Loop.run` does so. mlockall is process-wide.

:func:`gc_paused` freezes the objects that exist when the loop starts
(``gc.freeze``) and disables the cyclic collector while the loop runs; it restores
the collector afterwards. :func:`switch_interval` lowers the interpreter's GIL switch
interval while the loop runs and restores it afterwards.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import errno
import gc
import os
import resource
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml

MCL_CURRENT = 1
"""mlockall flag: lock every page mapped now (linux/mman.h)."""
MCL_FUTURE = 2
"""mlockall flag: lock every page mapped from now on (linux/mman.h)."""
PR_SET_TIMERSLACK = 29
"""prctl option: set the calling thread's timer slack in nanoseconds (linux/prctl.h)."""
PR_GET_TIMERSLACK = 30
"""prctl option: read the calling thread's timer slack in nanoseconds (linux/prctl.h)."""


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """Options of the fixed-rate loop (``config/loop.toml``, table ``[loop]``).

    rate_hz: loop rate [Hz]; the period is ``round(1e9 / rate_hz)`` ns.
    spin_s: the loop sleeps until ``spin_s`` before each deadline, then busy-spins [s].
    stats_window: number of most recent cycles the statistics summarise [cycles].
    overrun_window: number of most recent cycles over which overruns are counted for
        the safety watchdog and the overrun warning [cycles].
    warn_lateness_p99_s: a summary whose lateness p99 exceeds this warns [s].
    warn_overruns: a summary with more overruns than this in ``overrun_window`` warns.
    sched_fifo_priority: SCHED_FIFO priority 1..99 for the loop thread; 0 = leave the
        scheduling policy alone.
    cpu_affinity: CPUs the loop thread is pinned to; empty = leave the affinity alone.
    mlockall: lock the process's current and future memory (no page faults in the loop).
    timer_slack_s: the loop thread's timer slack [s]; 0 = leave it (Linux default 50 us).
    gc_freeze: ``gc.freeze()`` and disable the cyclic collector while the loop runs.
    switch_interval_s: ``sys.setswitchinterval`` while the loop runs [s]: how long
        another Python thread may hold the GIL before it must hand it over; 0 = leave
        Python's default (5 ms), which a waking loop may otherwise wait for.
    """

    rate_hz: float = bounded(gt=0.0, le=20000.0, unit="Hz", default=1000.0)
    spin_s: float = bounded(ge=0.0, le=0.01, unit="s", default=150e-6)
    stats_window: int = bounded(ge=2, le=10_000_000, unit="cycles", default=10_000)
    overrun_window: int = bounded(ge=1, le=10_000_000, unit="cycles", default=1000)
    warn_lateness_p99_s: float = bounded(gt=0.0, unit="s", default=200e-6)
    warn_overruns: int = bounded(ge=0, default=0)
    sched_fifo_priority: int = bounded(ge=0, le=99, default=0)
    cpu_affinity: tuple[int, ...] = bounded(default=())
    mlockall: bool = bounded(default=False)
    timer_slack_s: float = bounded(ge=0.0, le=1.0, unit="s", default=0.0)
    gc_freeze: bool = bounded(default=True)
    switch_interval_s: float = bounded(ge=0.0, le=1.0, unit="s", default=0.0)

    def __post_init__(self) -> None:
        for cpu in self.cpu_affinity:
            if isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0:
                raise ValueError(f"cpu_affinity entries must be CPU numbers >= 0, got {cpu!r}")
        if len(set(self.cpu_affinity)) != len(self.cpu_affinity):
            raise ValueError(f"cpu_affinity lists a CPU twice: {list(self.cpu_affinity)}")
        if self.spin_s >= self.period_s:
            raise ValueError(
                f"spin_s = {self.spin_s!r} s must be shorter than the period "
                f"{self.period_s!r} s (rate_hz = {self.rate_hz!r})"
            )
        if 0.0 < self.timer_slack_s < 1e-9:
            raise ValueError(
                f"timer_slack_s = {self.timer_slack_s!r} s is below 1 ns; use 0 to leave it"
            )

    @property
    def period_ns(self) -> int:
        """The loop period [ns], an integer so deadlines never drift."""
        return round(1e9 / self.rate_hz)

    @property
    def period_s(self) -> float:
        """The loop period [s]."""
        return self.period_ns * 1e-9

    @property
    def spin_ns(self) -> int:
        """The busy-spin window before each deadline [ns]."""
        return round(self.spin_s * 1e9)


def load_loop_config(path: str | Path | None = None, table: str = "loop") -> LoopConfig:
    """Load :class:`LoopConfig` from ``[table]`` of a TOML file (default config/loop.toml)."""
    p = Path(path) if path is not None else CONFIG_DIR / "loop.toml"
    return loop_config_from_doc(load_toml(p), f"{p} [{table}]", table)


def loop_config_from_doc(doc: dict[str, Any], where: str, table: str = "loop") -> LoopConfig:
    """Build :class:`LoopConfig` from an already loaded document (e.g. after overrides)."""
    return from_table(LoopConfig, doc.get(table, {}), where)


@dataclass(frozen=True, slots=True)
class RtResult:
    """The outcome of one real-time option.

    option: the option's config key (``sched_fifo_priority``, ``cpu_affinity``, ...).
    ok: the operating system accepted it.
    message: what was done, or what was refused, why, and how to allow it.
    """

    option: str
    ok: bool
    message: str

    def __str__(self) -> str:
        return f"{self.option}: {'ok' if self.ok else 'refused'}: {self.message}"


class _Libc(Protocol):
    def mlockall(self, flags: int) -> int: ...
    def munlockall(self) -> int: ...
    def prctl(self, option: int, arg2: int, arg3: int, arg4: int, arg5: int) -> int: ...


def _load_libc() -> _Libc | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


_libc_loader: Callable[[], _Libc | None] = _load_libc
"""Where :func:`apply_realtime` gets libc from (tests replace it)."""


def _errno_text(code: int) -> str:
    name = errno.errorcode.get(code, str(code))
    return f"{os.strerror(code)} ({name})"


def _rlimit_text(which: int, unit: str) -> str:
    soft, hard = resource.getrlimit(which)

    def fmt(v: int) -> str:
        return "unlimited" if v == resource.RLIM_INFINITY else f"{v}{unit}"

    return f"soft {fmt(soft)}, hard {fmt(hard)}"


def set_sched_fifo(priority: int, who: str = "loop thread") -> RtResult:
    """Put the calling thread (``who``, for the message) under SCHED_FIFO at
    ``priority`` (1..99)."""
    key = "sched_fifo_priority"
    if not hasattr(os, "sched_setscheduler"):
        return RtResult(key, False, "SCHED_FIFO is not available on this operating system")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        return RtResult(key, False, f"priority {priority} is outside SCHED_FIFO's {lo}..{hi}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        code = exc.errno or 0
        hint = ""
        if code == errno.EPERM:
            hint = (
                f"; needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} "
                f"(now {_rlimit_text(resource.RLIMIT_RTPRIO, '')}; systemd: "
                f"LimitRTPRIO={priority}), and in a cgroup an RT runtime budget"
            )
        return RtResult(
            key, False, f"SCHED_FIFO priority {priority} refused: {_errno_text(code)}{hint}"
        )
    return RtResult(key, True, f"{who} runs SCHED_FIFO priority {priority}")


def set_affinity(cpus: tuple[int, ...], who: str = "loop thread") -> RtResult:
    """Pin the calling thread (``who``, for the message) to ``cpus``."""
    key = "cpu_affinity"
    if not hasattr(os, "sched_setaffinity"):
        return RtResult(key, False, "CPU affinity is not available on this operating system")
    wanted = sorted(set(cpus))
    allowed = sorted(os.sched_getaffinity(0))
    try:
        os.sched_setaffinity(0, wanted)
    except (ValueError, OverflowError) as exc:
        return RtResult(
            key, False, f"affinity to CPUs {wanted} refused: {exc} (allowed: {allowed})"
        )
    except OSError as exc:
        code = exc.errno or 0
        missing = sorted(set(wanted) - set(allowed))
        hint = ""
        if missing:
            hint = (
                f"; CPU(s) {missing} do not exist or are not allowed for this process "
                f"(allowed: {allowed}; the machine has {os.cpu_count()} CPU(s))"
            )
        return RtResult(key, False, f"affinity to CPUs {wanted} refused: {_errno_text(code)}{hint}")
    return RtResult(key, True, f"{who} pinned to CPUs {wanted}")


HELPER_FIFO_PRIORITY = 1
"""SCHED_FIFO priority of a process's other Python threads when its loop runs RT."""


def set_helper_rt(config: LoopConfig, who: str) -> RtResult | None:
    """Put the calling helper thread (``who``: the operator thread, a main thread) under
    SCHED_FIFO priority 1 when the loop of ``config`` runs SCHED_FIFO; None otherwise.

    Every Python thread of the process takes the GIL. A helper at normal priority can
    be preempted by any ordinary process while it holds the GIL (on the 2-core machine:
    the other process's recorder writer), and the loop then waits for it for a time
    slice, a priority inversion through the GIL. At FIFO 1 no ordinary process
    preempts it, and the loop, the recorder's shipper and the transport threads still
    preempt it at once.
    """
    if config.sched_fifo_priority <= HELPER_FIFO_PRIORITY:
        return None
    return set_sched_fifo(HELPER_FIFO_PRIORITY, who)


TRANSPORT_PRIORITY_BELOW_LOOP = 20
"""zenoh's link threads run SCHED_FIFO this much below a SCHED_FIFO loop."""
TRANSPORT_THREADS = ("rx-", "tx-")
"""Name prefixes of zenoh's link threads (receive and transmit of each link)."""


class ThreadRaiser:
    """Puts the transport's threads of this process (zenoh's ``rx-N`` / ``tx-N`` link
    threads, found by name in ``/proc/self/task``) under SCHED_FIFO beneath the loop.

    The laser frames reach the loop through those threads. At normal priority, on a
    2-core machine where two SCHED_FIFO loops and the recorders' writers also run,
    they waited 5-10 ms for a CPU now and then: the plant sent its frames every 1 ms,
    the daemon received none for up to 18 ms, then a burst, and its E2E timeout
    watchdog faulted the rig (rig demo recordings). Threads appear when a link comes
    up, so :meth:`poll` is called periodically by a non-loop thread; each thread is
    set once. Does nothing unless the loop runs SCHED_FIFO.
    """

    def __init__(self, config: LoopConfig) -> None:
        prio = config.sched_fifo_priority
        self.priority = max(1, prio - TRANSPORT_PRIORITY_BELOW_LOOP) if prio else 0
        self._done: set[int] = set()

    def poll(self) -> list[RtResult]:
        """Set the transport threads not seen before; returns what was done or refused."""
        if not self.priority or not hasattr(os, "sched_setscheduler"):
            return []
        out: list[RtResult] = []
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            return []
        for tid in tids:
            if tid in self._done:
                continue
            try:
                with open(f"/proc/self/task/{tid}/comm") as fh:
                    name = fh.read().strip()
            except OSError:
                continue
            if not name.startswith(TRANSPORT_THREADS):
                continue
            self._done.add(tid)
            ok, what = True, f"runs SCHED_FIFO priority {self.priority}"
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self.priority))
            except OSError as exc:
                ok = False
                what = f"not raised to SCHED_FIFO {self.priority}: {_errno_text(exc.errno or 0)}"
            out.append(RtResult("transport_threads", ok, f"zenoh thread {name} {what}"))
        return out


def lock_memory(libc: _Libc | None = None) -> RtResult:
    """mlockall(MCL_CURRENT | MCL_FUTURE) for the whole process."""
    key = "mlockall"
    lib = libc if libc is not None else _libc_loader()
    if lib is None:
        return RtResult(key, False, "libc could not be loaded: mlockall is not available")
    if lib.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        code = ctypes.get_errno()
        hint = ""
        if code in (errno.ENOMEM, errno.EPERM, errno.EAGAIN):
            hint = (
                f"; needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK larger than the process "
                f"(now {_rlimit_text(resource.RLIMIT_MEMLOCK, ' bytes')}; systemd: "
                f"LimitMEMLOCK=infinity)"
            )
        return RtResult(key, False, f"mlockall refused: {_errno_text(code)}{hint}")
    return RtResult(key, True, "process memory locked (MCL_CURRENT | MCL_FUTURE)")


def set_timer_slack(slack_s: float, libc: _Libc | None = None) -> RtResult:
    """Set the calling thread's timer slack (how late the kernel may wake a sleep) [s]."""
    key = "timer_slack_s"
    lib = libc if libc is not None else _libc_loader()
    if lib is None:
        return RtResult(key, False, "libc could not be loaded: prctl is not available")
    ns = max(1, round(slack_s * 1e9))
    if lib.prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        code = ctypes.get_errno()
        return RtResult(key, False, f"timer slack {ns} ns refused: {_errno_text(code)}")
    return RtResult(key, True, f"timer slack {ns} ns")


def timer_slack_ns(libc: _Libc | None = None) -> int | None:
    """The calling thread's timer slack [ns], or None when prctl is unavailable."""
    lib = libc if libc is not None else _libc_loader()
    if lib is None:
        return None
    value = lib.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if value < 0 else int(value)


def apply_realtime(config: LoopConfig) -> list[RtResult]:
    """Apply the real-time options of ``config`` to the calling thread and process.

    Options left at their "off" value are not touched and give no result. Never
    raises for a refusal: each refusal is an :class:`RtResult` with ``ok=False``.
    """
    results: list[RtResult] = []
    if config.mlockall:
        results.append(lock_memory())
    if config.cpu_affinity:
        results.append(set_affinity(config.cpu_affinity))
    if config.timer_slack_s > 0.0:
        results.append(set_timer_slack(config.timer_slack_s))
    if config.sched_fifo_priority > 0:
        results.append(set_sched_fifo(config.sched_fifo_priority))
    return results


@contextlib.contextmanager
def gc_paused(enabled: bool = True) -> Iterator[None]:
    """While the block runs: objects frozen out of the collector and the collector off.

    On entry: a full collection, ``gc.freeze()`` (everything alive now is ignored by
    later collections) and ``gc.disable()``. On exit: ``gc.unfreeze()`` and the
    collector is re-enabled if it was enabled before. ``enabled=False`` does nothing.
    """
    if not enabled:
        yield
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@contextlib.contextmanager
def switch_interval(interval_s: float) -> Iterator[RtResult | None]:
    """While the block runs: ``sys.setswitchinterval(interval_s)``; restored after.

    Yields what was done as an :class:`RtResult`, or None for ``interval_s = 0``
    (leave the interpreter's setting).
    """
    if interval_s <= 0.0:
        yield None
        return
    old = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    try:
        yield RtResult(
            "switch_interval_s",
            True,
            f"GIL switch interval {interval_s * 1e6:.0f} us (was {old * 1e6:.0f} us)",
        )
    finally:
        sys.setswitchinterval(old)


def describe(config: LoopConfig) -> dict[str, Any]:
    """The loop configuration as a plain dict (for status, logs and recordings)."""
    out = dataclasses.asdict(config)
    out["cpu_affinity"] = list(config.cpu_affinity)
    out["period_s"] = config.period_s
    return out
