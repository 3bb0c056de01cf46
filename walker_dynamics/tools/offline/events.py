"""events: the slip and lift events of a run's table, the warnings ahead of them, and the headline
figures built on them (``offline``'s summary, the plots, the fleet report)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from walker_dynamics.model.contacts import (
    CASTER_SLIDING_BIT, LIFT_PREDICTED_BIT, LIFTED_BIT, REAR_SLIDING_BIT, SLIDE_PREDICTED_BIT)


@dataclass(frozen=True)
class Summary:
    """Headline figures of a run (m, m/s, s, N)."""

    duration: float
    distance: float
    displacement: float
    heading_change: float
    max_speed: float
    rear_sliding_time: float
    caster_sliding_time: float
    lift_off_times: tuple[float, ...]
    min_normal: tuple[float, float, float]


def lift_off_onsets(slip_mode: np.ndarray) -> np.ndarray:
    """Row indices where a wheel lifts off: the lifted bit of ``slip_mode`` set, and clear in the row before."""
    lifted = (slip_mode.astype(int) & LIFTED_BIT) != 0
    return np.flatnonzero(lifted & ~np.concatenate(([False], lifted[:-1])))


def warnings_ahead(slip_mode: np.ndarray, event_bit: int, warning_bit: int) -> list[tuple[int, int]]:
    """(row where ``event_bit`` rises, row where the run of ``warning_bit`` that holds up to it began;
    −1 when the warning was not up at the event) for each rise of the event in ``slip_mode``."""
    mode = slip_mode.astype(int)
    warned = (mode & warning_bit) != 0
    out = []
    for onset in np.flatnonzero(((mode & event_bit) != 0) & ~np.concatenate(([False], (mode[:-1] & event_bit) != 0))):
        off = np.flatnonzero(~warned[:onset + 1])
        first = int(off[-1]) + 1 if len(off) else 0
        out.append((int(onset), first if first <= onset else -1))
    return out


def lookahead_summary(table: dict[str, np.ndarray]) -> str:
    """One line on the look-ahead of a ``--horizon`` run: predictions, warning lead times, stopping."""
    t, mode = table['t'], table['slip_mode']
    leads = []
    for name, event, warning in (('lift', LIFTED_BIT, LIFT_PREDICTED_BIT),
                                 ('rear slide', REAR_SLIDING_BIT, SLIDE_PREDICTED_BIT)):
        events = warnings_ahead(mode, event, warning)
        if events:
            if all(b >= 0 for _, b in events):
                leads.append(f'{name} warned ' + ', '.join(f'{t[a] - t[b]:.2f}' for a, b in events) + ' s ahead')
            else:
                leads.append(f'{name} ' + ', '.join(f'warned {t[a] - t[b]:.2f} s ahead' if b >= 0 else 'not warned'
                                                    for a, b in events))
    return (f'  look-ahead      {len(np.unique(table["lookahead_t"]))} predictions; '
            + '; '.join(leads or ['no slide or lift'])
            + f'; stopping distance up to {np.max(table["stop_distance"]):.2f} m')


def summarize(table: dict[str, np.ndarray], period: float) -> Summary:
    """Distance along the path, top speed, time each axle slid, lift-off onsets, minimum N per wheel."""
    if len(table['t']) == 0:
        return Summary(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (), (math.nan,) * 3)
    x, y, mode = table['x'], table['y'], table['slip_mode'].astype(int)
    onsets = lift_off_onsets(mode)
    return Summary(
        duration=float(table['t'][-1]),
        distance=float(np.sum(np.hypot(np.diff(x), np.diff(y)))),
        displacement=float(math.hypot(x[-1] - x[0], y[-1] - y[0])),
        heading_change=float(table['yaw'][-1] - table['yaw'][0]),
        max_speed=float(np.max(np.hypot(table['v_forward'], table['v_left']))),
        rear_sliding_time=float(np.count_nonzero(mode & REAR_SLIDING_BIT) * period),
        caster_sliding_time=float(np.count_nonzero(mode & CASTER_SLIDING_BIT) * period),
        lift_off_times=tuple(float(table['t'][i]) for i in onsets),
        min_normal=tuple(float(np.min(table[n])) for n in ('N1', 'N2', 'N3')),
    )
