"""Which tick of the world a frame is: the next one, a resend, or a new route.

In lockstep the world sends a tick's frames again while the agent has not
answered, and a route begins again at tick 0 (a new route, or the same one
repeated). Every consumer of the world's streams tells these apart the same
way, so that none answers, plans or logs one tick twice.
"""

from __future__ import annotations

import enum

__all__ = ["TickGate", "TickKind"]


class TickKind(enum.Enum):
    """How a frame relates to the ones a :class:`TickGate` has admitted."""

    NEW_ROUTE = "new_route"
    """Another route, or the same one begun again (its tick went back)."""
    NEXT = "next"
    """A later tick of the route in progress."""
    REPEAT = "repeat"
    """A tick already admitted: a resend."""


class TickGate:
    """Remembers the route and the newest tick admitted."""

    def __init__(self) -> None:
        self.route_id: str | None = None
        self.tick = -1

    def admit(self, route_id: str, tick: int) -> TickKind:
        """Classify a frame and, unless it is a repeat, take it as the newest."""
        if route_id != self.route_id or tick < self.tick:
            kind = TickKind.NEW_ROUTE
        elif tick == self.tick:
            return TickKind.REPEAT
        else:
            kind = TickKind.NEXT
        self.route_id, self.tick = route_id, tick
        return kind
