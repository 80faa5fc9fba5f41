"""The hardware-interface contract, after ros2_control's hardware components.

A driver owns all I/O; the controller never touches the bus. The lifecycle is

    UNCONFIGURED --configure()--> INACTIVE --activate(t)--> ACTIVE
    ACTIVE --deactivate(t)--> INACTIVE --cleanup()--> UNCONFIGURED

``configure`` opens resources (the bus), ``activate`` starts exchanging data at loop time
``t``, ``deactivate`` stops (a driver sends its safe command there), ``cleanup`` closes.
These run at set-up and tear-down and raise :class:`rig.errors.InitializationError` on
failure. In ACTIVE the loop calls ``read(t, dt)`` then ``write(t, dt, command)`` once per
cycle; they never raise, never log, and return :class:`ReturnType` instead.

``t`` is the loop's monotonic time [s], ``dt`` the measured period of this cycle [s]; a
driver never reads a clock of its own for its logic.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from enum import Enum, IntEnum
from typing import Generic, TypeVar

from roller_rig.rig.errors import OperationError

CommandT = TypeVar("CommandT")


class ReturnType(IntEnum):
    """Result of ``read``/``write``: OK, or ERROR (details in the driver's health)."""

    OK = 0
    ERROR = 1


class LifecycleState(Enum):
    """Where a hardware interface is in its lifecycle."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"


class HardwareInterface(ABC, Generic[CommandT]):
    """Base class of the drivers: the lifecycle is enforced here, I/O in subclasses."""

    def __init__(self) -> None:
        self._lifecycle = LifecycleState.UNCONFIGURED

    @property
    def lifecycle(self) -> LifecycleState:
        """The current lifecycle state."""
        return self._lifecycle

    def _require(self, state: LifecycleState, action: str) -> None:
        if self._lifecycle is not state:
            raise OperationError(
                f"{type(self).__name__}: cannot {action} in state {self._lifecycle.value} "
                f"(needs {state.value})"
            )

    def configure(self) -> None:
        """Open resources (UNCONFIGURED -> INACTIVE)."""
        self._require(LifecycleState.UNCONFIGURED, "configure")
        self.on_configure()
        self._lifecycle = LifecycleState.INACTIVE

    def activate(self, t: float) -> None:
        """Start exchanging data at loop time ``t`` [s] (INACTIVE -> ACTIVE)."""
        self._require(LifecycleState.INACTIVE, "activate")
        self.on_activate(t)
        self._lifecycle = LifecycleState.ACTIVE

    def deactivate(self, t: float) -> None:
        """Stop at loop time ``t`` [s] (ACTIVE -> INACTIVE)."""
        self._require(LifecycleState.ACTIVE, "deactivate")
        try:
            self.on_deactivate(t)
        finally:
            self._lifecycle = LifecycleState.INACTIVE

    def cleanup(self) -> None:
        """Close resources (INACTIVE -> UNCONFIGURED); deactivates first if ACTIVE."""
        if self._lifecycle is LifecycleState.UNCONFIGURED:
            return
        if self._lifecycle is LifecycleState.ACTIVE:
            self.deactivate(0.0)
        try:
            self.on_cleanup()
        finally:
            self._lifecycle = LifecycleState.UNCONFIGURED

    def __enter__(self) -> HardwareInterface[CommandT]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cleanup()

    @abstractmethod
    def on_configure(self) -> None:
        """Open the resources; raise InitializationError on failure."""

    @abstractmethod
    def on_activate(self, t: float) -> None:
        """Reset per-run state at loop time ``t`` [s]."""

    @abstractmethod
    def on_deactivate(self, t: float) -> None:
        """Bring the hardware to its safe state."""

    @abstractmethod
    def on_cleanup(self) -> None:
        """Close the resources (must not raise for an already closed resource)."""

    @abstractmethod
    def read(self, t: float, dt: float) -> ReturnType:
        """Take in everything that arrived since the last cycle. Never raises."""

    @abstractmethod
    def write(self, t: float, dt: float, command: CommandT) -> ReturnType:
        """Send ``command``. Never raises."""
