"""Loop timing statistics: preallocated ring buffers filled by the loop, summarised on request.

The loop calls :meth:`LoopStats.record` once per cycle. It writes a few integers into
preallocated numpy ring buffers and updates a running count of overruns over the last
``overrun_window`` cycles; it allocates nothing else and never blocks.

Any other thread (telemetry, status) calls :meth:`LoopStats.summary`, which copies the
buffers without a lock and computes a frozen :class:`LoopStatsSummary` off the hot
path. The copy is lock-free: the loop may overwrite a few of the oldest slots while
they are copied, so a summary may hold a handful of samples from newer cycles in place
of the oldest ones. Every statistic here is a marginal (mean, std, percentile, max of
one quantity), so the summary is still one of the most recent ``stats_window`` cycles.

:func:`check_warnings` compares a summary with thresholds and returns the warnings as
strings for the caller to publish; nothing here logs.

All times are kept in integer nanoseconds in the buffers and reported in seconds.
"""

from __future__ import annotations

import array
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

_NS = 1e-9


def _zeros(n: int) -> array.array[int]:
    return array.array("q", bytes(8 * n))


def _view(buf: array.array[int], n: int) -> npt.NDArray[np.int64]:
    return np.frombuffer(buf, dtype=np.int64, count=n)


@dataclass(frozen=True, slots=True)
class LoopStatsSummary:
    """Loop timing over the most recent ``samples`` cycles (at most the stats window).

    period_*: the actual period, the time between the starts of consecutive cycles [s]
        (a cycle after skipped deadlines counts its whole gap).
    lateness_*: how late each cycle started after its deadline [s] (p50, p99: percentiles
        with linear interpolation, numpy's default).
    read_*, update_*, write_*: execution time of each phase [s].
    overruns_window: cycles that ended after the next deadline, over the last
        ``overrun_window`` cycles; skipped_window: deadlines skipped over the same cycles.
    cycles, overruns_total, skipped_total: counts since the loop started.
    """

    samples: int
    period_nominal_s: float
    period_mean_s: float
    period_std_s: float
    period_min_s: float
    period_max_s: float
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    read_mean_s: float
    read_max_s: float
    update_mean_s: float
    update_max_s: float
    write_mean_s: float
    write_max_s: float
    overruns_window: int
    skipped_window: int
    overrun_window: int
    cycles: int
    overruns_total: int
    skipped_total: int

    def as_dict(self) -> dict[str, float | int]:
        """The summary as a flat dict of numbers (for JSON telemetry)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


class LoopStats:
    """Ring buffers of per-cycle timing, written by the loop thread only.

    stats_window: cycles kept for the timing statistics.
    overrun_window: cycles over which :attr:`window_overruns` counts overruns.
    period_nominal_s: the loop's nominal period [s] (reported in summaries).
    """

    __slots__ = (
        "_i",
        "_j",
        "_lateness",
        "_overrun",
        "_period",
        "_read",
        "_skip",
        "_update",
        "_write",
        "cycles",
        "last_skipped",
        "overrun_window",
        "overruns_total",
        "period_nominal_s",
        "skipped_total",
        "stats_window",
        "window_overruns",
        "window_skipped",
    )

    def __init__(self, stats_window: int, overrun_window: int, period_nominal_s: float) -> None:
        if stats_window < 1:
            raise ValueError(f"stats_window must be >= 1, got {stats_window}")
        if overrun_window < 1:
            raise ValueError(f"overrun_window must be >= 1, got {overrun_window}")
        self.stats_window = stats_window
        self.overrun_window = overrun_window
        self.period_nominal_s = period_nominal_s
        # array.array: item access from Python is cheaper than numpy's, and numpy
        # reads the same memory without a copy (np.frombuffer) for the summary.
        self._period = _zeros(stats_window)
        self._lateness = _zeros(stats_window)
        self._read = _zeros(stats_window)
        self._update = _zeros(stats_window)
        self._write = _zeros(stats_window)
        # Per-cycle overrun flag (0/1) and skipped-deadline count, over overrun_window.
        self._overrun = _zeros(overrun_window)
        self._skip = _zeros(overrun_window)
        self._i = 0
        self._j = 0
        self.cycles = 0
        """Cycles recorded since start (or the last :meth:`reset`)."""
        self.overruns_total = 0
        """Cycles that ended after their next deadline, since start."""
        self.skipped_total = 0
        """Deadlines skipped because of overruns, since start."""
        self.window_overruns = 0
        """Overruns among the last ``overrun_window`` cycles (kept current per cycle)."""
        self.window_skipped = 0
        """Skipped deadlines among the last ``overrun_window`` cycles."""
        self.last_skipped = 0
        """Deadlines skipped after the most recent cycle (0 = it did not overrun)."""

    def reset(self) -> None:
        """Forget every sample (call from the loop thread, or while the loop is stopped)."""
        for buf in (
            self._period,
            self._lateness,
            self._read,
            self._update,
            self._write,
            self._overrun,
            self._skip,
        ):
            np.frombuffer(buf, dtype=np.int64)[:] = 0
        self._i = self._j = 0
        self.cycles = self.overruns_total = self.skipped_total = 0
        self.window_overruns = self.window_skipped = self.last_skipped = 0

    def record(
        self,
        period_ns: int,
        lateness_ns: int,
        read_ns: int,
        update_ns: int,
        write_ns: int,
        skipped: int,
    ) -> None:
        """Store one cycle (hot path; loop thread only).

        period_ns: start of this cycle minus start of the previous one [ns].
        lateness_ns: start of this cycle minus its deadline [ns].
        read_ns, update_ns, write_ns: execution time of each phase [ns].
        skipped: deadlines skipped after this cycle because it overran (0 = no overrun).
        """
        i = self._i
        self._period[i] = period_ns
        self._lateness[i] = lateness_ns
        self._read[i] = read_ns
        self._update[i] = update_ns
        self._write[i] = write_ns
        i += 1
        self._i = 0 if i == self.stats_window else i
        j = self._j
        over = 1 if skipped > 0 else 0
        self.window_overruns += over - self._overrun[j]
        self.window_skipped += skipped - self._skip[j]
        self._overrun[j] = over
        self._skip[j] = skipped
        j += 1
        self._j = 0 if j == self.overrun_window else j
        self.overruns_total += over
        self.skipped_total += skipped
        self.last_skipped = skipped
        # The count goes last: a reader that sees it sees the samples before it.
        self.cycles += 1

    def last_phases_ns(self) -> tuple[int, int, int, int]:
        """The most recently recorded cycle's (lateness, read, update, write) [ns].

        All zero before the first cycle and after :meth:`reset`. Cheap enough for the
        loop thread (four reads of the ring buffers); from another thread the four
        values may belong to two consecutive cycles.
        """
        j = self._i - 1
        if j < 0:
            j = self.stats_window - 1
        return self._lateness[j], self._read[j], self._update[j], self._write[j]

    def summary(self) -> LoopStatsSummary | None:
        """Statistics of the most recent cycles, or None before the first cycle.

        Safe to call from any thread while the loop runs (see the module docstring).
        The period std is the population standard deviation (ddof = 0).
        """
        cycles = self.cycles
        overruns_total = self.overruns_total
        skipped_total = self.skipped_total
        overruns_window = self.window_overruns
        skipped_window = self.window_skipped
        if cycles == 0:
            return None
        n = min(cycles, self.stats_window)
        period = _view(self._period, n).astype(np.float64) * _NS
        lateness = _view(self._lateness, n).astype(np.float64) * _NS
        read = _view(self._read, n).copy()
        update = _view(self._update, n).copy()
        write = _view(self._write, n).copy()
        p50, p99 = np.percentile(lateness, [50.0, 99.0])
        return LoopStatsSummary(
            samples=n,
            period_nominal_s=self.period_nominal_s,
            period_mean_s=float(period.mean()),
            period_std_s=float(period.std()),
            period_min_s=float(period.min()),
            period_max_s=float(period.max()),
            lateness_p50_s=float(p50),
            lateness_p99_s=float(p99),
            lateness_max_s=float(lateness.max()),
            read_mean_s=float(read.mean()) * _NS,
            read_max_s=float(read.max()) * _NS,
            update_mean_s=float(update.mean()) * _NS,
            update_max_s=float(update.max()) * _NS,
            write_mean_s=float(write.mean()) * _NS,
            write_max_s=float(write.max()) * _NS,
            overruns_window=overruns_window,
            skipped_window=skipped_window,
            overrun_window=self.overrun_window,
            cycles=cycles,
            overruns_total=overruns_total,
            skipped_total=skipped_total,
        )


def check_warnings(
    summary: LoopStatsSummary, lateness_p99_s: float, max_overruns: int
) -> tuple[str, ...]:
    """Warnings for a summary past its thresholds, as text for the caller to publish.

    lateness_p99_s: warn when the lateness p99 is above this [s].
    max_overruns: warn when more than this many overruns fell in the overrun window.
    """
    out: list[str] = []
    if summary.lateness_p99_s > lateness_p99_s:
        out.append(
            f"loop lateness p99 {summary.lateness_p99_s * 1e6:.0f} us exceeds "
            f"{lateness_p99_s * 1e6:.0f} us (over the last {summary.samples} cycles)"
        )
    if summary.overruns_window > max_overruns:
        out.append(
            f"{summary.overruns_window} loop overrun(s) in the last {summary.overrun_window} "
            f"cycles (more than {max_overruns}), {summary.skipped_window} deadline(s) skipped"
        )
    return tuple(out)
