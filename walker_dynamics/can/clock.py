"""Mapping of CAN receive times (bus clock, s) onto a node clock (s).

The offset ``node - bus`` is taken at the first frame and then tracked: a smaller offset (a frame
that arrived with less host latency) is adopted at once, a larger one is approached slowly
(``drift_gain`` per frame) so clock drift is followed without adding the jitter of the host's
scheduling; a jump larger than ``jump_threshold`` (sim time starting, a log that loops, the system
clock being set) restarts the estimate.
"""
from __future__ import annotations


class ClockMapper:
    """stamp = bus_time + offset, offset ~= min over recent frames of (node_now - bus_time)."""

    def __init__(self, jump_threshold: float = 1.0, drift_gain: float = 1e-3) -> None:
        if jump_threshold <= 0 or not 0 < drift_gain <= 1:
            raise ValueError('jump_threshold must be > 0 and drift_gain in (0, 1]')
        self.jump_threshold = jump_threshold
        self.drift_gain = drift_gain
        self.offset: float | None = None
        self.resets = 0

    def to_node_time(self, bus_time: float, node_now: float) -> float:
        """Node-clock time of a frame received at ``bus_time``, observed at ``node_now``."""
        observed = node_now - bus_time
        offset = self.offset
        if offset is None or abs(observed - offset) > self.jump_threshold:
            if offset is not None:
                self.resets += 1
            offset = observed
        elif observed < offset:
            offset = observed
        else:
            offset += self.drift_gain * (observed - offset)
        self.offset = offset
        return bus_time + offset
