"""The input and timing rules of the runner as compiled kernels: one source for model_node (one call per
sample and per tick, through ``runner.ModelRunner``) and for offline runs (``loop.run_loop``, a whole bag
in one call). ROS-free; times in s on one clock, wrenches in N and N·m.

Deterministic by construction: what a period integrates depends on the samples' header stamps, never
on when the tick ran or in which order callbacks came. The grid starts at the first tick (``clock``);
period P covers (start + P·T, start + (P+1)·T] and is integrated (``period``) by the first tick at or
past its end + ``input_delay`` (to half a period: the grid rounding absorbs timer jitter), with, per
handle, the latest accepted sample stamped up to its end (zero-order hold; zero while stale: that
sample older than ``input_timeout`` at the period's end). Samples stamped in a later period wait in a
per-handle buffer (one per period: the last of a period wins); a sample stamped in a period already
integrated is *late*: held from the next period on and counted.

The runner's whole mutable state lives in two arrays that both paths pass in:

- ``memory`` (float64, MEMORY_SIZE): per handle h at 10·h: the held wrench in frame-1 axes (0:6), the
  stamp of the last accepted sample (6, orders them; NaN: none yet), the stamp of the held wrench (7;
  NaN: none yet, the grid start once it starts) and the number of consecutive out-of-order samples
  (8); then the time grid: its start (20; NaN: not started), the periods integrated or skipped since
  (21) and the last tick time (22; NaN: no tick yet); then per handle h at BUFFER + BUFFER_STRIDE·h the
  buffer of samples waiting for their period: first slot, slots in use, then BUFFER_SLOTS slots of
  (period, stamp, wrench in frame 1);
- ``counts`` (int64, COUNTS_SIZE): per handle h at HANDLE_COUNTS·h received, accepted, non-finite,
  absurd, out-of-order, resynchronised, lost (samples missing between two accepted ones, from their
  stamps and the sensors' nominal ``input_rate_hz``: what a full subscription queue dropped), late
  (not integrated in the period of their stamp: it was integrated before they came, or their stamp
  lay more than BUFFER_SLOTS periods ahead); then ticks, steps, overruns, skipped periods, time
  resets, failed steps.

``settings`` (float64, SETTINGS_SIZE) holds the RunnerConfig: period, dt, substeps, input_timeout,
max_force, max_torque, max_catchup_ticks, resync_after, the initial pose (x_w, y_w, θ_w), the
two mounting rotations (row-major 3×3, left then right), input_rate_hz (0: not known) and input_delay.
"""
from __future__ import annotations

import math

import numpy as np

from walker_dynamics.model import integrator
from walker_dynamics.model.frames import rotate_into
from walker_dynamics.model.jit import copy_into, kernel

ACCEPTED, NON_FINITE, ABSURD, OUT_OF_ORDER = 0, 1, 2, 3
"""Verdicts of ``take_sample``."""

SETTINGS_SIZE = 31
HANDLE_COUNTS = 8
RECEIVED, ACCEPTED_COUNT, NON_FINITE_COUNT, ABSURD_COUNT, OUT_OF_ORDER_COUNT, RESYNCS, LOST, LATE = range(
    HANDLE_COUNTS)
"""Offsets of one handle's counts (handle h at HANDLE_COUNTS·h)."""
TICKS, STEPS, OVERRUNS, SKIPPED_PERIODS, TIME_RESETS, FAILED_STEPS = range(2 * HANDLE_COUNTS, 2 * HANDLE_COUNTS + 6)
COUNTS_SIZE = 2 * HANDLE_COUNTS + 6
"""Indices of the runner's counts."""
GRID_START, PERIODS, LAST_NOW = 20, 21, 22
"""Indices of the time grid in ``memory``."""
BUFFER_SLOTS = 8192
"""Periods ahead a handle's buffer holds (41 s at 200 Hz): input_delay (at most BUFFER_SLOTS − 4 periods)
and a node that holds its ticks back for a slow look-ahead meanwhile (model_node)."""
SLOT = 8
BUFFER, BUFFER_STRIDE = 23, 2 + SLOT * BUFFER_SLOTS
MEMORY_SIZE = BUFFER + 2 * BUFFER_STRIDE
BOUNDARY_TOLERANCE = 1e-6
"""Periods: a stamp this close to a period's end still belongs to it (float rounding of stamps on the grid)."""


@kernel
def take_sample(settings, memory, counts, handle: int, stamp: float, wrench) -> int:
    """Judge one sample of ``handle`` (0 left, 1 right) and keep it if good; returns the verdict.

    ``wrench`` (6) is in the load cell's axes. Dropped: non-finite values or stamps, |F| > max_force,
    |T| > max_torque, a stamp older than the last accepted one. ``resync_after`` out-of-order samples
    in a row (a sensor clock that jumped back, or one stamp from the future) re-anchor the order on
    the newest (the samples waiting are held first): the handle recovers instead of being locked out.
    A good sample is held at once before the grid starts or when its period is past (late), else it
    waits in the buffer for its period.
    """
    base, at = HANDLE_COUNTS * handle, 10 * handle
    counts[base + RECEIVED] += 1
    finite = math.isfinite(stamp)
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
        _hold_waiting(memory, handle, math.inf)
    elif not math.isnan(last) and settings[29] > 0.0:
        counts[base + LOST] += max(0, int(np.rint((stamp - last) * settings[29])) - 1)
    memory[at + 8] = 0.0
    counts[base + ACCEPTED_COUNT] += 1
    memory[at + 6] = stamp
    if math.isnan(memory[GRID_START]):
        _hold(settings, memory, handle, stamp, wrench)
        return ACCEPTED
    period = _period_of(settings, memory, stamp)
    if period < memory[PERIODS]:
        if memory[PERIODS] > 0.0:
            counts[base + LATE] += 1
        _hold(settings, memory, handle, stamp, wrench)
        return ACCEPTED
    buffer = BUFFER + BUFFER_STRIDE * handle
    first, used = int(memory[buffer]), int(memory[buffer + 1])
    newest = buffer + 2 + SLOT * ((first + used - 1) % BUFFER_SLOTS)
    if used == 0 or memory[newest] != period:
        if used == BUFFER_SLOTS:      # a stamp far ahead: the oldest waiting sample is held early
            counts[base + LATE] += 1
            _hold_waiting(memory, handle, memory[buffer + 2 + SLOT * first])
            first, used = int(memory[buffer]), int(memory[buffer + 1])
        newest = buffer + 2 + SLOT * ((first + used) % BUFFER_SLOTS)
        memory[buffer + 1] = used + 1
    memory[newest] = period
    memory[newest + 1] = stamp
    rotate_into(settings[11:29], 9 * handle, wrench, memory, newest + 2)
    return ACCEPTED


@kernel
def _period_of(settings, memory, stamp: float) -> float:
    """The grid period (P, as in ``memory[PERIODS]``) whose interval (start + P·T, start + (P+1)·T] holds ``stamp``."""
    return np.ceil((stamp - memory[GRID_START]) / settings[0] - BOUNDARY_TOLERANCE) - 1.0   # a float: any stamp


@kernel
def newest(memory, handle: int) -> int:
    """Where in ``memory`` the wrench (frame 1) of the newest kept sample of ``handle`` is: waiting, else held."""
    buffer = BUFFER + BUFFER_STRIDE * handle
    used = int(memory[buffer + 1])
    if used == 0:
        return 10 * handle
    return buffer + 2 + SLOT * ((int(memory[buffer]) + used - 1) % BUFFER_SLOTS) + 2


@kernel
def _hold(settings, memory, handle: int, stamp: float, wrench) -> None:
    """Hold ``wrench`` (load-cell axes) of ``handle`` from now on, stamped ``stamp``."""
    rotate_into(settings[11:29], 9 * handle, wrench, memory, 10 * handle)
    memory[10 * handle + 7] = stamp


@kernel
def _hold_waiting(memory, handle: int, up_to: float) -> None:
    """Hold the buffered samples of ``handle`` of the periods up to ``up_to`` in turn (the last one stays held)."""
    buffer, at = BUFFER + BUFFER_STRIDE * handle, 10 * handle
    first, used = int(memory[buffer]), int(memory[buffer + 1])
    while used > 0 and memory[buffer + 2 + SLOT * first] <= up_to:
        slot = buffer + 2 + SLOT * first
        memory[at + 7] = memory[slot + 1]
        for i in range(6):            # not a slice assignment: that compiles numba's error message (~4 s)
            memory[at + i] = memory[slot + 2 + i]
        first = (first + 1) % BUFFER_SLOTS
        used -= 1
    memory[buffer] = first
    memory[buffer + 1] = used


@kernel
def reset(p, settings, memory, state) -> None:
    """Initial pose at rest, caster trailing, into ``state``; forget held wrenches, stamps, buffers and the grid."""
    pose = np.array((settings[8], settings[9], settings[10], math.pi))
    integrator.initial_packed(p, pose, 0.0, 0.0, state)
    memory[:] = 0.0
    for handle in range(2):
        memory[10 * handle + 6] = math.nan
        memory[10 * handle + 7] = math.nan
    memory[GRID_START] = math.nan
    memory[LAST_NOW] = math.nan


@kernel
def clock(p, settings, memory, counts, state, now: float) -> tuple:
    """A tick at node time ``now`` (s): returns (periods due, clock jumped back); the caller then runs
    ``period`` that many times.

    The first tick starts the grid; a clock that jumps back resets ``state`` (packed, in place) and the
    runner to the initial pose. Period P is due once ``now`` ≥ its end + input_delay − period/2; more
    than ``max_catchup_ticks`` due: the older ones are skipped (counted), so lag never accumulates.
    """
    time_reset = not math.isnan(memory[LAST_NOW]) and now < memory[LAST_NOW]
    if time_reset:
        counts[TIME_RESETS] += 1
        reset(p, settings, memory, state)
    memory[LAST_NOW] = now
    counts[TICKS] += 1
    if math.isnan(memory[GRID_START]):
        memory[GRID_START] = now
        for handle in range(2):
            if math.isnan(memory[10 * handle + 7]):
                memory[10 * handle + 7] = now
        return 0, time_reset
    period = settings[0]
    due = int(np.rint((now - settings[30] - memory[GRID_START]) / period)) - int(memory[PERIODS])
    if due <= 0:
        return 0, time_reset
    if due > 1:
        counts[OVERRUNS] += 1
    catchup = int(settings[6])
    if due > catchup:
        counts[SKIPPED_PERIODS] += due - catchup
        memory[PERIODS] += due - catchup
        due = catchup
    return due, time_reset


@kernel
def period(p, settings, memory, counts, state, used) -> tuple:
    """Integrate the next period of the grid: advance ``state`` (packed, in place) by ``substeps``.

    Holds each handle's samples stamped up to the period's end, writes the wrenches integrated (left,
    right: 12, frame 1; zero while stale) into ``used``; returns (the period's end: the stamp of the
    state, s; steps done, left stale, right stale). A step that fails keeps the state of before it
    and ends the period (counted).
    """
    for handle in range(2):
        _hold_waiting(memory, handle, memory[PERIODS])
    memory[PERIODS] += 1.0
    stamp = grid_stamp(settings, memory)
    stale_left, stale_right = stale(settings, memory, stamp)
    for i in range(6):
        used[i] = 0.0 if stale_left else memory[i]
        used[6 + i] = 0.0 if stale_right else memory[10 + i]
    steps = 0
    after = np.empty(integrator.STATE_SIZE)      # never step a state into itself: kernels may assume no aliasing
    for _ in range(int(settings[2])):
        if integrator.step_packed(p, state, used, settings[1], after) != integrator.OK:
            counts[FAILED_STEPS] += 1
            break
        copy_into(state, after)
        steps += 1
    counts[STEPS] += steps
    return stamp, steps, stale_left, stale_right


@kernel
def grid_stamp(settings, memory) -> float:
    """s: the end of the last period integrated or skipped (the model time of the state; the grid
    start before the first period)."""
    return memory[GRID_START] + memory[PERIODS] * settings[0]


@kernel
def stale(settings, memory, at: float) -> tuple:
    """(left, right) stale at time ``at`` (s): the held wrench stamped more than input_timeout before it."""
    return at - memory[7] > settings[3], at - memory[17] > settings[3]
