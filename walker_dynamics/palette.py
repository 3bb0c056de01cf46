"""The colours of the walker's contact modes: one palette for the RViz markers (interface.lookahead_messages)
and the offline plots (tools.offline.plots). RGB in [0, 1] (matplotlib's tab10, to two digits)."""
from __future__ import annotations

from walker_dynamics.model.contacts import CASTER_SLIDING_BIT, LATERAL_BITS, LIFTED_BIT, REAR_SLIDING_BIT

MODE_COLOURS = {'rolling': (0.12, 0.47, 0.71), 'rear': (1.0, 0.5, 0.05), 'caster': (0.58, 0.40, 0.74),
                'both': (0.84, 0.15, 0.16), 'lifted': (0.89, 0.47, 0.76), 'stop': (0.17, 0.63, 0.17)}
"""RGB by contact mode (``mode_name``), and of the stop path / stop points."""


def mode_name(bits: int) -> str:
    """The MODE_COLOURS key of a state's slip-mode bits (``contacts.Mode``): 'lifted' before any slide."""
    if bits & LIFTED_BIT:
        return 'lifted'
    return {0: 'rolling', REAR_SLIDING_BIT: 'rear', CASTER_SLIDING_BIT: 'caster'}.get(bits & LATERAL_BITS, 'both')
