"""Real-time set-up: refusals give a clear message, nothing raises, config validates.

Options that would change the test process for good (SCHED_FIFO, mlockall) are
exercised through a refusing stand-in for the system call, so the suite never runs
under a real-time policy; affinity and timer slack are set for real and restored.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import gc
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from roller_rig.rig.config import CONFIG_DIR, load_toml
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.runtime import rt
from roller_rig.rig.runtime.rt import (
    LoopConfig,
    apply_realtime,
    gc_paused,
    load_loop_config,
    lock_memory,
    set_affinity,
    set_sched_fifo,
    set_timer_slack,
    switch_interval,
    timer_slack_ns,
)


@pytest.fixture
def restore_affinity() -> Iterator[set[int]]:
    before = os.sched_getaffinity(0)
    yield before
    os.sched_setaffinity(0, before)


def test_affinity_to_a_cpu_that_does_not_exist_is_refused_clearly(
    restore_affinity: set[int],
) -> None:
    res = set_affinity((1023,))
    assert not res.ok
    assert res.option == "cpu_affinity"
    assert res.message.startswith("affinity to CPUs [1023] refused: Invalid argument (EINVAL)")
    assert "CPU(s) [1023] do not exist or are not allowed for this process" in res.message
    assert f"allowed: {sorted(restore_affinity)}" in res.message
    assert str(res).startswith("cpu_affinity: refused: ")
    assert os.sched_getaffinity(0) == restore_affinity


def test_affinity_through_apply_realtime_is_reported_not_raised(
    restore_affinity: set[int],
) -> None:
    results = apply_realtime(LoopConfig(cpu_affinity=(4000,)))
    assert len(results) == 1 and not results[0].ok


def test_affinity_to_allowed_cpus_is_accepted(restore_affinity: set[int]) -> None:
    cpus = tuple(sorted(restore_affinity))
    res = set_affinity(cpus[:1])
    assert res.ok, res.message
    assert os.sched_getaffinity(0) == set(cpus[:1])
    assert res.message == f"loop thread pinned to CPUs [{cpus[0]}]"


def test_sched_fifo_refusal_says_what_to_grant(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(pid: int, policy: int, param: object) -> None:
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    res = set_sched_fifo(80)
    assert not res.ok and res.option == "sched_fifo_priority"
    assert res.message.startswith("SCHED_FIFO priority 80 refused: Operation not permitted (EPERM)")
    assert "CAP_SYS_NICE" in res.message
    assert "RLIMIT_RTPRIO >= 80" in res.message
    assert "LimitRTPRIO=80" in res.message


def test_sched_fifo_priority_out_of_the_policy_range() -> None:
    res = set_sched_fifo(100)
    assert not res.ok
    assert res.message == "priority 100 is outside SCHED_FIFO's 1..99"


def test_sched_fifo_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(os, "sched_setscheduler")
    res = set_sched_fifo(10)
    assert not res.ok
    assert res.message == "SCHED_FIFO is not available on this operating system"


def test_sched_fifo_accepted(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int, int]] = []

    def accept(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append((pid, policy, param.sched_priority))

    monkeypatch.setattr(os, "sched_setscheduler", accept)
    res = set_sched_fifo(80)
    assert res.ok and res.message == "loop thread runs SCHED_FIFO priority 80"
    assert calls == [(0, os.SCHED_FIFO, 80)]


class FakeLibc:
    """A libc whose mlockall and prctl fail with a given errno."""

    def __init__(self, code: int) -> None:
        self.code = code
        self.calls: list[tuple[int, ...]] = []

    def mlockall(self, flags: int) -> int:
        self.calls.append((flags,))
        ctypes.set_errno(self.code)
        return -1

    def munlockall(self) -> int:
        return 0

    def prctl(self, option: int, arg2: int, arg3: int, arg4: int, arg5: int) -> int:
        self.calls.append((option, arg2))
        ctypes.set_errno(self.code)
        return -1


def test_mlockall_refusal_says_what_to_grant() -> None:
    libc = FakeLibc(errno.ENOMEM)
    res = lock_memory(libc)
    assert libc.calls == [(rt.MCL_CURRENT | rt.MCL_FUTURE,)]
    assert not res.ok and res.option == "mlockall"
    assert res.message.startswith("mlockall refused: Cannot allocate memory (ENOMEM)")
    assert "CAP_IPC_LOCK" in res.message
    assert "RLIMIT_MEMLOCK" in res.message
    assert "LimitMEMLOCK=infinity" in res.message


def test_mlockall_through_apply_realtime_uses_the_libc_loader(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(rt, "_libc_loader", lambda: FakeLibc(errno.EPERM))
    results = apply_realtime(LoopConfig(mlockall=True))
    assert [(r.option, r.ok) for r in results] == [("mlockall", False)]
    assert "Operation not permitted (EPERM)" in results[0].message


def test_without_libc_the_options_are_refused_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rt, "_libc_loader", lambda: None)
    results = apply_realtime(LoopConfig(mlockall=True, timer_slack_s=1e-6))
    assert [(r.option, r.ok) for r in results] == [("mlockall", False), ("timer_slack_s", False)]
    assert "libc could not be loaded" in results[0].message


def test_timer_slack_refused() -> None:
    res = set_timer_slack(1e-6, FakeLibc(errno.EINVAL))
    assert not res.ok
    assert res.message == "timer slack 1000 ns refused: Invalid argument (EINVAL)"


def test_timer_slack_set_for_real_and_restored() -> None:
    before = timer_slack_ns()
    assert before is not None and before > 0
    try:
        res = set_timer_slack(2e-6)
        assert res.ok, res.message
        assert timer_slack_ns() == 2000
    finally:
        set_timer_slack(before * 1e-9)
    assert timer_slack_ns() == before


def test_nothing_asked_nothing_done() -> None:
    assert apply_realtime(LoopConfig(timer_slack_s=0.0)) == []


def test_gc_paused_restores_the_previous_collector_state() -> None:
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()
    with gc_paused(enabled=False):
        assert gc.isenabled()


def test_switch_interval_is_set_inside_and_restored_after() -> None:
    before = sys.getswitchinterval()
    with switch_interval(1e-4) as res:
        assert sys.getswitchinterval() == pytest.approx(1e-4)
        assert res is not None and res.ok
        assert res.message == f"GIL switch interval 100 us (was {before * 1e6:.0f} us)"
    assert sys.getswitchinterval() == before
    with switch_interval(0.0) as res:
        assert res is None
        assert sys.getswitchinterval() == before


# -- LoopConfig ------------------------------------------------------------------


def test_shipped_loop_config_loads() -> None:
    cfg = load_loop_config()
    assert cfg.rate_hz == 1000.0
    assert cfg.period_ns == 1_000_000
    assert cfg.spin_ns == 150_000
    doc = load_toml(CONFIG_DIR / "loop.toml")
    assert set(doc["loop"]) == {f.name for f in dataclasses.fields(LoopConfig)}


def test_every_shipped_loop_value_carries_a_comment() -> None:
    lines = (CONFIG_DIR / "loop.toml").read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert i > 0 and lines[i - 1].lstrip().startswith("#"), line


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("rate_hz = 0.0", "'rate_hz' = 0.0 Hz is out of range"),
        ("spin_s = 0.002", "spin_s = 0.002 s must be shorter than the period 0.001 s"),
        ("cpu_affinity = [1, -1]", "cpu_affinity entries must be CPU numbers >= 0"),
        ("cpu_affinity = [1, 1]", "cpu_affinity lists a CPU twice"),
        ("cpu_affinity = 1", "'cpu_affinity' must be an array"),
        ("sched_fifo_priority = 100", "'sched_fifo_priority' = 100 is out of range"),
        ("mlockall = 1", "'mlockall' must be true or false"),
        ("ratehz = 1000.0", "unknown key(s) 'ratehz'"),
    ],
)
def test_bad_loop_config_is_refused(tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "loop.toml"
    p.write_text(f"[loop]\n{text}\n")
    with pytest.raises(ConfigError) as info:
        load_loop_config(p)
    assert message in str(info.value)
    assert str(p) in str(info.value)


def test_transport_threads_are_raised_beneath_an_rt_loop() -> None:
    """ThreadRaiser finds this process's zenoh link threads by name (rx-N, tx-N) and puts
    each, once, under SCHED_FIFO 20 below the loop; other threads are left alone; it does
    nothing for a loop that is not RT."""
    import ctypes
    import threading

    from roller_rig.rig.runtime.rt import LoopConfig, ThreadRaiser

    libc = ctypes.CDLL(None, use_errno=True)
    named = threading.Event()
    done = threading.Event()
    tids: list[int] = []

    def link_thread() -> None:
        libc.prctl(15, b"rx-7", 0, 0, 0)  # PR_SET_NAME, as zenoh names its threads
        tids.append(threading.get_native_id())
        named.set()
        done.wait(5.0)

    t = threading.Thread(target=link_thread)
    t.start()
    try:
        assert named.wait(5.0)
        assert ThreadRaiser(LoopConfig()).poll() == []
        raiser = ThreadRaiser(LoopConfig(sched_fifo_priority=80))
        # other tests' zenoh sessions may have left real link threads in this process
        got = [r for r in raiser.poll() if "rx-7" in r.message]
        assert [r.option for r in got] == ["transport_threads"]
        if got[0].ok:
            assert os.sched_getscheduler(tids[0]) == os.SCHED_FIFO
            assert os.sched_getparam(tids[0]).sched_priority == 60
        else:
            assert "not raised" in got[0].message
        assert not [r for r in raiser.poll() if "rx-7" in r.message]  # once per thread
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread is not a link
    finally:
        done.set()
        t.join()
