"""Between the rig driver's terms and the safety machine's (docs/safety.md).

The driver (:mod:`drivers.can_rig`) reports what the bus carries in the protocol's own
enums and knows nothing of the safety machine; the daemon translates here, once a
cycle, in both directions:

* :func:`converter_fault`: the converters' :class:`drivers.can_rig.ConverterState`
  values to the safety input ``SafetyInputs.converter_fault``;
* :func:`heartbeat_state`: the safety machine's :class:`rig.daemon.safety.State` to the
  :class:`drivers.can_rig.CtrlState` the controller heartbeat carries;
* :class:`ForeignFrames`: the driver's running count of another controller's frames
  (``RigCanInterface.foreign_frames``) to the safety input
  ``SafetyInputs.foreign_controller_frames``, the count within a window of cycles (so
  the fault persists, and a reset is refused, while the other controller sends).

All are plain lookups or O(1) updates, cheap enough for the hot path.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import MappingProxyType

from roller_rig.drivers.can_rig import ConverterState, CtrlState
from roller_rig.rig.daemon.safety import RecentCount, State

_CONVERTER_FAULT = int(ConverterState.FAULT)

HEARTBEAT_STATE = MappingProxyType(
    {
        State.DISABLED: CtrlState.DISABLED,
        State.READY: CtrlState.READY,
        State.RUNNING: CtrlState.RUNNING,
        State.QUICKSTOP: CtrlState.QUICKSTOP,
        State.FAULT: CtrlState.FAULT,
        State.ESTOP: CtrlState.ESTOP,
    }
)
"""Safety state -> the controller state sent in CTRL_HEARTBEAT.ctrl_state."""


def converter_fault(conv_state: Sequence[int]) -> bool:
    """True when any converter reports FAULT: the safety input ``converter_fault``.

    conv_state: the newest converter state per wheel (``RigCanInterface.conv_state``,
    :class:`drivers.can_rig.ConverterState` values, -1 before the first frame). Only
    FAULT counts (docs/safety.md): DISABLED, READY, ENABLED and CMD_TIMEOUT do not, nor
    does -1 (a converter that never reported trips the converter heartbeat watchdog).
    """
    return _CONVERTER_FAULT in conv_state


def heartbeat_state(state: State) -> CtrlState:
    """The heartbeat's controller state for the safety machine's ``state``."""
    return HEARTBEAT_STATE[state]


class ForeignFrames:
    """Another controller's frames in the last ``window`` cycles, from the driver's
    running total (``RigCanInterface.foreign_frames``, reset at activation)."""

    __slots__ = ("_recent",)

    def __init__(self, window: int) -> None:
        self._recent = RecentCount(window)

    def update(self, total: int) -> int:
        """Take this cycle's running total; return the frames within the window."""
        return self._recent.update(total)
