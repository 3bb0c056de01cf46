"""The whole-bag loop: the runner's rules over arrays of samples in one compiled call (offline runs).

Messages come in bag order as arrays: receive time (ns, the bag clock), handle (0 left, 1 right; −1 for
a message that only advances the clock, e.g. one that could not be decoded), header stamp (s) and the
wrench in the load cell's axes (N, N·m). The bag clock drives a tick timer of period ``period_ns`` as
it drives model_node's timer on sim time (``replay`` publishes a message, then ``/clock``):

- a sample comes before the clock moves to its time; the first message starts the grid with a tick;
- later ticks fire at the first clock value at or past each multiple of the period and integrate the
  periods due then (``rules.clock``), one row each (a tick with none due: one row with 0 steps).

Each tick calls ``rules.clock`` and ``rules.period`` exactly as ``runner.ModelRunner.tick`` does, and
what a period integrates depends on the samples' stamps only, so a bag gives tick for tick what
model_node gives when the bag is replayed into it (every sample within ``input_delay``).

With an observer (``engine.observer``), odometry measurements (receive time ns, stamp s, the
``layout.MEASUREMENT_SIZE`` values) are merged with the wrenches by receive time (a wrench first at
equal times), taken as ``runner.ModelRunner.on_odometry`` takes them, and each period is corrected
after it is integrated, as ``runner.ModelRunner.tick`` does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from walker_dynamics.kernels.jit import copy_into, kernel
from walker_dynamics.model import WalkerModel
from walker_dynamics.model.frames import TICK_VALUES, tick_values
from walker_dynamics.model.integrator import constraint_residual
from walker_dynamics.model.layout import STATE_SIZE

from . import rules
from . import observer
from .layout import (
    ADAPTED, COUNTS_SIZE, FILTER_SIZE, FMU, INFO_RESIDUAL, INFO_SIZE, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_STAMP,
    INFO_STEPS, INFO_TIME_RESET, MEASUREMENT_SIZE, MEMORY_SIZE, OBS_ADAPT, OBS_COUNTS_SIZE, OBS_COVARIANCE,
    OBS_ENABLED, OBS_MEMORY_SIZE, OBSERVED_COUNTS, OBSERVED_ESTIMATES, OBSERVED_SIZE, PERIOD, WRENCHES_SIZE)
from .observer import P_M1, P_MU, P_MUN, ObserverConfig
from .runner import RunnerConfig


@dataclass(frozen=True)
class LoopResult:
    """One row per period integrated (and per tick with none due): the bag clock of its tick (ns),
    ``info`` (``layout.INFO_*`` columns), the packed state after it (``model.layout``), the wrenches it
    integrated (``layout.WRENCHES_SIZE``: left, right in frame 1) and the runner's counts
    (``layout.COUNTS_SIZE``, cumulative); with an observer also ``observed`` (``layout.OBSERVED_*``
    columns: the estimates and the observer's counts; no rows without one)."""

    clock_ns: np.ndarray
    info: np.ndarray
    states: np.ndarray
    used: np.ndarray
    counts: np.ndarray
    observed: np.ndarray = field(default_factory=lambda: np.zeros((0, OBSERVED_SIZE)))

    def __len__(self) -> int:
        return len(self.clock_ns)


def run_loop(model: WalkerModel, config: RunnerConfig, times_ns: np.ndarray, handles: np.ndarray,
             stamps: np.ndarray, wrenches: np.ndarray, observer_config: ObserverConfig | None = None,
             odometry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> LoopResult:
    """Run the model over a bag's samples (see the module doc); arrays of equal length, bag order.
    ``odometry``: (receive time ns, stamp s, values (n, MEASUREMENT_SIZE)) in bag order, for an enabled
    ``observer_config``."""
    times_ns = np.ascontiguousarray(times_ns, dtype=np.int64)
    observing = observer_config is not None and observer_config.enabled
    odom_ns, odom_stamps, odom_values = (odometry if observing and odometry is not None
                                         else (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, MEASUREMENT_SIZE))))
    odom_ns = np.ascontiguousarray(odom_ns, dtype=np.int64)
    count = len(times_ns)
    period_ns = int(round(1e9 / config.rate_hz))
    first = min(times_ns[:1].tolist() + odom_ns[:1].tolist() or [0])
    last = max(times_ns[-1:].tolist() + odom_ns[-1:].tolist() or [0])
    ticks = 0 if count == 0 else 2 * int(last // period_ns - first // period_ns + 3)
    observed_rows = ticks if observing else 0
    out = LoopResult(np.zeros(ticks, np.int64), np.zeros((ticks, INFO_SIZE)), np.zeros((ticks, STATE_SIZE)),
                     np.zeros((ticks, WRENCHES_SIZE)), np.zeros((ticks, COUNTS_SIZE), np.int64),
                     np.zeros((observed_rows, OBSERVED_SIZE)))
    if count == 0:
        return out
    settings = config.settings()
    obs_settings = (observer_config if observing else ObserverConfig()).settings(model.params)
    memory = np.empty(MEMORY_SIZE)
    counts = np.zeros(COUNTS_SIZE, np.int64)
    obs_memory = np.empty(OBS_MEMORY_SIZE)
    obs_counts = np.zeros(OBS_COUNTS_SIZE, np.int64)
    state = np.empty(STATE_SIZE)
    constants = model.constants.copy()    # the observer adapts its parameters
    rules.reset(model.constants, settings, memory, state)
    observer.reset_observer(obs_settings, obs_memory)
    done = _loop(constants, settings, memory, counts, state, times_ns,
                 np.ascontiguousarray(handles, dtype=np.int64), np.ascontiguousarray(stamps, dtype=np.float64),
                 np.ascontiguousarray(wrenches, dtype=np.float64).reshape(count, 6), period_ns,
                 obs_settings, obs_memory, obs_counts, odom_ns, np.ascontiguousarray(odom_stamps, dtype=np.float64),
                 np.ascontiguousarray(odom_values, dtype=np.float64).reshape(len(odom_ns), MEASUREMENT_SIZE),
                 out.clock_ns, out.info, out.states, out.used, out.counts, out.observed)
    return LoopResult(out.clock_ns[:done], out.info[:done], out.states[:done], out.used[:done], out.counts[:done],
                      out.observed[:done if observing else 0])


@kernel
def _loop(p, settings, memory, counts, state, times_ns, handles, stamps, wrenches, period_ns,
          obs_settings, obs_memory, obs_counts, odom_ns, odom_stamps, odom_values,
          clock_out, info_out, states_out, used_out, counts_out, observed_out) -> int:
    """The loop of ``run_loop``; returns the number of ticks written."""
    ticks = 0
    clock = times_ns[0] if len(odom_ns) == 0 else min(times_ns[0], odom_ns[0])
    ticks = _tick(p, settings, memory, counts, state, clock, ticks, obs_settings, obs_memory, obs_counts,
                  clock_out, info_out, states_out, used_out, counts_out, observed_out)
    next_fire = (clock // period_ns + 1) * period_ns
    k, o = 0, 0
    while k < len(times_ns) or o < len(odom_ns):
        if o < len(odom_ns) and (k == len(times_ns) or odom_ns[o] < times_ns[k]):
            observer.take_measurement(obs_settings, obs_memory, obs_counts, rules.grid_stamp(settings, memory),
                                      odom_stamps[o], odom_values[o])
            now = odom_ns[o]
            o += 1
        else:
            if handles[k] >= 0:
                rules.take_sample(settings, memory, counts, handles[k], stamps[k], wrenches[k])
            now = times_ns[k]
            k += 1
        if now > clock:
            clock = now
        if clock >= next_fire:    # a timer on the bag clock, phase anchored at time 0 like rcl's
            ticks = _tick(p, settings, memory, counts, state, clock, ticks, obs_settings, obs_memory, obs_counts,
                          clock_out, info_out, states_out, used_out, counts_out, observed_out)
            next_fire = (clock // period_ns + 1) * period_ns
    return ticks


@kernel
def _tick(p, settings, memory, counts, state, clock, row, obs_settings, obs_memory, obs_counts, clock_out,
          info_out, states_out, used_out, counts_out, observed_out) -> int:
    """One tick at bag time ``clock`` (ns): its periods recorded from row ``row`` on; returns the next row."""
    used = np.zeros(WRENCHES_SIZE)   # a kernel gets arrays of its own, never views of another argument (no aliasing)
    observing = obs_settings[OBS_ENABLED] != 0.0
    due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, clock * 1e-9)
    time_reset = due == rules.TIME_RESET
    if time_reset:                       # the clock jumped back: the initial pose, and the grid anew
        rules.reset(p, settings, memory, state)
        observer.reset_observer(obs_settings, obs_memory)
        due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, clock * 1e-9)
    if due == 0:
        if observing:
            _observed(p, obs_settings, obs_memory, obs_counts, observed_out[row])
        return _record(p, state, counts, clock, row, stamp, 0, stale_left, stale_right, time_reset, used,
                       clock_out, info_out, states_out, used_out, counts_out)
    for k in range(due):
        stamp, steps, stale_left, stale_right = rules.period(p, settings, memory, counts, state, used)
        if observing:
            observer.correct(p, obs_settings, obs_memory, obs_counts, state, stamp, settings[PERIOD])
            _observed(p, obs_settings, obs_memory, obs_counts, observed_out[row])
        row = _record(p, state, counts, clock, row, stamp, steps, stale_left, stale_right, time_reset and k == 0,
                      used, clock_out, info_out, states_out, used_out, counts_out)
    return row


@kernel
def _observed(p, obs_settings, obs_memory, obs_counts, out) -> None:
    """One row of ``LoopResult.observed``: the estimates (0 for a parameter not adapted) and the counts."""
    for j in range(ADAPTED):
        adapted = obs_settings[OBS_ADAPT + j] != 0.0
        variance = obs_memory[OBS_COVARIANCE + (FMU + j) * (FILTER_SIZE + 1)]
        out[OBSERVED_ESTIMATES + 2 * j] = p[P_MU if j == 0 else (P_M1 if j == 1 else P_MUN)] if adapted else 0.0
        out[OBSERVED_ESTIMATES + 2 * j + 1] = math.sqrt(max(variance, 0.0)) if adapted else 0.0
    for i in range(OBS_COUNTS_SIZE):
        out[OBSERVED_COUNTS + i] = obs_counts[i]


@kernel
def _record(p, state, counts, clock, row, stamp, steps, stale_left, stale_right, time_reset, used, clock_out,
            info_out, states_out, used_out, counts_out) -> int:
    """Row ``row`` of the outputs; returns the next row."""
    copy_into(used_out[row], used)    # not slice assignments: they compile numba's error message
    clock_out[row] = clock
    info_out[row, INFO_STAMP] = stamp
    info_out[row, INFO_STEPS] = steps
    info_out[row, INFO_STALE_LEFT] = 1.0 if stale_left else 0.0
    info_out[row, INFO_STALE_RIGHT] = 1.0 if stale_right else 0.0
    info_out[row, INFO_TIME_RESET] = 1.0 if time_reset else 0.0
    info_out[row, INFO_RESIDUAL] = constraint_residual(p, state)
    copy_into(states_out[row], state)
    copy_into(counts_out[row], counts)
    return row + 1


@kernel
def tick_values_of(states):
    """``frames.tick_values`` of every row of packed states: rows of ``frames.TICK_VALUES``."""
    out = np.empty((len(states), len(TICK_VALUES)))
    for k in range(len(states)):
        values = tick_values(states[k])
        for i in range(len(TICK_VALUES)):
            out[k, i] = values[i]
    return out
