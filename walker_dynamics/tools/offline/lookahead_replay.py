"""lookahead_replay: model_node's look-ahead made over a whole-bag run, at the ticks the node would
make it, and its columns of the table."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from walker_dynamics.engine.layout import INFO_STAMP, INFO_TIME_RESET, LEFT, POSE_X, POSE_Y, RIGHT
from walker_dynamics.engine.lookahead import (
    FIELDS, HorizonConfig, Prediction, Predictor, next_prediction, predict_all)
from walker_dynamics.engine.observer import adapted_constants, estimates_of_row
from walker_dynamics.model import WalkerModel
from walker_dynamics.model.frames import TICK_VALUES
from walker_dynamics.tools.offline.ticks import Ticks


LOOKAHEAD_COLUMNS = ('lookahead_t', *FIELDS, 'stop_x', 'stop_y')
"""CSV columns added by ``--horizon``: the latest look-ahead made at or before the row (lookahead_t: the
time, s as ``t``, of the state it started from; then ``lookahead.FIELDS``: s, m, N, −1 for "none within
the horizon"; the end of its stop path in odom, m); slip_mode then also carries bits 3/4 of the
prediction before the row's own, as published."""


@dataclass(frozen=True)
class Lookahead:
    """The look-ahead of a run: ``ticks`` with slip_mode bits 3/4 as published, the published rows
    (indices into ``ticks.published``) that predicted, their predictions, and per published row the
    index of the latest prediction at or before it."""

    ticks: Ticks
    rows: np.ndarray
    predictions: list[Prediction]
    latest: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        """LOOKAHEAD_COLUMNS → arrays, one row per published tick."""
        t = self.ticks.table()['t']
        summaries = np.array([p.summary for p in self.predictions]).reshape(-1, len(FIELDS))
        columns = {'lookahead_t': t[self.rows][self.latest]}
        columns.update({name: summaries[self.latest, i] for i, name in enumerate(FIELDS)})
        stops = np.array([p.release_poses[-1, POSE_X:POSE_Y + 1] for p in self.predictions]).reshape(-1, 2)
        columns['stop_x'], columns['stop_y'] = stops[self.latest, 0], stops[self.latest, 1]
        return columns


def lookahead_of(ticks: Ticks, model: WalkerModel, horizon: HorizonConfig, adapt: tuple[str, ...] = (),
                 workers: int | None = None) -> Lookahead:
    """model_node's look-ahead over a run: at the first published tick at or past each multiple of
    ``horizon.period`` (HorizonConfig's default when the parameters turn it off) of the model time,
    from that tick's state (the observer's corrected state with one) with the wrenches it integrated and
    the parameters ``adapt`` as estimated then; its warning bits go into the slip_mode of the ticks
    after it (the node predicts after publishing). A clock jumping back forgets it. The kernels run on
    ``workers`` threads (``lookahead.predict_all``)."""
    if not horizon.enabled:
        horizon = dataclasses.replace(horizon, period=HorizonConfig.period)
    loop, predictor = ticks.loop, Predictor(horizon)
    published = np.full(len(loop), -1, np.int64)
    published[ticks.published] = np.arange(len(ticks.published))
    made, forgotten = [], set()         # the loop's ticks that predict; the predictions after a time reset
    rows, latest = [], np.zeros(len(ticks.published), np.int64)
    carried = np.full(len(ticks.published), -1, np.int64)    # per published row: the prediction whose bits it has
    before, due = -1, -math.inf
    for k in range(len(loop)):
        if loop.info[k, INFO_TIME_RESET]:
            before, due = -1, -math.inf
            forgotten.add(len(made))
        row = published[k]
        if row < 0:
            continue
        carried[row] = before
        stamp = loop.info[k, INFO_STAMP]
        if stamp >= due:
            due = next_prediction(stamp, horizon.period)
            before = len(made)
            made.append(k)
            rows.append(row)
        latest[row] = len(made) - 1

    def inputs():
        """predict's arguments of each prediction in turn, the trend forgotten after a time reset."""
        for i, k in enumerate(made):
            if i in forgotten:
                predictor.forget()
            used = loop.used[k]
            constants = (model.constants if not adapt
                         else adapted_constants(model.constants, estimates_of_row(loop.observed[k], adapt)))
            yield constants, loop.states[k], used[LEFT:RIGHT], used[RIGHT:], loop.info[k, INFO_STAMP]
    predictions = predict_all(predictor, inputs(), workers)
    bits = np.array([p.warning_bits for p in predictions] + [0], np.int64)     # [-1]: no prediction before
    values = ticks.values.copy()
    mode = TICK_VALUES.index('slip_mode')
    values[:, mode] = values[:, mode].astype(np.int64) | bits[carried]
    return Lookahead(dataclasses.replace(ticks, values=values), np.array(rows, np.int64), predictions, latest)
