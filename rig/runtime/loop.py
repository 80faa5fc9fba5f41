"""The fixed-rate control loop: the one place in the program that owns time.

Deadlines are absolute on the monotonic clock (``time.monotonic_ns``): deadline k is
``t0 + k * period`` in integer nanoseconds, so the rate never drifts. Before each
deadline the loop sleeps until ``spin_s`` before it (``time.sleep`` is relative and
wakes late by up to the timer slack and scheduling delay), then busy-spins the rest.
At the deadline it runs, in this order::

    cycle.read(t, dt)    # drivers: take the newest frames in
    cycle.update(t, dt)  # safety and controller
    cycle.write(t, dt)   # drivers: send the commands out

``t`` is the deadline's time since the loop started [s] (an exact multiple of the
period: deadline index times period); ``dt`` is the actual period, the time since the
previous cycle started [s] (for the first cycle, since one period before deadline 0,
i.e. the nominal period plus the first cycle's lateness). Nothing else in
the program sleeps or reads the clock for the loop: everything gets ``t`` and ``dt``.

Overruns, as ros2_control's controller_manager handles them: when a cycle ends after
the next deadline, the deadlines already past are skipped, not run late; the next
deadline is the first one still in the future, and the number skipped is counted.
A cycle that ends exactly at the next deadline is not an overrun.

The loop allocates nothing per cycle beyond the ints and floats Python must create:
statistics go into the preallocated ring buffers of :class:`rig.runtime.stats.LoopStats`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

from roller_rig.rig.runtime.rt import (
    LoopConfig,
    RtResult,
    apply_realtime,
    gc_paused,
    switch_interval,
)
from roller_rig.rig.runtime.stats import LoopStats, LoopStatsSummary


class Cycle(Protocol):
    """What the loop runs each cycle. None of the three may block or sleep.

    t: deadline time since the loop started [s]; dt: actual period [s].
    """

    def read(self, t: float, dt: float) -> None: ...

    def update(self, t: float, dt: float) -> None: ...

    def write(self, t: float, dt: float) -> None: ...


@dataclass(frozen=True, slots=True)
class LoopResult:
    """How a :meth:`Loop.run` ended.

    cycles: cycles run; skipped: deadlines skipped; overruns: cycles that overran.
    duration_s: from the first deadline to the end of the last cycle [s].
    rt_results: what the real-time set-up did (empty if nothing was asked for).
    summary: the final timing statistics (None if no cycle ran).
    """

    cycles: int
    skipped: int
    overruns: int
    duration_s: float
    rt_results: tuple[RtResult, ...]
    summary: LoopStatsSummary | None


class Loop:
    """A fixed-rate loop running one :class:`Cycle`.

    config: rate, spin window, statistics windows and real-time options.
    max_cycles: stop after this many cycles (tests, benchmarks); None = until stopped.
    stats: the statistics to fill; a new :class:`LoopStats` from ``config`` if None
        (pass one in when the cycle itself needs it, e.g. the safety watchdog reading
        :attr:`LoopStats.window_overruns`).
    apply_rt: apply ``config``'s real-time options at the start of :meth:`run`.

    Call :meth:`run` in the thread that is to be the loop thread; call
    :meth:`request_stop` from any thread.
    """

    def __init__(
        self,
        cycle: Cycle,
        config: LoopConfig,
        *,
        max_cycles: int | None = None,
        stats: LoopStats | None = None,
        apply_rt: bool = True,
    ) -> None:
        if max_cycles is not None and max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1 or None, got {max_cycles}")
        self.cycle = cycle
        self.config = config
        self.max_cycles = max_cycles
        self.stats = (
            stats
            if stats is not None
            else LoopStats(config.stats_window, config.overrun_window, config.period_s)
        )
        self.apply_rt = apply_rt
        self.rt_results: tuple[RtResult, ...] = ()
        """What the real-time set-up reported; filled at the start of :meth:`run`."""
        self.t0_ns = 0
        """Monotonic time of deadline 0 [ns]; set when :meth:`run` starts."""
        self.cycle_end_ns = 0
        """Monotonic time the newest cycle's write ended [ns] (0 before the first): a
        helper thread that must not run during a cycle (the recorder's) compares it
        with the newest deadline."""
        self._stop = False
        self.running = False

    def request_stop(self) -> None:
        """Ask the loop to stop; it finishes the current cycle and returns.

        A sleeping loop notices within one period.
        """
        self._stop = True

    def run(self) -> LoopResult:
        """Run cycles until stopped or ``max_cycles`` is reached; blocks.

        Applies the real-time options first (in this thread; see :mod:`rig.runtime.rt`), then
        freezes the collector and sets the GIL switch interval as configured, and
        restores both when it returns. Exceptions from the cycle propagate (after the
        restore): the cycle is expected to report errors as status, not raise.
        """
        self._stop = False
        results = apply_realtime(self.config) if self.apply_rt else []
        with (
            gc_paused(self.config.gc_freeze),
            switch_interval(self.config.switch_interval_s) as switched,
        ):
            if switched is not None:
                results.append(switched)
            self.rt_results = tuple(results)
            self.running = True
            try:
                duration_ns = self._run()
            finally:
                self.running = False
        stats = self.stats
        return LoopResult(
            cycles=stats.cycles,
            skipped=stats.skipped_total,
            overruns=stats.overruns_total,
            duration_s=duration_ns * 1e-9,
            rt_results=self.rt_results,
            summary=stats.summary(),
        )

    def _run(self) -> int:
        # Everything the hot path touches is a local: no attribute look-ups per cycle
        # beyond the three bound methods and the stop flag.
        clock = time.monotonic_ns
        sleep = time.sleep
        period = self.config.period_ns
        spin = self.config.spin_ns
        period_s = self.config.period_s
        read = self.cycle.read
        update = self.cycle.update
        write = self.cycle.write
        record = self.stats.record
        remaining = self.max_cycles if self.max_cycles is not None else -1

        # Deadline 0 one period from now, so the first cycle starts on time too.
        t0 = clock() + period
        self.t0_ns = t0
        k = 0  # deadline index
        deadline = t0
        prev_start = t0 - period
        end = t0
        while not self._stop and remaining != 0:
            now = clock()
            wait = deadline - spin - now
            if wait > 0:
                sleep(wait * 1e-9)
            start = clock()
            while start < deadline:
                start = clock()
            lateness = start - deadline
            t = k * period_s
            dt = (start - prev_start) * 1e-9
            read(t, dt)
            t_read = clock()
            update(t, dt)
            t_update = clock()
            write(t, dt)
            end = clock()
            self.cycle_end_ns = end
            # Overrun: this cycle ended after the next deadline. Skip every deadline
            # already past; the next one is the first strictly in the future.
            k += 1
            deadline += period
            skipped = 0
            if end > deadline:
                skipped = (end - deadline) // period + 1
                k += skipped
                deadline += skipped * period
            record(
                start - prev_start,
                lateness,
                t_read - start,
                t_update - t_read,
                end - t_update,
                skipped,
            )
            prev_start = start
            remaining -= 1
        return end - t0
