"""Shared setup of the SocketCAN tests (marker ``vcan``): see docs/vcan.md.

- Every test in this folder gets the ``vcan`` marker, whether or not its module says so.
- Every ``vcan`` test (here or elsewhere in the collected suite) is skipped, with a reason
  saying why, when vcan0 does not exist or python-can's socketcan interface cannot open it:
  never passed silently.
- ``vcan_rate_scale``: RIG_VCAN_RATE_SCALE (1.0 natively; tests/vm/run-vcan sets 0.15, Python
  being ~15x slower in its VM). A test runs a nominal 1 kHz loop at ``1000 * scale`` Hz and
  divides its nominal time bounds by the scale (``vcan_seconds``).
- ``vcan_bus``: opens python-can socketcan buses on vcan0 and shuts them down afterwards.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

VCAN_CHANNEL = "vcan0"
NOMINAL_LOOP_HZ = 1000.0
SKIP_REASON = (
    "no SocketCAN interface vcan0 on this machine: run tests/vm/run-vcan, or natively: "
    "modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"
)
_HERE = Path(__file__).resolve().parent
_IFF_UP = 0x1


@functools.cache
def vcan_unavailable() -> str | None:
    """None when vcan0 is up and python-can's socketcan interface opens it; else why not."""
    sysfs = Path("/sys/class/net") / VCAN_CHANNEL
    if not sysfs.exists():
        return SKIP_REASON
    try:
        import can

        bus = can.Bus(interface="socketcan", channel=VCAN_CHANNEL)
    except Exception as exc:
        return f"{SKIP_REASON} (vcan0 exists but cannot be opened: {type(exc).__name__}: {exc})"
    bus.shutdown()
    try:
        flags = int((sysfs / "flags").read_text(), 16)
    except (OSError, ValueError):
        flags = _IFF_UP
    if not flags & _IFF_UP:
        return f"{SKIP_REASON} (vcan0 exists but is down: ip link set up vcan0)"
    return None


def rate_scale() -> float:
    raw = os.environ.get("RIG_VCAN_RATE_SCALE", "1.0")
    try:
        value = float(raw)
    except ValueError:
        value = 0.0
    if not 0.0 < value <= 10.0:
        raise pytest.UsageError(f"RIG_VCAN_RATE_SCALE must be a number in (0, 10], got {raw!r}")
    return value


def _in_this_folder(item: pytest.Item) -> bool:
    return _HERE in Path(str(item.path)).resolve().parents


@pytest.hookimpl(tryfirst=True)  # before -m vcan selects by marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _in_this_folder(item) and item.get_closest_marker("vcan") is None:
            item.add_marker(pytest.mark.vcan)
    vcan_items = [item for item in items if item.get_closest_marker("vcan") is not None]
    if vcan_items and (reason := vcan_unavailable()) is not None:
        for item in vcan_items:
            item.add_marker(pytest.mark.skip(reason=reason))


_SELECTED = pytest.StashKey[int]()


def pytest_collection_finish(session: pytest.Session) -> None:
    selected = sum(1 for item in session.items if item.get_closest_marker("vcan") is not None)
    session.config.stash[_SELECTED] = selected


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    selected = config.stash.get(_SELECTED, 0)
    if not selected:
        return
    reason = vcan_unavailable()
    if reason is not None:
        terminalreporter.write_line(f"vcan: {selected} test(s) skipped: {reason}")
        return
    scale = rate_scale()
    where = "in the tests/vm/run-vcan VM" if os.environ.get("RIG_VM") else "natively"
    terminalreporter.write_line(
        f"vcan: {selected} test(s) on {VCAN_CHANNEL} {where}; RIG_VCAN_RATE_SCALE={scale:g}: "
        f"loop {NOMINAL_LOOP_HZ * scale:g} Hz (nominal {NOMINAL_LOOP_HZ:g}), "
        f"time bounds x{1 / scale:.3g}"
    )


@pytest.fixture(scope="session")
def vcan_rate_scale() -> float:
    """RIG_VCAN_RATE_SCALE: 1.0 natively, e.g. 0.15 in the VM (loop at 150 Hz, bounds / 0.15)."""
    return rate_scale()


@pytest.fixture(scope="session")
def vcan_seconds(vcan_rate_scale: float) -> Callable[[float], float]:
    """A nominal (native, 1 kHz) time bound scaled for this run: ``nominal / scale``."""
    return lambda nominal: nominal / vcan_rate_scale


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    return VCAN_CHANNEL


@pytest.fixture
def vcan_bus() -> Iterator[Callable[..., Any]]:
    """Factory: ``vcan_bus(**kwargs)`` opens ``can.Bus(interface="socketcan",
    channel="vcan0", **kwargs)``; every bus it opened is shut down after the test."""
    import can

    opened: list[can.BusABC] = []

    def open_bus(**kwargs: Any) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=VCAN_CHANNEL, **kwargs)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()
