"""One timeline for a recording of many routes, from sim time.

Each route's clock starts at 0 s, but a recording (and Foxglove's playback)
needs one increasing time axis. :class:`Timeline` lays the routes end to
end: within a route the log time is ``base + sim_time``, so a lockstep run
replays at the speed it was simulated, and the next route starts
``gap_s`` after the last time seen.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Timeline"]

NS_PER_S = 1_000_000_000


@dataclass
class _Segment:
    route: str | None
    base_ns: int


class Timeline:
    """Maps (sim time, route, stream) to a log time in nanoseconds.

    A *stream* is one publisher's sequence of messages that name their
    route (truth, sensors, events): it arrives in order, but streams lag
    each other (a sensor frame may arrive many ticks after the truth of the
    same tick). So each stream keeps its own place: it moves to the next
    segment when its sim time goes back by more than ``rewind_s`` (the
    route was driven again) or when a message names another route than its
    segment's; the first stream to get there opens the segment, ``gap_s``
    after the newest time seen, and the others follow into it.

    Messages that name no route (plans, arbiter states, decisions answer
    the sensors of the route being driven) go to the newest segment.
    """

    def __init__(
        self, origin_ns: int = 0, *, gap_s: float = 1.0, rewind_s: float = 0.5
    ) -> None:
        if gap_s < 0 or rewind_s <= 0:
            raise ValueError("gap_s must be >= 0 and rewind_s > 0")
        self.origin_ns = int(origin_ns)
        self._gap_ns = round(gap_s * NS_PER_S)
        self._rewind_ns = round(rewind_s * NS_PER_S)
        self._segments: list[_Segment] = []
        self._streams: dict[str, tuple[int, int]] = {}
        """stream -> (segment index, last sim time ns)"""
        self._newest_ns = self.origin_ns

    @property
    def segments(self) -> int:
        """Segments opened so far (routes seen, counting repeats)."""
        return len(self._segments)

    def segment_of(self, stream: str) -> int:
        """Index of the segment ``stream`` is in (-1 before its first message)."""
        return self._streams.get(stream, (-1, 0))[0]

    def route_of(self, stream: str) -> str | None:
        """Route of the segment ``stream`` is in, if known."""
        index = self.segment_of(stream)
        return self._segments[index].route if index >= 0 else None

    def _open(self) -> int:
        base = self.origin_ns if not self._segments else self._newest_ns + self._gap_ns
        self._segments.append(_Segment(None, base))
        return len(self._segments) - 1

    def _next(self, index: int, route_id: str | None) -> int:
        """The segment after ``index`` that can hold ``route_id`` (opened if none)."""
        for later in range(index + 1, len(self._segments)):
            route = self._segments[later].route
            if not route_id or route in (None, route_id):
                return later
        return self._open()

    def log_time_ns(
        self, sim_time_s: float, route_id: str | None = None, stream: str | None = None
    ) -> int:
        """The log time of a message stamped ``sim_time_s``, of ``route_id``
        on ``stream`` (both None for a message that names no route)."""
        sim_ns = round(max(sim_time_s, 0.0) * NS_PER_S)
        if stream is None:
            index = self.segments - 1 if self._segments else self._open()
            ns = self._segments[index].base_ns + sim_ns
            self._newest_ns = max(self._newest_ns, ns)
            return ns
        place = self._streams.get(stream)
        if place is None:
            index = self.segments - 1 if self._segments else self._open()
            if route_id and self._segments[index].route not in (None, route_id):
                index = self._open()
        else:
            index, last_ns = place
            route = self._segments[index].route
            if sim_ns < last_ns - self._rewind_ns or (
                route_id and route not in (None, route_id)
            ):
                index = self._next(index, route_id)
        segment = self._segments[index]
        if route_id and segment.route is None:
            segment.route = route_id
        self._streams[stream] = (index, sim_ns)
        ns = segment.base_ns + sim_ns
        self._newest_ns = max(self._newest_ns, ns)
        return ns
