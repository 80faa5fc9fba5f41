"""Per-sender rate limits of the operator interface (docs/operator.md, "Limits").

:class:`RateLimiter` keeps one token bucket per sender identity: each bucket holds up
to ``burst`` tokens and refills at ``rate_per_s`` tokens per second; a command takes one
token or is refused. At most ``max_senders`` buckets are kept: when a new sender would
exceed that, the buckets already full again (senders idle long enough to have lost no
information) are dropped, and if none is, new senders share one overflow bucket, so a
peer that invents identities gains nothing over one that does not.

Thread safety: :meth:`allow` takes a lock of its own, held for a few dictionary
operations; the stop path (estop, quickstop) never calls it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

OVERFLOW_SENDER = "<overflow>"
"""The shared bucket of senders beyond ``max_senders``."""


class RateLimiter:
    """Token buckets per sender.

    rate_per_s: tokens added per second [1/s]; burst: bucket size [tokens];
    max_senders: buckets kept; clock: monotonic time [s] (tests pass their own).
    """

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        max_senders: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_per_s > 0 or burst < 1 or max_senders < 1:
            raise ValueError(
                f"rate_per_s > 0, burst >= 1, max_senders >= 1 expected, got "
                f"{rate_per_s}, {burst}, {max_senders}"
            )
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_senders = max_senders
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # sender -> (tokens, time)
        self._lock = threading.Lock()

    def allow(self, sender: str) -> bool:
        """Take one token from ``sender``'s bucket; False (refuse) if it is empty."""
        now = self._clock()
        with self._lock:
            buckets = self._buckets
            if sender not in buckets and len(buckets) >= self.max_senders:
                self._prune(now)
                if len(buckets) >= self.max_senders:
                    sender = OVERFLOW_SENDER
            tokens, t = buckets.get(sender, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - t) * self.rate_per_s)
            if tokens < 1.0:
                buckets[sender] = (tokens, now)
                return False
            buckets[sender] = (tokens - 1.0, now)
            return True

    def _prune(self, now: float) -> None:
        full = [
            s
            for s, (tokens, t) in self._buckets.items()
            if s != OVERFLOW_SENDER and tokens + (now - t) * self.rate_per_s >= self.burst
        ]
        for s in full:
            del self._buckets[s]

    @property
    def senders(self) -> int:
        """Buckets held now."""
        return len(self._buckets)
