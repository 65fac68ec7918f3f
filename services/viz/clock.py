"""One timeline for a recording of many routes, from sim time.

Each route's clock starts at 0 s, but a recording (and Foxglove's playback)
needs one increasing time axis. :class:`Timeline` lays the routes end to
end: within a route the log time is ``origin + sim_time``, so a lockstep
run replays at the speed it was simulated, and the next route starts
``gap_s`` after the last time seen.
"""

from __future__ import annotations

__all__ = ["Timeline"]

NS_PER_S = 1_000_000_000


class Timeline:
    """Maps (sim time, route) to a log time in nanoseconds.

    A new segment starts when a message names another route, or when its
    sim time lies more than ``rewind_s`` before the newest time seen (the
    same route driven again, or a message from the next route that carries
    no route id). Messages slightly out of order within a route (a plan
    that arrives after the next tick's truth) keep their own sim time.
    """

    def __init__(
        self, origin_ns: int = 0, *, gap_s: float = 1.0, rewind_s: float = 1.0
    ) -> None:
        if gap_s < 0 or rewind_s <= 0:
            raise ValueError("gap_s must be >= 0 and rewind_s > 0")
        self.origin_ns = int(origin_ns)
        self._gap_ns = round(gap_s * NS_PER_S)
        self._rewind_ns = round(rewind_s * NS_PER_S)
        self._base_ns = self.origin_ns
        self._newest_ns: int | None = None
        self.route: str | None = None
        """Route of the current segment; None until a message names one."""
        self.segments = 0
        """Segments started so far (routes seen, counting repeats)."""

    def log_time_ns(self, sim_time_s: float, route_id: str | None = None) -> int:
        """The log time of a message stamped ``sim_time_s`` (of ``route_id``)."""
        sim_ns = round(max(sim_time_s, 0.0) * NS_PER_S)
        if self._newest_ns is None:
            self.segments = 1
        else:
            other_route = bool(route_id) and self.route not in (None, route_id)
            rewound = self._base_ns + sim_ns < self._newest_ns - self._rewind_ns
            if other_route or rewound:
                self._base_ns = self._newest_ns + self._gap_ns
                self.route = None
                self.segments += 1
        if route_id and self.route is None:
            self.route = route_id
        ns = self._base_ns + sim_ns
        if self._newest_ns is None or ns > self._newest_ns:
            self._newest_ns = ns
        return ns
