"""Token buckets per sender (rig/daemon/ratelimit.py)."""

from __future__ import annotations

import pytest

from roller_rig.rig.daemon.ratelimit import RateLimiter


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_burst_then_rate_per_sender() -> None:
    clock = Clock()
    rl = RateLimiter(10.0, 5, 16, clock)
    assert [rl.allow("a") for _ in range(6)] == [True] * 5 + [False]
    assert rl.allow("b")  # another sender has its own bucket
    clock.t += 0.11  # one token back (0.1 s at 10/s, and a little)
    assert rl.allow("a") and not rl.allow("a")
    clock.t += 10.0  # refills to the burst, never beyond
    assert [rl.allow("a") for _ in range(6)] == [True] * 5 + [False]


def test_invented_senders_share_the_overflow_bucket() -> None:
    clock = Clock()
    rl = RateLimiter(1.0, 2, 3, clock)
    for s in ("a", "b", "c"):
        assert rl.allow(s) and rl.allow(s)  # each bucket now empty, none prunable
    assert rl.allow("d") and rl.allow("e")  # beyond max_senders: one shared bucket
    assert not rl.allow("f")
    assert rl.senders == 4  # a, b, c and the overflow bucket
    clock.t += 100.0  # all full again: idle buckets are dropped for new senders
    assert rl.allow("g") and rl.senders <= 3


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="rate_per_s > 0"):
        RateLimiter(0.0, 1, 1)
