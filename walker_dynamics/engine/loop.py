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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from walker_dynamics.model import WalkerModel
from walker_dynamics.model.frames import TICK_VALUES, tick_values
from walker_dynamics.model.integrator import constraint_residual
from walker_dynamics.model.jit import copy_into, kernel
from walker_dynamics.model.layout import STATE_SIZE

from . import rules
from .layout import (
    COUNTS_SIZE, INFO_RESIDUAL, INFO_SIZE, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_STAMP, INFO_STEPS, INFO_TIME_RESET,
    MEMORY_SIZE, WRENCHES_SIZE)
from .runner import RunnerConfig


@dataclass(frozen=True)
class LoopResult:
    """One row per period integrated (and per tick with none due): the bag clock of its tick (ns),
    ``info`` (``layout.INFO_*`` columns), the packed state after it (``model.layout``), the wrenches it
    integrated (``layout.WRENCHES_SIZE``: left, right in frame 1) and the runner's counts
    (``layout.COUNTS_SIZE``, cumulative)."""

    clock_ns: np.ndarray
    info: np.ndarray
    states: np.ndarray
    used: np.ndarray
    counts: np.ndarray

    def __len__(self) -> int:
        return len(self.clock_ns)


def run_loop(model: WalkerModel, config: RunnerConfig, times_ns: np.ndarray, handles: np.ndarray,
             stamps: np.ndarray, wrenches: np.ndarray) -> LoopResult:
    """Run the model over a bag's samples (see the module doc); arrays of equal length, bag order."""
    times_ns = np.ascontiguousarray(times_ns, dtype=np.int64)
    count = len(times_ns)
    period_ns = int(round(1e9 / config.rate_hz))
    ticks = 0 if count == 0 else 2 * int(times_ns.max() // period_ns - times_ns[0] // period_ns + 3)
    out = LoopResult(np.zeros(ticks, np.int64), np.zeros((ticks, INFO_SIZE)), np.zeros((ticks, STATE_SIZE)),
                     np.zeros((ticks, WRENCHES_SIZE)), np.zeros((ticks, COUNTS_SIZE), np.int64))
    if count == 0:
        return out
    settings = config.settings()
    memory = np.empty(MEMORY_SIZE)
    counts = np.zeros(COUNTS_SIZE, np.int64)
    state = np.empty(STATE_SIZE)
    rules.reset(model.constants, settings, memory, state)
    done = _loop(model.constants, settings, memory, counts, state, times_ns,
                 np.ascontiguousarray(handles, dtype=np.int64), np.ascontiguousarray(stamps, dtype=np.float64),
                 np.ascontiguousarray(wrenches, dtype=np.float64).reshape(count, 6), period_ns,
                 out.clock_ns, out.info, out.states, out.used, out.counts)
    return LoopResult(out.clock_ns[:done], out.info[:done], out.states[:done], out.used[:done], out.counts[:done])


@kernel
def _loop(p, settings, memory, counts, state, times_ns, handles, stamps, wrenches, period_ns,
          clock_out, info_out, states_out, used_out, counts_out) -> int:
    """The loop of ``run_loop``; returns the number of ticks written."""
    ticks = 0
    clock = times_ns[0]
    ticks = _tick(p, settings, memory, counts, state, clock, ticks, clock_out, info_out, states_out,
                  used_out, counts_out)
    next_fire = (clock // period_ns + 1) * period_ns
    for k in range(len(times_ns)):
        if handles[k] >= 0:
            rules.take_sample(settings, memory, counts, handles[k], stamps[k], wrenches[k])
        if times_ns[k] > clock:
            clock = times_ns[k]
        if clock >= next_fire:    # a timer on the bag clock, phase anchored at time 0 like rcl's
            ticks = _tick(p, settings, memory, counts, state, clock, ticks, clock_out, info_out, states_out,
                          used_out, counts_out)
            next_fire = (clock // period_ns + 1) * period_ns
    return ticks


@kernel
def _tick(p, settings, memory, counts, state, clock, row, clock_out, info_out, states_out, used_out,
          counts_out) -> int:
    """One tick at bag time ``clock`` (ns): its periods recorded from row ``row`` on; returns the next row."""
    used = np.zeros(WRENCHES_SIZE)   # a kernel gets arrays of its own, never views of another argument (no aliasing)
    due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, clock * 1e-9)
    time_reset = due == rules.TIME_RESET
    if time_reset:                       # the clock jumped back: the initial pose, and the grid anew
        rules.reset(p, settings, memory, state)
        due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, clock * 1e-9)
    if due == 0:
        return _record(p, state, counts, clock, row, stamp, 0, stale_left, stale_right, time_reset, used,
                       clock_out, info_out, states_out, used_out, counts_out)
    for k in range(due):
        stamp, steps, stale_left, stale_right = rules.period(p, settings, memory, counts, state, used)
        row = _record(p, state, counts, clock, row, stamp, steps, stale_left, stale_right, time_reset and k == 0,
                      used, clock_out, info_out, states_out, used_out, counts_out)
    return row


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
