"""rig/daemon/health.py: every driver health state to its safety input, every safety
state to the controller state the heartbeat carries."""

from __future__ import annotations

import pytest

from roller_rig.drivers.can_rig import ConverterState, CtrlState
from roller_rig.rig.daemon.health import (
    HEARTBEAT_STATE,
    ForeignFrames,
    converter_fault,
    heartbeat_state,
)
from roller_rig.rig.daemon.safety import State

NONE_YET = -1
"""RigCanInterface.conv_state of a converter before its first MOTOR_xx frame."""

CONVERTER_FAULT = {
    ConverterState.DISABLED: False,
    ConverterState.READY: False,
    ConverterState.ENABLED: False,
    ConverterState.CMD_TIMEOUT: False,
    ConverterState.FAULT: True,
}
"""The safety input converter_fault of one converter in each state (docs/safety.md)."""


def test_the_table_names_every_converter_state() -> None:
    assert set(CONVERTER_FAULT) == set(ConverterState)


@pytest.mark.parametrize("state", list(ConverterState))
@pytest.mark.parametrize("wheel", range(4))
def test_each_converter_state_on_each_wheel(state: ConverterState, wheel: int) -> None:
    others = [int(ConverterState.ENABLED)] * 4
    others[wheel] = int(state)
    assert converter_fault(others) is CONVERTER_FAULT[state]


def test_no_frame_yet_is_no_converter_fault() -> None:
    assert converter_fault([NONE_YET] * 4) is False
    assert converter_fault([NONE_YET, NONE_YET, int(ConverterState.FAULT), NONE_YET]) is True


@pytest.mark.parametrize("state", list(State))
def test_every_safety_state_has_its_heartbeat_state(state: State) -> None:
    sent = heartbeat_state(state)
    assert type(sent) is CtrlState
    # The heartbeat carries the safety state: same name, same value (docs/safety.md).
    assert (sent.name, int(sent)) == (state.name, int(state))


def test_the_heartbeat_table_is_one_to_one() -> None:
    assert set(HEARTBEAT_STATE) == set(State)
    assert set(HEARTBEAT_STATE.values()) == set(CtrlState)



def test_foreign_frames_count_within_the_window() -> None:
    f = ForeignFrames(3)
    assert [f.update(t) for t in (0, 0, 2, 2, 2, 2, 5)] == [0, 0, 2, 2, 2, 0, 3]
    # the driver restarted its count at activation: a fresh start, not a negative count
    assert f.update(1) == 3
    assert f.update(1) == 3 and f.update(1) == 0
