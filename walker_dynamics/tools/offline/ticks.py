"""ticks: the ticks of a whole-bag run (``engine.loop.run_loop``) that publish, as arrays and as the table
of COLUMNS that the CSV, the plots and the summaries read (one row per published tick)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from walker_dynamics.engine.layout import (
    ADAPTED_NAMES, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_STAMP, INFO_STEPS, OBSERVED_COUNTS, OBSERVED_ESTIMATES)
from walker_dynamics.model.layout import Q, THETA_W, X_W, Y_W
from walker_dynamics.engine.loop import LoopResult, tick_values_of
from walker_dynamics.model.frames import TICK_VALUES
from walker_dynamics.parameters import HANDLES


WRENCH_COLUMNS = tuple(f'{h}_{c}' for h in HANDLES for c in ('Fx', 'Fy', 'Fz', 'Tx', 'Ty', 'Tz'))
"""The columns of the wrenches a tick integrated, in the order of ``engine.layout`` (left, right; frame 1)."""
COLUMNS = (
    't', 'stamp_ns',
    'x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate',           # odom / base_link (REP 105)
    'x_w', 'y_w', 'theta_w', 'theta_c', 'theta_c_rate',           # model coordinates (frame 0)
    'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'slip_mode',
    *WRENCH_COLUMNS,                                               # frame 1, as used
    'stale_left', 'stale_right',
)
"""CSV columns, one row per published tick: t in s from the first message, stamp_ns the message
stamp; metres, radians, m/s, rad/s, newtons, N·m."""


OBSERVER_COUNT_COLUMNS = ('obs_received', 'obs_applied', 'obs_late', 'obs_gated', 'obs_non_finite', 'obs_resyncs',
                          'obs_overflow')
"""The observer's counts (cumulative), in the order of ``engine.layout.OBS_RECEIVED`` …"""
OBSERVER_COLUMNS_ALL = (*OBSERVER_COUNT_COLUMNS,
                        *(f'est_{name}{part}' for name in ADAPTED_NAMES for part in ('', '_sd')))
"""Every column a run with the observer may add: its counts, then est_<name> and est_<name>_sd of each adapted
parameter (the estimate the next period steps with, and its sd)."""

INTEGER_COLUMNS = ('stamp_ns', 'slip_mode', 'stale_left', 'stale_right', *OBSERVER_COUNT_COLUMNS)
"""Columns held as int64 and written as integers (ns, the slip-mode byte, 0/1 flags)."""


@dataclass(frozen=True)
class Ticks:
    """The ticks of a run that publish (steps > 0, finite outputs), as arrays, and the loop behind them."""

    loop: LoopResult
    published: np.ndarray
    values: np.ndarray
    stamp_ns: np.ndarray
    unpublishable: int
    seconds_per_tick: float

    @classmethod
    def of(cls, loop: LoopResult, wall: float) -> 'Ticks':
        """Select and evaluate the publishing ticks of ``loop`` (``wall`` s: the run so far, for diagnostics)."""
        values = tick_values_of(loop.states)
        stepped = loop.info[:, INFO_STEPS] > 0
        finite = np.all(np.isfinite(values), axis=1)
        published = np.flatnonzero(stepped & finite)
        stamp_ns = np.rint(loop.info[published, INFO_STAMP] * 1e9).astype(np.int64)
        return cls(loop, published, values[published], stamp_ns, int(np.count_nonzero(stepped & ~finite)),
                   wall / max(len(loop), 1))

    def table(self) -> dict[str, np.ndarray]:
        """COLUMNS → arrays, one row per published tick."""
        rows, values, loop = self.published, self.values, self.loop
        t0 = loop.clock_ns[0] if len(loop) else 0
        columns = dict(zip(TICK_VALUES, values.T)) if len(rows) else {name: np.zeros(0) for name in TICK_VALUES}
        table = {'t': (self.stamp_ns - t0) / 1e9, 'stamp_ns': self.stamp_ns}
        for name in ('x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate'):
            table[name] = columns[name]
        for index, name in ((X_W, 'x_w'), (Y_W, 'y_w'), (THETA_W, 'theta_w')):
            table[name] = loop.states[rows, Q + index]
        table['theta_c'], table['theta_c_rate'] = columns['theta_c'], columns['theta_c_rate']
        for name in ('N1', 'N2', 'N3', 'lambda1', 'lambda2'):
            table[name] = columns[name]
        table['slip_mode'] = columns['slip_mode'].astype(np.int64)
        for index, name in enumerate(WRENCH_COLUMNS):
            table[name] = loop.used[rows, index]
        table['stale_left'] = loop.info[rows, INFO_STALE_LEFT].astype(np.int64)
        table['stale_right'] = loop.info[rows, INFO_STALE_RIGHT].astype(np.int64)
        return {name: np.asarray(table[name], dtype=column_dtype(name)) for name in COLUMNS}

    def observer_table(self, adapt: tuple[str, ...]) -> dict[str, np.ndarray]:
        """The observer's columns (OBSERVER_COUNT_COLUMNS, est_<name>, est_<name>_sd of ``adapt``), one row per
        published tick."""
        observed = self.loop.observed[self.published]
        table = {name: observed[:, OBSERVED_COUNTS + i].astype(np.int64)
                 for i, name in enumerate(OBSERVER_COUNT_COLUMNS)}
        for j, name in enumerate(ADAPTED_NAMES):
            if name in adapt:
                table[f'est_{name}'] = observed[:, OBSERVED_ESTIMATES + 2 * j].copy()
                table[f'est_{name}_sd'] = observed[:, OBSERVED_ESTIMATES + 2 * j + 1].copy()
        return table


def column_dtype(name: str) -> type:
    """The array dtype of a table column."""
    return np.int64 if name in INTEGER_COLUMNS else float
