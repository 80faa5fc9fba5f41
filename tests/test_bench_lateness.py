"""The estimator of bench/bench_recorder_lateness.py's interleaved method (the
lateness target is judged by it): segments split into off/on pairs at the right
deadlines, the guarded transients kept out of the figures and reported apart, skipped
deadlines counted per condition, a partial pair left out, and the bootstrap interval
bracketing a known growth (and zero when there is none)."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest
from benchmod import load_bench


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_bench("bench_recorder_lateness")


SEGMENT = 100
GUARD = 20


def _run(rng: np.random.Generator, pairs: int, growth_ns: int, extra: int = 0) -> np.ndarray:
    """Lateness per deadline [ns]: off segments 10-20 us, on segments the same plus
    ``growth_ns``; each segment's guard holds a 5 ms outlier; ``extra`` deadlines of a
    partial pair at the end hold 1 s."""
    late = []
    for _ in range(pairs):
        for add in (0, growth_ns):
            seg = rng.integers(10_000, 20_000, SEGMENT) + add
            seg[GUARD // 2] = 5_000_000
            late.append(seg)
    late.append(np.full(extra, 1_000_000_000))
    return np.concatenate(late).astype(np.int64)


def test_pairs_guards_and_skips(bench: ModuleType) -> None:
    rng = np.random.default_rng(1)
    late = _run(rng, 3, 30_000, extra=SEGMENT + 7)
    # two skipped deadlines after the guard of the second "on" segment, one in a guard
    late[3 * SEGMENT + GUARD + 5] = -1
    late[3 * SEGMENT + GUARD + 6] = -1
    late[2 * SEGMENT + 3] = -1
    r = bench.Interleaved.from_run(late, SEGMENT, GUARD)
    assert len(r.pairs) == 3  # the partial pair at the end is left out
    assert r.deadlines == {"off": 3 * (SEGMENT - GUARD), "on": 3 * (SEGMENT - GUARD)}
    assert r.skipped == {"off": 0, "on": 2}
    off, on = r.cycles("off"), r.cycles("on")
    assert len(off) == 3 * (SEGMENT - GUARD) and len(on) == 3 * (SEGMENT - GUARD) - 2
    assert off.max() < 20.0 and 40.0 <= on.min() and on.max() < 50.0  # no guard outlier
    assert r.growth == pytest.approx(30.0, abs=1.0)
    assert r.paired == pytest.approx(30.0, abs=1.5)
    # the guards: every "on" head is a start, every "off" head but the loop's first a stop
    assert r.transients["start"].max() == pytest.approx(5000.0)
    assert len(r.transients["start"]) == 3 * GUARD
    assert len(r.transients["stop"]) == 2 * GUARD - 1  # one guard deadline was skipped


def test_merge_pools_the_runs(bench: ModuleType) -> None:
    rng = np.random.default_rng(2)
    a = bench.Interleaved.from_run(_run(rng, 2, 0), SEGMENT, GUARD)
    b = bench.Interleaved.from_run(_run(rng, 3, 50_000), SEGMENT, GUARD)
    m = bench.Interleaved.merge([a, b])
    assert len(m.pairs) == 5
    assert m.deadlines["on"] == a.deadlines["on"] + b.deadlines["on"]
    assert len(m.cycles("on")) == len(a.cycles("on")) + len(b.cycles("on"))
    assert len(m.transients["start"]) == 5 * GUARD


@pytest.mark.parametrize("growth_ns", [0, 25_000])
def test_interval_brackets_the_true_growth(bench: ModuleType, growth_ns: int) -> None:
    rng = np.random.default_rng(3)
    r = bench.Interleaved.from_run(_run(rng, 20, growth_ns), SEGMENT, GUARD)
    lo, hi = r.growth_ci(resamples=200)
    assert lo <= growth_ns / 1000.0 <= hi
    assert hi - lo < 2.0  # 10-20 us noise: the interval is narrow
    other = 25.0 if growth_ns == 0 else 0.0
    assert not lo <= other <= hi  # and it tells the two cases apart
