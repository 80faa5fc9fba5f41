"""The fixed-rate loop, in short real runs: counts, order, skip logic, stop, gc.

The loop owns the real monotonic clock, so these tests run it for real at 500 Hz
(100 Hz for the stall tests) for a fraction of a second. They assert on counts and on
the deadline arithmetic (t is an exact multiple of the period), never on timing
precision: an unplanned overrun on a busy machine is accounted for, not assumed away.
"""

from __future__ import annotations

import array
import gc
import itertools
import sys
import threading
import time

import pytest

from roller_rig.rig.runtime.loop import Loop
from roller_rig.rig.runtime.rt import LoopConfig

RATE = 500.0
PERIOD = 1.0 / RATE
CFG = LoopConfig(rate_hz=RATE, spin_s=150e-6, stats_window=1000, overrun_window=100)


class Recorder:
    """A cycle that records its calls; optionally stalls in update at given cycles."""

    def __init__(self, stall: dict[int, float] | None = None, period: float = PERIOD) -> None:
        self.period = period
        self.calls: list[tuple[str, float, float]] = []
        self.ts: list[float] = []
        self.dts: list[float] = []
        self.stall = stall or {}
        self.loop: Loop | None = None
        self.stop_at: int | None = None

    def read(self, t: float, dt: float) -> None:
        self.calls.append(("read", t, dt))

    def update(self, t: float, dt: float) -> None:
        self.calls.append(("update", t, dt))
        n = len(self.ts)
        self.ts.append(t)
        self.dts.append(dt)
        if n in self.stall:
            # Stall until an absolute time: `periods` after this cycle's deadline.
            assert self.loop is not None
            target = self.loop.t0_ns + round((t + self.stall[n] * self.period) * 1e9)
            while time.monotonic_ns() < target:
                time.sleep(50e-6)
        if self.stop_at is not None and n == self.stop_at:
            assert self.loop is not None
            self.loop.request_stop()

    def write(self, t: float, dt: float) -> None:
        self.calls.append(("write", t, dt))


def run(cycle: Recorder, max_cycles: int | None, cfg: LoopConfig = CFG) -> Loop:
    loop = Loop(cycle, cfg, max_cycles=max_cycles, apply_rt=False)
    cycle.loop = loop
    loop.run()
    return loop


def gaps(ts: list[float], period: float = PERIOD) -> list[int]:
    """Deadline steps between consecutive cycles (1 = no deadline skipped)."""
    return [round((b - a) / period) for a, b in itertools.pairwise(ts)]


def test_runs_max_cycles_in_read_update_write_order() -> None:
    c = Recorder()
    loop = run(c, 40)
    assert len(c.ts) == 40
    assert [name for name, _, _ in c.calls] == ["read", "update", "write"] * 40
    # the three phases of one cycle see the same t and dt
    for k in range(40):
        r, u, w = c.calls[3 * k : 3 * k + 3]
        assert r[1:] == u[1:] == w[1:]
    assert c.ts[0] == 0.0
    assert loop.stats.cycles == 40


def test_t_is_the_deadline_an_exact_multiple_of_the_period() -> None:
    c = Recorder()
    run(c, 30)
    for t in c.ts:
        k = round(t / PERIOD)
        assert t == k * CFG.period_s
    assert all(g >= 1 for g in gaps(c.ts))


def test_counters_agree_with_the_deadlines_seen() -> None:
    c = Recorder()
    loop = run(c, 60)
    g = gaps(c.ts)
    # every deadline not run was counted as skipped, each gap > 1 was one overrun
    # (the last cycle's own skip, if any, is counted but never seen as a gap)
    last = loop.stats.last_skipped
    assert loop.stats.skipped_total == sum(x - 1 for x in g) + last
    assert loop.stats.overruns_total == sum(1 for x in g if x > 1) + (last > 0)


SLOW = LoopConfig(rate_hz=100.0, spin_s=150e-6, stats_window=100, overrun_window=100)
"""100 Hz for the stall tests: a stall ends half a period (5 ms) from the next deadline,
so the machine's own hiccups cannot change which deadline is next."""


@pytest.mark.parametrize(("stall_periods", "expected_skip"), [(1.5, 1), (2.5, 2), (4.5, 4)])
def test_an_overrun_skips_the_missed_deadlines(stall_periods: float, expected_skip: int) -> None:
    c = Recorder(stall={10: stall_periods}, period=SLOW.period_s)
    loop = Loop(c, SLOW, max_cycles=20, apply_rt=False)
    c.loop = loop
    result = loop.run()
    g = gaps(c.ts, SLOW.period_s)
    # cycle 10 ended `stall_periods` after its deadline: the next cycle runs at the
    # first deadline still in the future
    assert g[10] == expected_skip + 1
    # every other gap is an unplanned overrun of a busy machine, counted the same way
    unplanned = [x - 1 for i, x in enumerate(g) if i != 10 and x > 1]
    last = loop.stats.last_skipped  # the last cycle's skip is invisible in the gaps
    assert result.skipped == expected_skip + sum(unplanned) + last
    assert result.overruns == 1 + len(unplanned) + (last > 0)
    assert result.cycles == 20
    assert result.summary is not None and result.summary.cycles == 20
    # dt after the stall covers the whole gap
    assert c.dts[11] > (expected_skip + 0.5) * SLOW.period_s


def test_request_stop_from_inside_finishes_the_cycle() -> None:
    c = Recorder()
    c.stop_at = 5
    loop = run(c, None)
    assert len(c.ts) == 6
    assert c.calls[-1][0] == "write"
    assert loop.stats.cycles == 6


def test_request_stop_from_another_thread() -> None:
    c = Recorder()
    loop = Loop(c, CFG, apply_rt=False)
    th = threading.Thread(target=loop.run)
    th.start()
    give_up = time.monotonic() + 5.0
    while loop.stats.cycles < 5 and time.monotonic() < give_up:
        time.sleep(0.01)
    assert loop.running
    loop.request_stop()
    th.join(timeout=2.0)
    assert not th.is_alive()
    assert not loop.running
    assert len(c.ts) == loop.stats.cycles > 0


def test_gc_is_frozen_and_disabled_while_running_and_restored_after() -> None:
    seen: list[bool] = []

    class C(Recorder):
        def update(self, t: float, dt: float) -> None:
            seen.append(gc.isenabled())

    assert gc.isenabled()
    run(C(), 3)
    assert seen == [False, False, False]
    assert gc.isenabled()
    seen.clear()
    run(C(), 3, LoopConfig(rate_hz=RATE, gc_freeze=False))
    assert seen == [True, True, True]


def test_an_exception_in_the_cycle_propagates_and_restores_gc() -> None:
    class Boom(Recorder):
        def update(self, t: float, dt: float) -> None:
            if t > 3 * PERIOD:
                raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        run(Boom(), 100)
    assert gc.isenabled()


def test_rt_options_are_applied_in_the_loop_thread_and_reported() -> None:
    import os

    cpus = tuple(sorted(os.sched_getaffinity(0)))
    loop = Loop(Recorder(), LoopConfig(rate_hz=RATE, cpu_affinity=cpus), max_cycles=2)
    result = loop.run()
    assert [r.option for r in result.rt_results] == ["cpu_affinity"]
    assert result.rt_results[0].ok
    assert loop.rt_results == result.rt_results


def test_switch_interval_applies_while_running_and_is_reported() -> None:
    seen: list[float] = []

    class C(Recorder):
        def update(self, t: float, dt: float) -> None:
            seen.append(sys.getswitchinterval())

    before = sys.getswitchinterval()
    loop = Loop(C(), LoopConfig(rate_hz=RATE, switch_interval_s=2e-4), max_cycles=2)
    result = loop.run()
    assert seen == [pytest.approx(2e-4)] * 2
    assert sys.getswitchinterval() == before
    assert [r.option for r in result.rt_results] == ["switch_interval_s"]


def test_the_loop_does_not_keep_allocating() -> None:
    blocks = array.array("q", bytes(8 * 400))

    class Nop:
        k = 0

        def read(self, t: float, dt: float) -> None:
            pass

        def update(self, t: float, dt: float) -> None:
            blocks[self.k] = sys.getallocatedblocks()
            self.k += 1

        def write(self, t: float, dt: float) -> None:
            pass

    Loop(Nop(), LoopConfig(rate_hz=2000.0, spin_s=100e-6), max_cycles=400, apply_rt=False).run()
    # after warm-up the number of live memory blocks stays flat
    assert blocks[399] - blocks[100] < 20


def test_bad_max_cycles_is_refused() -> None:
    with pytest.raises(ValueError, match="max_cycles"):
        Loop(Recorder(), CFG, max_cycles=0)
