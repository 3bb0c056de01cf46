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

The runner's whole mutable state lives in two arrays that both paths pass in, ``memory`` (the held
wrenches and stamps, the time grid, the buffers of samples waiting for their period) and ``counts``
(per handle received, accepted, non-finite, absurd, out-of-order, resynchronised, lost (missing between
two accepted ones by their stamps at the sensors' nominal ``input_rate_hz``: what a full subscription
queue dropped), late (not integrated in the period of their stamp: it was integrated before they came,
or their stamp lay more than BUFFER_SLOTS periods ahead); then ticks, steps, overruns, skipped periods,
time resets, failed steps); ``settings`` holds the RunnerConfig. Their layouts: ``engine.layout``.
"""
from __future__ import annotations

import math

import numpy as np

from walker_dynamics.kernels.jit import copy_into, kernel
from walker_dynamics.model import integrator
from walker_dynamics.model.frames import rotate_into
from walker_dynamics.model.layout import STATE_SIZE, THETA_C

from .layout import (
    ABSURD_COUNT, ACCEPTED_COUNT, BUFFER, BUFFER_SLOTS, BUFFER_STRIDE, DT, FAILED_STEPS, FIRST_SLOT,
    GRID_START, HANDLE_COUNTS, HANDLE_STRIDE, HELD, HELD_STAMP, INITIAL_POSE, INPUT_DELAY, INPUT_RATE_HZ,
    INPUT_TIMEOUT, LAST_NOW, LAST_STAMP, LATE, LOST, MAX_CATCHUP_TICKS, MAX_FORCE, MAX_TORQUE,
    MOUNTING, NON_FINITE_COUNT, OUT_OF_ORDER_COUNT, OUT_OF_ORDER_RUN, OVERRUNS, PERIOD, PERIODS, RECEIVED,
    RESYNC_AFTER, RESYNCS, RIGHT, ROTATION_SIZE, SKIPPED_PERIODS, SLOT, SLOT_STAMP, SLOT_WRENCH,
    SLOTS, SLOTS_USED, STEPS, SUBSTEPS, TICKS, TIME_RESETS, WRENCH_SIZE)

ACCEPTED, NON_FINITE, ABSURD, OUT_OF_ORDER = 0, 1, 2, 3
"""Verdicts of ``take_sample``."""
TIME_RESET = -1
"""The periods due that ``clock`` returns when the clock jumped back (the caller resets, ticks again)."""

BOUNDARY_TOLERANCE = 1e-6
"""Periods: a stamp this close to a period's end still belongs to it (float rounding of stamps on the grid)."""


@kernel
def take_sample(settings, memory, counts, handle: int, stamp: float, wrench) -> int:
    """Judge one sample of ``handle`` (0 left, 1 right) and keep it if good; returns the verdict.

    ``wrench`` (6) is in the load cell's axes. Dropped: non-finite values or stamps, ‖F‖ > max_force,
    ‖T‖ > max_torque, a stamp older than the last accepted one. ``resync_after`` out-of-order samples
    in a row (a sensor clock that jumped back, or one stamp from the future) re-anchor the order on
    the newest (the samples waiting are held first): the handle recovers instead of being locked out.
    A good sample is held at once before the grid starts or when its period is past (late), else it
    waits in the buffer for its period.
    """
    base, at = HANDLE_COUNTS * handle, HANDLE_STRIDE * handle
    counts[base + RECEIVED] += 1
    finite = math.isfinite(stamp)
    for i in range(6):
        finite = finite and math.isfinite(wrench[i])
    if not finite:
        counts[base + NON_FINITE_COUNT] += 1
        return NON_FINITE
    force = math.sqrt(wrench[0] * wrench[0] + wrench[1] * wrench[1] + wrench[2] * wrench[2])
    torque = math.sqrt(wrench[3] * wrench[3] + wrench[4] * wrench[4] + wrench[5] * wrench[5])
    if not force <= settings[MAX_FORCE] or not torque <= settings[MAX_TORQUE]:     # an overflow to inf is absurd too
        counts[base + ABSURD_COUNT] += 1
        return ABSURD
    last = memory[at + LAST_STAMP]
    if not math.isnan(last) and stamp < last:
        memory[at + OUT_OF_ORDER_RUN] += 1.0
        if memory[at + OUT_OF_ORDER_RUN] < settings[RESYNC_AFTER]:
            counts[base + OUT_OF_ORDER_COUNT] += 1
            return OUT_OF_ORDER
        counts[base + RESYNCS] += 1
        _hold_waiting(memory, handle, math.inf)
    elif not math.isnan(last) and settings[INPUT_RATE_HZ] > 0.0:
        counts[base + LOST] += max(0, int(np.rint((stamp - last) * settings[INPUT_RATE_HZ])) - 1)
    memory[at + OUT_OF_ORDER_RUN] = 0.0
    counts[base + ACCEPTED_COUNT] += 1
    memory[at + LAST_STAMP] = stamp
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
    first, used = int(memory[buffer + FIRST_SLOT]), int(memory[buffer + SLOTS_USED])
    newest = buffer + SLOTS + SLOT * ((first + used - 1) % BUFFER_SLOTS)
    if used == 0 or memory[newest] != period:
        if used == BUFFER_SLOTS:      # a stamp far ahead: the oldest waiting sample is held early
            counts[base + LATE] += 1
            _hold_waiting(memory, handle, memory[buffer + SLOTS + SLOT * first])
            first, used = int(memory[buffer + FIRST_SLOT]), int(memory[buffer + SLOTS_USED])
        newest = buffer + SLOTS + SLOT * ((first + used) % BUFFER_SLOTS)
        memory[buffer + SLOTS_USED] = used + 1
    memory[newest] = period                       # SLOT_PERIOD
    memory[newest + SLOT_STAMP] = stamp
    rotate_into(settings[MOUNTING:MOUNTING + 2 * ROTATION_SIZE], ROTATION_SIZE * handle, wrench, memory,
                newest + SLOT_WRENCH)
    return ACCEPTED


@kernel
def _period_of(settings, memory, stamp: float) -> float:
    """The grid period (P, as in ``memory[PERIODS]``) whose interval (start + P·T, start + (P+1)·T] holds ``stamp``."""
    return np.ceil((stamp - memory[GRID_START]) / settings[PERIOD] - BOUNDARY_TOLERANCE) - 1.0   # a float: any stamp


@kernel
def newest(memory, handle: int) -> int:
    """Where in ``memory`` the wrench (frame 1) of the newest kept sample of ``handle`` is: waiting, else held."""
    buffer = BUFFER + BUFFER_STRIDE * handle
    used = int(memory[buffer + SLOTS_USED])
    if used == 0:
        return HANDLE_STRIDE * handle + HELD
    return buffer + SLOTS + SLOT * ((int(memory[buffer + FIRST_SLOT]) + used - 1) % BUFFER_SLOTS) + SLOT_WRENCH


@kernel
def _hold(settings, memory, handle: int, stamp: float, wrench) -> None:
    """Hold ``wrench`` (load-cell axes) of ``handle`` from now on, stamped ``stamp``."""
    rotate_into(settings[MOUNTING:MOUNTING + 2 * ROTATION_SIZE], ROTATION_SIZE * handle, wrench, memory,
                HANDLE_STRIDE * handle + HELD)
    memory[HANDLE_STRIDE * handle + HELD_STAMP] = stamp


@kernel
def _hold_waiting(memory, handle: int, up_to: float) -> None:
    """Hold the buffered samples of ``handle`` of the periods up to ``up_to`` in turn (the last one stays held)."""
    buffer, at = BUFFER + BUFFER_STRIDE * handle, HANDLE_STRIDE * handle
    first, used = int(memory[buffer + FIRST_SLOT]), int(memory[buffer + SLOTS_USED])
    while used > 0 and memory[buffer + SLOTS + SLOT * first] <= up_to:     # its SLOT_PERIOD
        slot = buffer + SLOTS + SLOT * first
        memory[at + HELD_STAMP] = memory[slot + SLOT_STAMP]
        for i in range(WRENCH_SIZE):  # not a slice assignment: that compiles numba's error message (~4 s)
            memory[at + HELD + i] = memory[slot + SLOT_WRENCH + i]
        first = (first + 1) % BUFFER_SLOTS
        used -= 1
    memory[buffer + FIRST_SLOT] = first
    memory[buffer + SLOTS_USED] = used


@kernel
def reset(p, settings, memory, state) -> None:
    """Initial pose at rest, caster trailing, into ``state``; forget held wrenches, stamps, buffers and the grid."""
    pose = np.empty(4)                   # not np.array of a tuple: one implementation less to compile
    for i in range(3):
        pose[i] = settings[INITIAL_POSE + i]
    pose[THETA_C] = math.pi
    integrator.initial_packed(p, pose, 0.0, 0.0, state)
    memory[:] = 0.0
    for handle in range(2):
        memory[HANDLE_STRIDE * handle + LAST_STAMP] = math.nan
        memory[HANDLE_STRIDE * handle + HELD_STAMP] = math.nan
    memory[GRID_START] = math.nan
    memory[LAST_NOW] = math.nan


@kernel
def clock(settings, memory, counts, now: float) -> tuple:
    """A tick at node time ``now`` (s): returns (periods due, the grid stamp (s, ``grid_stamp``), left
    stale, right stale (``stale`` at that stamp)); the caller then runs ``period`` that many times.

    The first tick starts the grid. A clock that jumps back is counted and returns ``TIME_RESET``
    periods due with nothing else changed: the caller then resets the state and the runner
    (``reset``) and ticks again at ``now``, which starts the grid anew (the model stays out of this
    kernel, compiled once in ``reset``). Period P is due once ``now`` ≥ its end + input_delay −
    period/2; more than ``max_catchup_ticks`` due: the older ones are skipped (counted), so lag never
    accumulates.
    """
    if not math.isnan(memory[LAST_NOW]) and now < memory[LAST_NOW]:
        counts[TIME_RESETS] += 1
        return TIME_RESET, math.nan, False, False
    memory[LAST_NOW] = now
    counts[TICKS] += 1
    if math.isnan(memory[GRID_START]):
        memory[GRID_START] = now
        for handle in range(2):
            if math.isnan(memory[HANDLE_STRIDE * handle + HELD_STAMP]):
                memory[HANDLE_STRIDE * handle + HELD_STAMP] = now
        due = 0
    else:
        period = settings[PERIOD]
        due = max(0, int(np.rint((now - settings[INPUT_DELAY] - memory[GRID_START]) / period)) - int(memory[PERIODS]))
        if due > 1:
            counts[OVERRUNS] += 1
        catchup = int(settings[MAX_CATCHUP_TICKS])
        if due > catchup:
            counts[SKIPPED_PERIODS] += due - catchup
            memory[PERIODS] += due - catchup
            due = catchup
    stamp = grid_stamp(settings, memory)
    stale_left, stale_right = stale(settings, memory, stamp)
    return due, stamp, stale_left, stale_right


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
    for i in range(WRENCH_SIZE):
        used[i] = 0.0 if stale_left else memory[HELD + i]
        used[RIGHT + i] = 0.0 if stale_right else memory[HANDLE_STRIDE + HELD + i]
    steps = integrate(p, state, used, settings[DT], int(settings[SUBSTEPS]))
    if steps < int(settings[SUBSTEPS]):
        counts[FAILED_STEPS] += 1
    counts[STEPS] += steps
    return stamp, steps, stale_left, stale_right


@kernel
def grid_stamp(settings, memory) -> float:
    """s: the end of the last period integrated or skipped (the model time of the state; the grid
    start before the first period)."""
    return memory[GRID_START] + memory[PERIODS] * settings[PERIOD]


@kernel
def stale(settings, memory, at: float) -> tuple:
    """(left, right) stale at time ``at`` (s): the held wrench stamped more than input_timeout before it."""
    return (at - memory[HELD_STAMP] > settings[INPUT_TIMEOUT],
            at - memory[HANDLE_STRIDE + HELD_STAMP] > settings[INPUT_TIMEOUT])


@kernel
def integrate(p, state, wrenches, dt: float, steps: int) -> int:
    """Advance packed ``state`` in place by ``steps`` model steps of ``dt`` s under ``wrenches``
    (WRENCHES_SIZE, frame 1); a step that fails keeps the state of before it and ends the run. Returns
    the steps done: the stepping rule of a period, which identification re-runs on a bag's tick grid."""
    done = 0
    after = np.empty(STATE_SIZE)      # never step a state into itself: kernels may assume no aliasing
    for _ in range(steps):
        if integrator.step_packed(p, state, wrenches, dt, after) != integrator.OK:
            break
        copy_into(state, after)
        done += 1
    return done
