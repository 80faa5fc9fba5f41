"""The stop slots (rig/daemon/cycle.py StopSlot): an estop or quickstop reaches the loop
in its next cycle, before every queued command, and withdraws what was queued before it."""

from __future__ import annotations

import pytest
import test_daemon
from test_daemon import Rig, _ready

from roller_rig.rig.daemon.safety import Request, State

rig = test_daemon.rig
"""The fixture of tests/test_daemon.py: a daemon cycle on python-can's virtual bus."""


def _running(r: Rig) -> None:
    _ready(r)
    assert r.request(Request.ENABLE).state is State.RUNNING


def test_estop_wins_over_the_queue_and_withdraws_it(rig: Rig) -> None:
    _running(rig)
    d = rig.daemon
    queued = [d.submit(Request.DISABLE) for _ in range(100)]
    slot, before = d.request_stop(Request.ESTOP)
    rig.step()  # the very next cycle
    assert slot.taken == before + 1
    assert slot.state is State.ESTOP and slot.result is not None and slot.result.accepted
    assert rig.out.state is State.ESTOP and rig.out.torque_limit_Nm == 0.0
    assert all(c.result is None for c in queued)  # not taken in the estop's cycle
    late = d.submit(Request.RESET)  # sent after the estop was decided: carried out
    rig.step()
    assert all(c.result is not None and not c.result.accepted for c in queued)
    assert {c.result.reason for c in queued if c.result} == {
        "withdrawn: a stop was decided after it was sent"}
    assert late.result is not None and late.result.accepted
    assert rig.out.state is State.DISABLED


def test_requests_are_never_lost_and_estop_comes_first(rig: Rig) -> None:
    _running(rig)
    d = rig.daemon
    qs, q_before = d.request_stop(Request.QUICKSTOP)
    es, e_before = d.request_stop(Request.ESTOP)
    _, e_again = d.request_stop(Request.ESTOP)  # two asks before one cycle: one decision
    rig.step()
    assert es.taken == e_before + 1 and e_again == e_before
    assert es.state is State.ESTOP and qs.taken == q_before  # estop first
    rig.step()
    assert qs.taken == q_before + 1  # then the quickstop, refused in ESTOP
    assert qs.result is not None and not qs.result.accepted
    assert qs.result.reason == "not running (state ESTOP); torque is already zero"
    with pytest.raises(ValueError, match="enable is not a stop request"):
        d.request_stop(Request.ENABLE)
