"""The input and timing rules of the runner as compiled kernels: one source for model_node (one call per
sample and per tick, through ``runner.ModelRunner``) and for offline runs (``loop.run_loop``, a whole bag
in one call). ROS-free; times in s on one clock, wrenches in N and N·m.

The runner's whole mutable state lives in two arrays that both paths pass in:

- ``memory`` (float64, MEMORY_SIZE): per handle h at 10·h: the held wrench in frame-1 axes (0:6), the
  stamp and the arrival time of the last accepted sample (6, 7; NaN: none yet) and the number of
  consecutive out-of-order samples (8); then the time grid: its start (20; NaN: not started), the
  periods integrated since (21) and the last tick time (22; NaN: no tick yet);
- ``counts`` (int64, COUNTS_SIZE): per handle h at HANDLE_COUNTS·h received, accepted, non-finite,
  absurd, out-of-order, resynchronised, lost (samples missing between two accepted ones, from their
  stamps and the sensors' nominal ``input_rate_hz``: what a full subscription queue dropped); then
  ticks, steps, overruns, skipped periods, time resets, failed steps.

``settings`` (float64, SETTINGS_SIZE) holds the RunnerConfig: period, dt, substeps, input_timeout,
max_force, max_torque, max_catchup_ticks, resync_after, the initial pose (x_w, y_w, θ_w), the
two mounting rotations (row-major 3×3, left then right) and input_rate_hz (0: not known).
"""
from __future__ import annotations

import math

import numpy as np

from walker_dynamics.model import integrator
from walker_dynamics.model.frames import rotate_into
from walker_dynamics.model.jit import copy_into, kernel

ACCEPTED, NON_FINITE, ABSURD, OUT_OF_ORDER = 0, 1, 2, 3
"""Verdicts of ``take_sample``."""

SETTINGS_SIZE = 30
MEMORY_SIZE = 23
HANDLE_COUNTS = 7
RECEIVED, ACCEPTED_COUNT, NON_FINITE_COUNT, ABSURD_COUNT, OUT_OF_ORDER_COUNT, RESYNCS, LOST = range(HANDLE_COUNTS)
"""Offsets of one handle's counts (handle h at HANDLE_COUNTS·h)."""
TICKS, STEPS, OVERRUNS, SKIPPED_PERIODS, TIME_RESETS, FAILED_STEPS = range(2 * HANDLE_COUNTS, 2 * HANDLE_COUNTS + 6)
COUNTS_SIZE = 2 * HANDLE_COUNTS + 6
"""Indices of the runner's counts."""
GRID_START, PERIODS, LAST_NOW = 20, 21, 22
"""Indices of the time grid in ``memory``."""


@kernel
def take_sample(settings, memory, counts, handle: int, stamp: float, arrival: float, wrench) -> int:
    """Judge one sample of ``handle`` (0 left, 1 right) and hold it if good; returns the verdict.

    ``wrench`` (6) is in the load cell's axes. Dropped: non-finite values or times, |F| > max_force,
    |T| > max_torque, a stamp older than the last accepted one. ``resync_after`` out-of-order samples
    in a row (a sensor clock that jumped back, or one stamp from the future) re-anchor the order on
    the newest: the handle recovers instead of being locked out.
    """
    base, at = HANDLE_COUNTS * handle, 10 * handle
    counts[base + RECEIVED] += 1
    finite = math.isfinite(stamp) and math.isfinite(arrival)
    for i in range(6):
        finite = finite and math.isfinite(wrench[i])
    if not finite:
        counts[base + NON_FINITE_COUNT] += 1
        return NON_FINITE
    force = math.sqrt(wrench[0] * wrench[0] + wrench[1] * wrench[1] + wrench[2] * wrench[2])
    torque = math.sqrt(wrench[3] * wrench[3] + wrench[4] * wrench[4] + wrench[5] * wrench[5])
    if not force <= settings[4] or not torque <= settings[5]:     # an overflow to inf is absurd too
        counts[base + ABSURD_COUNT] += 1
        return ABSURD
    last = memory[at + 6]
    if not math.isnan(last) and stamp < last:
        memory[at + 8] += 1.0
        if memory[at + 8] < settings[7]:
            counts[base + OUT_OF_ORDER_COUNT] += 1
            return OUT_OF_ORDER
        counts[base + RESYNCS] += 1
    elif not math.isnan(last) and settings[29] > 0.0:
        counts[base + LOST] += max(0, int(np.rint((stamp - last) * settings[29])) - 1)
    memory[at + 8] = 0.0
    counts[base + ACCEPTED_COUNT] += 1
    rotate_into(settings[11:29], 9 * handle, wrench, memory, at)
    memory[at + 6] = stamp
    memory[at + 7] = arrival
    return ACCEPTED


@kernel
def reset(p, settings, memory, state) -> None:
    """Initial pose at rest, caster trailing, into ``state``; forget held wrenches, stamps and the grid."""
    pose = np.array((settings[8], settings[9], settings[10], math.pi))
    integrator.initial_packed(p, pose, 0.0, 0.0, state)
    memory[:] = 0.0
    for handle in range(2):
        memory[10 * handle + 6] = math.nan
        memory[10 * handle + 7] = math.nan
    memory[GRID_START] = math.nan
    memory[LAST_NOW] = math.nan


@kernel
def periods_due(settings, memory, counts, now: float) -> int:
    """Whole periods to integrate now (grid rounding absorbs timer jitter below half a period)."""
    period = settings[0]
    due = int(np.rint((now - memory[GRID_START]) / period)) - int(memory[PERIODS])
    if due <= 0:
        return 0
    if due > 1:
        counts[OVERRUNS] += 1
    catchup = int(settings[6])
    if due > catchup:
        skipped = due - catchup
        counts[SKIPPED_PERIODS] += skipped
        memory[GRID_START] += skipped * period
        due = catchup
    memory[PERIODS] += due
    return due


@kernel
def tick(p, settings, memory, counts, state, now: float, used) -> tuple:
    """Advance ``state`` (packed, in place) from the last tick to ``now`` in whole periods.

    Writes the wrenches integrated (left, right: 12, frame 1) into ``used``; returns (stamp of the
    state on the grid in s, steps done, left stale, right stale, clock jumped back). A step that fails
    keeps the state of before it and ends the tick (counted).
    """
    time_reset = not math.isnan(memory[LAST_NOW]) and now < memory[LAST_NOW]
    if time_reset:
        counts[TIME_RESETS] += 1
        reset(p, settings, memory, state)
    memory[LAST_NOW] = now
    if math.isnan(memory[GRID_START]):
        memory[GRID_START] = now
        for handle in range(2):
            if math.isnan(memory[10 * handle + 7]):
                memory[10 * handle + 7] = now
    stale_left = now - memory[7] > settings[3]
    stale_right = now - memory[17] > settings[3]
    periods = periods_due(settings, memory, counts, now)
    for i in range(6):
        used[i] = 0.0 if stale_left else memory[i]
        used[6 + i] = 0.0 if stale_right else memory[10 + i]
    steps = 0
    substeps = int(settings[2])
    after = np.empty(integrator.STATE_SIZE)      # never step a state into itself: kernels may assume no aliasing
    for _ in range(periods * substeps):
        if integrator.step_packed(p, state, used, settings[1], after) != integrator.OK:
            counts[FAILED_STEPS] += 1
            break
        copy_into(state, after)
        steps += 1
    counts[TICKS] += 1
    counts[STEPS] += steps
    stamp = memory[GRID_START] + memory[PERIODS] * settings[0]
    return stamp, steps, stale_left, stale_right, time_reset
