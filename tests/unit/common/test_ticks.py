"""The tick gate every consumer of the world's streams uses."""

from __future__ import annotations

from services.common.ticks import TickGate, TickKind


def test_a_resent_tick_is_a_repeat_and_a_later_one_is_next() -> None:
    gate = TickGate()
    assert gate.admit("r1", 0) is TickKind.NEW_ROUTE
    assert gate.admit("r1", 0) is TickKind.REPEAT
    assert gate.admit("r1", 1) is TickKind.NEXT
    assert gate.admit("r1", 1) is TickKind.REPEAT
    assert gate.admit("r1", 5) is TickKind.NEXT  # dropped frames in between


def test_another_route_or_a_tick_that_went_back_begins_a_new_route() -> None:
    gate = TickGate()
    gate.admit("r1", 40)
    assert gate.admit("r2", 40) is TickKind.NEW_ROUTE
    assert gate.admit("r2", 0) is TickKind.NEW_ROUTE  # the same route repeated
    assert gate.admit("r2", 0) is TickKind.REPEAT
    assert gate.tick == 0 and gate.route_id == "r2"
