"""The lamps of every group at once (the world's tick) answer exactly as
each group does alone (the junction rules)."""

from __future__ import annotations

import numpy as np

from schemas.sim import SignalState
from services.driving.road import signal_phases, signal_timing
from services.sim.world.towns import load_town


def test_all_groups_at_once_match_each_group_alone_through_whole_cycles() -> None:
    groups = load_town("town03", 0).signal_groups
    timing = signal_timing(groups)
    longest = max(g.cycle_s for g in groups)
    seen: set[int] = set()
    for t in np.arange(0.0, 2.0 * longest, 0.05):
        states, left = signal_phases(float(t), timing)
        assert states.dtype == np.uint8
        for k, group in enumerate(groups):
            assert SignalState(int(states[k])) is group.state_at(float(t))
            assert left[k] == group.time_to_change_s(float(t))
        seen.update(int(s) for s in states)
    assert seen == {
        int(s) for s in (SignalState.GREEN, SignalState.YELLOW, SignalState.RED)
    }


def test_no_groups_no_lamps() -> None:
    states, left = signal_phases(3.0, signal_timing([]))
    assert states.shape == (0,) and left.shape == (0,)
