"""Loop statistics: exact values on synthetic samples, ring-buffer windows, warnings."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from roller_rig.rig.runtime.stats import LoopStats, check_warnings


def test_summary_is_none_before_the_first_cycle() -> None:
    assert LoopStats(10, 5, 1e-3).summary() is None


def test_exact_statistics_on_known_samples() -> None:
    s = LoopStats(stats_window=8, overrun_window=8, period_nominal_s=1e-3)
    periods = [1000_000, 1001_000, 999_000, 1000_000, 1002_000, 998_000, 1000_000, 1000_000]
    lateness = [0, 1000, 2000, 3000, 4000, 5000, 6000, 100_000]
    for k in range(8):
        s.record(periods[k], lateness[k], 10 + k, 20 + 2 * k, 5, 1 if k == 3 else 0)
    out = s.summary()
    assert out is not None
    assert out.samples == 8 and out.cycles == 8
    assert out.period_mean_s == pytest.approx(1e-3, abs=1e-15)
    # population std of the deviations (0, 1, -1, 0, 2, -2, 0, 0) us
    assert out.period_std_s == pytest.approx(np.sqrt(10 / 8) * 1e-6, rel=1e-12)
    assert out.period_min_s == pytest.approx(998e-6, abs=1e-15)
    assert out.period_max_s == pytest.approx(1002e-6, abs=1e-15)
    # numpy linear interpolation: p50 between 3 and 4 us; p99 at 6 + 0.93 * 94 us
    assert out.lateness_p50_s == pytest.approx(3.5e-6, abs=1e-15)
    assert out.lateness_p99_s == pytest.approx((6000 + 0.93 * 94_000) * 1e-9, rel=1e-12)
    assert out.lateness_max_s == pytest.approx(100e-6, abs=1e-15)
    assert out.read_mean_s == pytest.approx(13.5e-9, abs=1e-18)
    assert out.read_max_s == pytest.approx(17e-9, abs=1e-18)
    assert out.update_mean_s == pytest.approx(27e-9, abs=1e-18)
    assert out.update_max_s == pytest.approx(34e-9, abs=1e-18)
    assert out.write_mean_s == pytest.approx(5e-9, abs=1e-18)
    assert out.write_max_s == pytest.approx(5e-9, abs=1e-18)
    assert out.overruns_window == 1 and out.skipped_window == 1
    assert out.overruns_total == 1 and out.skipped_total == 1
    assert out.period_nominal_s == 1e-3


def test_the_window_holds_only_the_most_recent_cycles() -> None:
    s = LoopStats(stats_window=4, overrun_window=3, period_nominal_s=1e-3)
    for k in range(10):
        s.record(1000 + k, k, 0, 0, 0, 0)
    out = s.summary()
    assert out is not None
    assert out.samples == 4 and out.cycles == 10
    assert out.period_min_s == pytest.approx(1006e-9, abs=1e-18)
    assert out.period_max_s == pytest.approx(1009e-9, abs=1e-18)
    assert out.lateness_max_s == pytest.approx(9e-9, abs=1e-18)


def test_overrun_window_counts_are_running_sums_over_the_last_cycles() -> None:
    s = LoopStats(stats_window=100, overrun_window=3, period_nominal_s=1e-3)
    skipped = [2, 0, 1, 0, 0, 0, 3, 1, 1]
    window_overruns = []
    window_skipped = []
    for k, sk in enumerate(skipped):
        s.record(1, 0, 0, 0, 0, sk)
        window_overruns.append(s.window_overruns)
        window_skipped.append(s.window_skipped)
        recent = skipped[max(0, k - 2) : k + 1]
        assert s.window_overruns == sum(1 for v in recent if v > 0)
        assert s.window_skipped == sum(recent)
    assert window_overruns == [1, 1, 2, 1, 1, 0, 1, 2, 3]
    assert window_skipped == [2, 2, 3, 1, 1, 0, 3, 4, 5]
    assert s.overruns_total == 5 and s.skipped_total == 8


def test_reset_forgets_everything() -> None:
    s = LoopStats(4, 4, 1e-3)
    for _ in range(6):
        s.record(5, 5, 5, 5, 5, 1)
    s.reset()
    assert s.summary() is None
    assert s.window_overruns == 0 and s.overruns_total == 0
    s.record(7, 0, 0, 0, 0, 0)
    out = s.summary()
    assert out is not None and out.samples == 1 and out.period_max_s == pytest.approx(7e-9)


def test_summary_while_another_thread_records() -> None:
    s = LoopStats(stats_window=256, overrun_window=16, period_nominal_s=1e-3)
    stop = threading.Event()

    def writer() -> None:
        k = 0
        while not stop.is_set() and k < 200_000:
            s.record(1_000_000, 1000, 10, 20, 30, 0)
            k += 1

    th = threading.Thread(target=writer)
    th.start()
    try:
        for _ in range(50):
            out = s.summary()
            if out is None:
                continue
            # every slot a reader can see holds a fully written sample
            assert out.period_min_s == out.period_max_s == pytest.approx(1e-3)
            assert out.lateness_max_s == pytest.approx(1e-6)
            assert out.samples <= 256
    finally:
        stop.set()
        th.join()


def test_warnings_past_the_thresholds() -> None:
    s = LoopStats(100, 10, 1e-3)
    for k in range(100):
        s.record(1_000_000, 300_000 if k >= 97 else 1000, 0, 0, 0, 1 if k in (95, 96) else 0)
    out = s.summary()
    assert out is not None
    assert check_warnings(out, lateness_p99_s=1.0, max_overruns=5) == ()
    warnings = check_warnings(out, lateness_p99_s=100e-6, max_overruns=1)
    assert len(warnings) == 2
    assert warnings[0].startswith("loop lateness p99 300 us exceeds 100 us")
    assert warnings[1] == (
        "2 loop overrun(s) in the last 10 cycles (more than 1), 2 deadline(s) skipped"
    )
    assert check_warnings(out, lateness_p99_s=1.0, max_overruns=2) == ()


def test_as_dict_has_every_field() -> None:
    s = LoopStats(4, 4, 1e-3)
    s.record(1, 2, 3, 4, 5, 0)
    out = s.summary()
    assert out is not None
    d = out.as_dict()
    assert d["cycles"] == 1 and d["lateness_max_s"] == pytest.approx(2e-9)
    assert len(d) == len(out.__dataclass_fields__)


def test_bad_windows_are_refused() -> None:
    with pytest.raises(ValueError, match="stats_window"):
        LoopStats(0, 1, 1e-3)
    with pytest.raises(ValueError, match="overrun_window"):
        LoopStats(1, 0, 1e-3)
