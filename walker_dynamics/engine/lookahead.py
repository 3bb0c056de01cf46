"""Look-ahead: the model run forward from the current state, as one compiled call (ROS-free).

Two roll-outs from a packed state (``model.layout``), with the model's own contact rules
(``integrator.step_packed``) at a fixed step ``dt``:

- **hold**: the wrenches the next tick would integrate (left 0:6, right 6:12, frame 1, N and N·m),
  kept constant for ``steps`` steps;
- **release**: both wrenches zero (the user lets go) until the walker is at rest (q̇ exactly 0: the
  model holds a walker at rest exactly) or ``steps`` steps have passed.

Each writes a path of packed states every ``every`` steps (the release path also its rest state) and
its times (s from now). The summary (``FIELDS``) is what a controller reads; every value is finite:
a time is −1 (``NONE``) when the event does not happen within the horizon, 0 when it is the case now.

A third, shorter roll-out only warns: **trend**, the wrenches going on changing at the rate they
changed over the last ``trend_window`` s of predictions (a least-squares line), for ``trend`` s; a
component on its way to zero stops there (a push that eases off is a release, not a pull). A shove or
a lean that is still growing slides or lifts the walker before the held wrench would: the times to
slide and to lift are the earliest of the hold and the trend roll-outs. The paths are not changed.

``Predictor`` holds the trend's history and one set of ``Buffers``; ``BackgroundPredictor`` runs its
kernel on a worker thread (model_node), ``predict_all`` the kernels of a sequence of predictions on a few
(``offline --horizon``): the same predictions as ``Predictor.predict`` one after another.
"""
from __future__ import annotations

import math
import os
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Iterable

import numpy as np

from walker_dynamics.kernels.jit import copy_into, kernel
from walker_dynamics.model import integrator
from walker_dynamics.model.contacts import (
    CASTER_SLIDING_BIT, LIFT_PREDICTED_BIT, LIFTED_BIT, REAR_SLIDING_BIT, SLIDE_PREDICTED_BIT, slip_mode_bits)
from walker_dynamics.model.frames import odometry_from_state, yaw_quaternion
from walker_dynamics.model.layout import NORMAL, Q, QD, STATE_SIZE, STICKING, SUBSTEPS, X_W, Y_W
from walker_dynamics.parameters import ParameterError, check_number

from .layout import (
    MIN_N1, POSE_MODE, POSE_QW, POSE_QZ, POSE_SIZE, POSE_X, POSE_Y, RIGHT, STOP_DISTANCE, STOP_TIME, SUMMARY_NAMES,
    SUMMARY_SIZE, TIME_TO_CASTER_SLIDE, TIME_TO_LIFT, TIME_TO_REAR_SLIDE, WRENCHES_SIZE)

FIELDS = SUMMARY_NAMES
"""The summary of a prediction, in order (``layout.SUMMARY_NAMES``)."""
NONE = -1.0
"""A time of FIELDS whose event does not happen within the horizon (and stop_time of a walker still
moving when the horizon ends; stop_distance is then the distance within the horizon)."""


MIN_PERIOD = 1e-3
"""s, the shortest horizon_period: one tick at the fastest rate_hz (model_node also wants one of its own ticks)."""
STEP_BUDGET = 50_000.0
"""Model steps per second (wall time) the look-ahead may take at most, every roll-out run to the
horizon: (2·horizon_s + horizon_trend_s) / horizon_step steps every horizon_period. About a fifth of
one core at the cost of a compiled step measured by bench/bench_lookahead.py; settings over it are refused."""
REST_CREEP = 1e-9
"""m (and rad) a walker may move in a step that holds it at rest (``resting``): what the roll-out leaves
out from then on stays under REST_CREEP per step, 0.4 µm over the shipped horizon's 400 steps."""
MAX_PATH_POSES = 200
"""Poses of one predicted path at most (horizon_s / horizon_dt): the tick thread packs each prediction
into messages, and a long path costs there what the worker thread saved."""
MAX_WORKERS = 4
"""Threads ``predict_all`` runs kernels on at most: each keeps a core busy."""


class InvalidHorizonParameterError(ParameterError):
    """A horizon setting is out of range; ``name`` is the parameter's name as in the YAML file."""


_check = partial(check_number, InvalidHorizonParameterError)


@dataclass(frozen=True)
class HorizonConfig:
    """The look-ahead settings: ``period`` s between predictions (0: off), ``horizon`` s predicted,
    one path pose every ``path_dt`` s, model steps of ``step`` s (both multiples of the next); the
    trend roll-out ``trend`` s long (0: none), its rate from the predictions of the last
    ``trend_window`` s."""

    period: float = 0.05
    horizon: float = 2.0
    path_dt: float = 0.05
    step: float = 0.005
    trend: float = 0.3
    trend_window: float = 0.15

    def __post_init__(self) -> None:
        """Raise InvalidHorizonParameterError naming the first bad setting."""
        _check('horizon_period', self.period, lambda v: v == 0.0 or MIN_PERIOD <= v <= 60.0,
               f'must be 0 (off) or lie in [{MIN_PERIOD:g}, 60] s')
        _check('horizon_s', self.horizon, lambda v: 0.0 < v <= 10.0, 'must lie in (0, 10] s')
        _check('horizon_dt', self.path_dt, lambda v: 0.0 < v <= self.horizon, 'must lie in (0, horizon_s] s')
        _check('horizon_step', self.step, lambda v: 1e-4 <= v <= self.path_dt, 'must lie in [1e-4 s, horizon_dt]')
        _check('horizon_dt', self.path_dt, lambda v: _multiple(v, self.step), 'must be a multiple of horizon_step')
        _check('horizon_s', self.horizon, lambda v: _multiple(v, self.path_dt), 'must be a multiple of horizon_dt')
        _check('horizon_trend_s', self.trend, lambda v: 0.0 <= v <= self.horizon, 'must lie in [0, horizon_s] (0: off)')
        _check('horizon_trend_window', self.trend_window, lambda v: 0.0 < v <= 2.0, 'must lie in (0, 2] s')
        if self.enabled:
            _check('horizon_dt', self.path_dt, lambda v: self.horizon / v <= MAX_PATH_POSES + 1e-6,
                   f'gives {self.horizon / self.path_dt:.0f} poses a path (horizon_s / horizon_dt), over the '
                   f'budget of {MAX_PATH_POSES} that a tick can pack into messages')
            _check('horizon_step', self.step, lambda v: self.step_rate <= STEP_BUDGET,
                   f'needs up to {self.step_rate:,.0f} model steps/s ((2·horizon_s + horizon_trend_s) / horizon_step '
                   f'every horizon_period), over the budget of {STEP_BUDGET:,.0f} steps/s: raise horizon_step or '
                   'horizon_period, or shorten horizon_s')

    @property
    def enabled(self) -> bool:
        """Whether predictions are made at all."""
        return self.period > 0.0

    @property
    def step_rate(self) -> float:
        """Model steps per second the look-ahead takes at most (every roll-out to its end); 0 when off."""
        return (2 * self.steps + self.trend_steps) / self.period if self.enabled else 0.0

    @property
    def steps(self) -> int:
        """Model steps of one roll-out."""
        return int(round(self.horizon / self.step))

    @property
    def every(self) -> int:
        """Model steps between two path poses."""
        return int(round(self.path_dt / self.step))

    @property
    def trend_steps(self) -> int:
        """Model steps of the trend roll-out (0: none)."""
        return int(round(self.trend / self.step))


@dataclass(frozen=True)
class Prediction:
    """One look-ahead: ``hold`` and ``release`` paths (rows of packed states) with their ``*_times``
    (s from now, the first row is the current state at 0), their ``*_poses`` (POSE_* columns) and
    ``summary`` (FIELDS, all finite): the layouts of ``engine.layout``."""

    hold: np.ndarray
    hold_times: np.ndarray
    hold_poses: np.ndarray
    release: np.ndarray
    release_times: np.ndarray
    release_poses: np.ndarray
    summary: np.ndarray
    substeps: int = 0
    """model sub-steps the prediction took (of the step's own splitting, ``layout.SUBSTEPS``), all roll-outs."""

    @property
    def warning_bits(self) -> int:
        """SLIDE_PREDICTED_BIT and LIFT_PREDICTED_BIT as the summary says, for the slip_mode byte."""
        return warning_bits(self.summary)


class Buffers:
    """The arrays of one ``predict`` kernel call: the wrenches it holds (N, N·m) and the paths and summary
    it writes (rows: max(steps, trend_steps) // every + 2); one set per call in flight."""

    def __init__(self, config: HorizonConfig):
        rows = max(config.steps, config.trend_steps) // config.every + 2
        self.wrenches = np.zeros(WRENCHES_SIZE)
        self.hold = np.zeros((rows, STATE_SIZE))
        self.hold_times = np.zeros(rows)
        self.release = np.zeros((rows, STATE_SIZE))
        self.release_times = np.zeros(rows)
        self.summary = np.zeros(SUMMARY_SIZE)


class Predictor:
    """Settings and ``buffers`` of the look-ahead kernel for one model (``constants``: WalkerModel.constants),
    and the recent wrenches of its predictions that the trend roll-out extrapolates."""

    def __init__(self, config: HorizonConfig):
        self.config = config
        self.buffers = Buffers(config)
        self._history: list[tuple[float, np.ndarray]] = []

    def forget(self) -> None:
        """No trend until two predictions again (a reset, a clock that jumped back)."""
        self._history.clear()

    def predict(self, constants: np.ndarray, state: np.ndarray, left, right, stamp: float | None = None
                ) -> Prediction:
        """The roll-outs from packed ``state`` with (left, right) wrenches held (frame 1, N, N·m); with
        ``stamp`` (s, the model time of ``state``) also the trend of the wrenches of the predictions
        since ``stamp − trend_window``. The arrays returned are copies."""
        return self.prediction(predict(*self.kernel_args(constants, state, left, right, stamp)))

    def kernel_args(self, constants: np.ndarray, state: np.ndarray, left, right, stamp: float | None = None,
                    buffers: Buffers | None = None) -> tuple:
        """The arguments of the ``predict`` kernel for these inputs, in ``buffers`` (default: this predictor's);
        the trend's history takes this prediction in: call it in the predictions' order."""
        buffers = self.buffers if buffers is None else buffers
        buffers.wrenches[:RIGHT] = left
        buffers.wrenches[RIGHT:] = right
        rate = self._rate(stamp, buffers.wrenches)
        return (constants, state, buffers.wrenches, rate, self.config.trend_steps if rate.any() else 0,
                self.config.step, self.config.steps, self.config.every, buffers.hold, buffers.hold_times,
                buffers.release, buffers.release_times, buffers.summary)

    def prediction(self, rows: tuple[int, int, int], buffers: Buffers | None = None) -> Prediction:
        """The Prediction in ``buffers`` (default: this predictor's), ``rows`` = what the ``predict`` kernel
        returned (copies)."""
        buffers = self.buffers if buffers is None else buffers
        n_hold, n_release, substeps = rows
        hold, release = buffers.hold[:n_hold].copy(), buffers.release[:n_release].copy()
        return Prediction(hold, buffers.hold_times[:n_hold].copy(), poses_of(hold), release,
                          buffers.release_times[:n_release].copy(), poses_of(release), buffers.summary.copy(),
                          int(substeps))

    def _rate(self, stamp: float | None, wrenches: np.ndarray) -> np.ndarray:
        """N/s (12): the least-squares slope of the wrenches over the predictions of the last
        ``trend_window`` s and this one; zeros without a stamp, the trend off or a single point."""
        if stamp is None or self.config.trend_steps == 0:
            return np.zeros(WRENCHES_SIZE)
        history = self._history
        if history and history[-1][0] >= stamp:        # the clock went back or stood still
            history.clear()
        history.append((stamp, wrenches.copy()))
        while history[0][0] < stamp - self.config.trend_window - 1e-9:
            history.pop(0)
        if len(history) < 2:
            return np.zeros(WRENCHES_SIZE)
        times = np.array([t for t, _ in history])
        times -= times.mean()
        values = np.array([w for _, w in history])
        return times @ (values - values.mean(axis=0)) / (times @ times)


class BackgroundPredictor:
    """A Predictor whose kernel runs on one worker thread, so that a prediction overlaps the wait for
    the next ticks: ``submit`` starts one and returns at once, ``ready`` says whether it is done,
    ``collect`` waits for it and returns it. One at a time: ``submit`` drops an uncollected one
    first. The worker runs only the compiled kernel, which releases the GIL: the
    Python around it stays on the caller's thread, so the worker never holds the GIL long enough to
    hold up a tick (Python hands the GIL from a busy thread to a waiting one only every 5 ms)."""

    def __init__(self, config: HorizonConfig):
        self.predictor = Predictor(config)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix='lookahead')
        self._pending = None
        self.last_seconds = 0.0
        """s of wall time the kernel of the prediction last collected took on the worker thread."""

    def submit(self, constants: np.ndarray, state: np.ndarray, left, right, stamp: float) -> None:
        """Start ``Predictor.predict`` on copies of the arguments; that of ``constants`` read-only as
        the runner's and offline's are (the kernels are compiled for one kind of array, not both)."""
        self._drop()
        args = self.predictor.kernel_args(_frozen(constants), state.copy(), left, right, stamp)
        self._pending = self._pool.submit(_timed, args)

    def warm_up(self, constants: np.ndarray, state: np.ndarray) -> Prediction:
        """Compile (or load from the cache) the kernels of a prediction now, not on a tick, and return
        the prediction made (its poses too: for the caller to encode once); the trend forgets it."""
        self.submit(constants, state, _ZERO_WRENCH, _ZERO_WRENCH, 0.0)
        prediction = self.collect()
        self.forget()
        return prediction

    def ready(self) -> bool:
        """Whether ``collect`` returns at once: the prediction is done, or there is none."""
        return self._pending is None or self._pending.done()

    def collect(self) -> Prediction | None:
        """The prediction last submitted, once it is done (None if there is none); its error, if any."""
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        rows, self.last_seconds = pending.result()
        return self.predictor.prediction(rows)

    def forget(self) -> None:
        """Drop a prediction under way and the trend's history (``Predictor.forget``)."""
        self._drop()
        self.predictor.forget()

    def close(self) -> None:
        """Wait for the worker and stop it."""
        self._drop()
        self._pool.shutdown()

    def _drop(self) -> None:
        """Wait for the kernel under way (it writes the buffers) without making a Prediction of it."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()


def prediction_workers() -> int:
    """The threads ``predict_all`` runs kernels on by default: the CPUs this process may run on, at most
    MAX_WORKERS."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cpus))


def predict_all(predictor: Predictor, inputs: Iterable[tuple], workers: int | None = None) -> list[Prediction]:
    """``predictor.predict(*item)`` for each item of ``inputs`` in order, the kernels on ``workers`` threads
    (default ``prediction_workers()``; 1: on this one), at most 2·workers in flight: the same Predictions.
    Each item is read and its rate taken here just before its kernel starts, so a ``predictor.forget()``
    the iterator makes between two items comes between them; a kernel's error is raised here."""
    workers = prediction_workers() if workers is None else workers
    if workers <= 1:
        return [predictor.predict(*item) for item in inputs]
    made, pending = [], deque()
    free = [Buffers(predictor.config) for _ in range(2 * workers)]

    def collect() -> None:
        future, buffers = pending.popleft()
        made.append(predictor.prediction(future.result(), buffers))
        free.append(buffers)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix='lookahead') as pool:
        try:
            for item in inputs:
                if not free:
                    collect()
                buffers = free.pop()
                pending.append((pool.submit(predict, *predictor.kernel_args(*item, buffers=buffers)), buffers))
            while pending:
                collect()
        finally:                # an error or Ctrl-C: the kernels not started never start, the pool waits for the rest
            for future, _ in pending:
                future.cancel()
    return made


def _timed(args: tuple) -> tuple[tuple, float]:
    """(what ``predict(*args)`` returns, s of wall time it took)."""
    started = time.perf_counter()
    rows = predict(*args)
    return rows, time.perf_counter() - started


def next_prediction(stamp: float, period: float) -> float:
    """s: the first multiple of ``period`` after ``stamp`` (s, the tick's model time; phase anchored at
    time 0 like a timer): a prediction is due at the first tick at or past it. A grid finer than a
    float resolves at ``stamp`` (no overflow) gives the next float after it."""
    periods = stamp / period + 1e-9
    if not abs(periods) < 2.0 ** 52:
        return math.nextafter(stamp, math.inf)
    return max((math.floor(periods) + 1.0) * period, math.nextafter(stamp, math.inf))


def warning_bits(summary) -> int:
    """The predicted-slide and predicted-lift bits of a summary (FIELDS)."""
    slide = summary[TIME_TO_REAR_SLIDE] >= 0.0 or summary[TIME_TO_CASTER_SLIDE] >= 0.0
    return (SLIDE_PREDICTED_BIT if slide else 0) | (LIFT_PREDICTED_BIT if summary[TIME_TO_LIFT] >= 0.0 else 0)


_ZERO_WRENCH = (0.0,) * 6


def _frozen(values: np.ndarray) -> np.ndarray:
    """A read-only copy of ``values``."""
    copy = values.copy()
    copy.flags.writeable = False
    return copy


@kernel
def poses_of(states):
    """The POSE_* columns of rows of packed states (odom, REP 105)."""
    out = np.empty((len(states), POSE_SIZE))
    for k in range(len(states)):
        x, y, yaw, _, _, _ = odometry_from_state(states[k, Q:Q + 4], states[k, QD:QD + 4])
        out[k, POSE_X] = x
        out[k, POSE_Y] = y
        out[k, POSE_QZ], out[k, POSE_QW] = yaw_quaternion(yaw)
        out[k, POSE_MODE] = slip_mode_bits(states[k])
    return out


@kernel
def trended(wrenches, rate, t: float, out) -> None:
    """``out`` = wrenches + rate·t (N, N·m), a component that passes zero on its way there held at 0."""
    for i in range(WRENCHES_SIZE):
        value = wrenches[i] + rate[i] * t
        out[i] = 0.0 if value * wrenches[i] < 0.0 else value


@kernel
def roll_out(p, state, wrenches, rate, dt: float, steps: int, every: int, until_rest: bool, path, times,
             events) -> tuple:
    """Step packed ``state`` ``steps`` times (``until_rest``: stop once q̇ is 0) under ``wrenches``
    changing at ``rate`` (per s, ``trended`` at each step's midpoint; zeros: held).

    Writes the state every ``every`` steps into ``path`` rows (row 0: ``state``; a last row for the
    rest or a failed step when it falls between) and their times (s from now) into ``times``;
    ``events`` (the layout of the summary, ``layout.SUMMARY_FIELDS``) gets the time to the rear sliding,
    the caster sliding, a wheel lifting (NONE if never), the distance travelled (m, rear-axle midpoint),
    the time at rest (NONE if still moving) and the least N1, N2, N3. Returns (rows written, model
    sub-steps taken). A step that fails ends the roll-out there. Under held wrenches, once a step
    holds the walker at rest (``resting``) the rest of the roll-out is that state, no step taken: a
    walker whose contacts are at the stick-slip boundary would otherwise take the sub-steps of a
    break-away and a return to rest every step, each moving it ~1e-12 m.
    """
    current = state.copy()
    after = np.empty(STATE_SIZE)
    applied = wrenches.copy()
    for k in range(MIN_N1):
        events[k] = NONE
    events[STOP_DISTANCE] = 0.0
    for i in range(3):
        events[MIN_N1 + i] = current[NORMAL + i]
    copy_into(path[0], current)
    times[0] = 0.0
    rows = 1
    n = 0
    substeps = 0
    held = True
    for i in range(WRENCHES_SIZE):
        held = held and rate[i] == 0.0
    fixed = False               # held wrenches and a step that held the walker at rest: so will every next one
    while True:
        bits = slip_mode_bits(current)
        t = n * dt
        if bits & REAR_SLIDING_BIT and events[TIME_TO_REAR_SLIDE] < 0.0:
            events[TIME_TO_REAR_SLIDE] = t
        if bits & CASTER_SLIDING_BIT and events[TIME_TO_CASTER_SLIDE] < 0.0:
            events[TIME_TO_CASTER_SLIDE] = t
        if bits & LIFTED_BIT and events[TIME_TO_LIFT] < 0.0:
            events[TIME_TO_LIFT] = t
        for i in range(3):
            events[MIN_N1 + i] = min(events[MIN_N1 + i], current[NORMAL + i])
        at_rest = current[QD] == 0.0 and current[QD + 1] == 0.0 and current[QD + 2] == 0.0 and current[QD + 3] == 0.0
        if until_rest and at_rest:
            events[STOP_TIME] = t
        if (until_rest and at_rest) or n == steps:
            break
        if not fixed:
            trended(wrenches, rate, (n + 0.5) * dt, applied)
            if integrator.step_packed(p, current, applied, dt, after) != integrator.OK:
                break
            events[STOP_DISTANCE] += math.hypot(after[Q + X_W] - current[Q + X_W], after[Q + Y_W] - current[Q + Y_W])
            fixed = held and resting(current, after)
            copy_into(current, after)
            substeps += int(after[SUBSTEPS])
        n += 1
        if n % every == 0:
            copy_into(path[rows], current)
            times[rows] = n * dt
            rows += 1
    if times[rows - 1] != n * dt:
        copy_into(path[rows], current)
        times[rows] = n * dt
        rows += 1
    return rows, substeps


@kernel
def resting(before, after) -> bool:
    """Whether a step from packed state ``before`` to ``after`` held the walker at rest: q̇ 0 at both
    ends, the same contact flags and q moved by at most REST_CREEP (m, rad)."""
    for i in range(4):
        if before[QD + i] != 0.0 or after[QD + i] != 0.0 or abs(after[Q + i] - before[Q + i]) > REST_CREEP:
            return False
    for i in range(STICKING, SUBSTEPS):
        if after[i] != before[i]:
            return False
    return True


@kernel
def predict(p, state, wrenches, rate, trend_steps: int, dt: float, steps: int, every: int, hold, hold_times,
            release, release_times, summary) -> tuple:
    """The release, trend (``trend_steps`` > 0, the wrenches changing at ``rate``) and hold roll-outs
    (see the module doc) and their summary (FIELDS) into the given arrays (rows:
    max(steps, trend_steps) // every + 2); returns the rows of the hold and release paths and the
    model sub-steps of all three."""
    events = np.empty(SUMMARY_SIZE)
    zero = np.empty(WRENCHES_SIZE)        # not np.zeros, np.full: numba's implementations, ~0.3 s of a cold compile
    for i in range(WRENCHES_SIZE):
        zero[i] = 0.0
    n_release, substeps = roll_out(p, state, zero, zero, dt, steps, every, True, release, release_times, events)
    summary[STOP_DISTANCE] = events[STOP_DISTANCE]
    summary[STOP_TIME] = events[STOP_TIME]
    trend = np.empty(3)
    for i in range(3):
        trend[i] = NONE
    if trend_steps > 0:                   # into the hold buffers, which the hold path then overwrites
        substeps += roll_out(p, state, wrenches, rate, dt, trend_steps, every, False, hold, hold_times, events)[1]
        copy_into(trend, events[TIME_TO_REAR_SLIDE:TIME_TO_LIFT + 1])
    n_hold, held_substeps = roll_out(p, state, wrenches, zero, dt, steps, every, False, hold, hold_times, events)
    for i in range(3):                     # rear slide, caster slide, lift: the earlier of hold and trend
        held, trending = events[TIME_TO_REAR_SLIDE + i], trend[i]
        summary[TIME_TO_REAR_SLIDE + i] = held if trending < 0.0 or (0.0 <= held < trending) else trending
        summary[MIN_N1 + i] = events[MIN_N1 + i]
    return n_hold, n_release, substeps + held_substeps


def _multiple(value: float, unit: float) -> bool:
    """Whether ``value`` is a whole multiple of ``unit`` (to 1e-9 relative)."""
    ratio = value / unit if unit > 0.0 else math.nan
    return math.isfinite(ratio) and abs(ratio - round(ratio)) <= 1e-9 * max(1.0, ratio)
