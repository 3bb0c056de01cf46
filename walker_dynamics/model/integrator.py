"""The fixed-step integrator of the walker and its packed-state entry points, as compiled kernels.

A step of ``dt`` settles the contact configuration at its start (stick candidates from zero
crossings of the slip velocity, break-away when a sticking force exceeds (1 + breakaway_margin)·limit),
integrates Kutta's third-order Runge-Kutta step with that configuration frozen, and projects q̇ onto
the sticking constraints at the end (the constraints are nonholonomic: positions need no correction).

Three checks make the step safe at every force the runner admits:

- **its own error**: Kutta's RK3 carries the midpoint rule (second order) in its first two stages;
  their difference is a free estimate of the step's error. A step whose velocity error exceeds
  ``ERROR_RTOL``·abs(q̇) + ``ERROR_ATOL``, or would change the kinetic energy by more than
  ``ENERGY_TOLERANCE`` + ``ERROR_RTOL``·abs(ΔE) + ``ENERGY_RTOL``·E, is done as two halves (recursively,
  down to dt/2^MAX_HALVINGS); a sub-step of dt/2^MAX_HALVINGS that still fails these two checks is not
  resolved (a stiff parameter such as a huge swivel damping k, or an absurd wrench): the step diverged,
  rather than accepting a wrong sub-step whose garbage positions the contact logic would hide;
- **its contact configuration**: a sticking contact that would need more than its break-away force at
  the step's midpoint or end splits the step the same way, so it breaks away near where it must;
- **friction never does positive work**: a slipping contact whose slip speed would reverse inside the
  step is integrated only up to the (interpolated) reversal, where it sticks again; the rest of the
  step starts from there with the contacts settled anew.

States cross the kernels as tuples: q, q̇ (4), normal forces (3), contact forces, sticking flags and
friction directions (5 each, ordered as ``contacts.Contact``); packed into one array (``layout``) by ``pack``.
The forces of a configuration are ``contact_solve``'s, which contacts stick ``sticking``'s.
"""
from __future__ import annotations

import math

from walker_dynamics.kernels.jit import kernel

from .contact_solve import solve_loaded
from .contacts import limits
from .layout import DIRECTIONS, FORCES, NORMAL, Q, QD, STICKING, SUBSTEPS
from .linalg import NONE5, ZERO4, ZERO5, columns5, constrained_solve, dot4, factor4, spans_all_coordinates, with_item
from .sticking import candidates, hold, project, settle, worst_breakaway
from .terms import constants, equations, loads_at

OK = 0
"""Status of a step: done."""
BAD_INPUT = 1
"""Status of a step: a wrench, the state or dt is not finite."""
DIVERGED = 2
"""Status of a step: the result is not finite or not resolved at dt/2^MAX_HALVINGS (absurd input, a stiff
parameter or a singular system); nothing changed."""

ERROR_RTOL = 1e-3
"""relative velocity error per step above which a step is split (of max(abs(q̇) before, after))."""
ERROR_ATOL = 1e-4
"""m/s or rad/s: absolute velocity error per step above which a step is split."""
ENERGY_TOLERANCE = 1e-7
"""J: a step whose velocity error would change the kinetic energy by more (plus ERROR_RTOL of the step's
own energy change and ENERGY_RTOL of the energy) is split: a passive walker must not gain 1e-6 J a step."""
ENERGY_RTOL = 1e-8
"""relative to the kinetic energy: the energy check's share that grows with the walker's speed."""
MAX_HALVINGS = 12
"""a step is split down to dt/2^12 at most (there its error must be within bounds, or the step diverged)."""
MAX_SHORTENINGS = 6
"""secant steps at most towards a slip reversal inside one sub-step."""
MAX_RESTS = 8
"""returns to rest at most in one step, each within REST_GAP of the last, of a walker whose contacts lock
q but do not hold it (a break-away from rest takes one or two): past them it is at the stick-slip
boundary, where two configurations alternate at sub-steps of dt/2^MAX_HALVINGS and move it ~1e-14 m
each, and it stays at rest for the rest of the step."""
REST_GAP = 8
"""sub-steps of dt/2^MAX_HALVINGS: the longest time between two returns to rest counted by MAX_RESTS."""


@kernel
def acceleration_at(c, q, qd, left, right, sticking, directions) -> tuple:
    """(q̈, holds) at (q, q̇) with the contact configuration frozen (forces of the slipping ones at their
    limits); ``holds``: no sticking contact needs more than its break-away force there."""
    eq = equations(c, q, qd)
    qdd, forces, _, limit = solve_loaded(c, qd, eq, loads_at(c, eq.kinematics, left, right), sticking, directions)
    return qdd, worst_breakaway(forces, sticking, limit, 1.0 + c.breakaway_margin) < 0


@kernel
def kutta(c, q, qd, qdd, left, right, sticking, directions, h: float) -> tuple:
    """One RK3 step of length h from (q, q̇) with q̈ at the start given: (q, q̇, error ratio, velocity
    error, holds).

    The ratio is abs(RK3 − midpoint rule) over its tolerance, worst coordinate; ``holds`` is False when a
    sticking contact would need more than its break-away force at the midpoint or the end: the
    configuration frozen at the start does not hold for the whole step.
    """
    half = 0.5 * h
    q2 = (q[0] + half * qd[0], q[1] + half * qd[1], q[2] + half * qd[2], q[3] + half * qd[3])
    v2 = (qd[0] + half * qdd[0], qd[1] + half * qdd[1], qd[2] + half * qdd[2], qd[3] + half * qdd[3])
    a2, holds2 = acceleration_at(c, q2, v2, left, right, sticking, directions)
    q3 = (q[0] + h * (2.0 * v2[0] - qd[0]), q[1] + h * (2.0 * v2[1] - qd[1]),
          q[2] + h * (2.0 * v2[2] - qd[2]), q[3] + h * (2.0 * v2[3] - qd[3]))
    v3 = (qd[0] + h * (2.0 * a2[0] - qdd[0]), qd[1] + h * (2.0 * a2[1] - qdd[1]),
          qd[2] + h * (2.0 * a2[2] - qdd[2]), qd[3] + h * (2.0 * a2[3] - qdd[3]))
    a3, holds3 = acceleration_at(c, q3, v3, left, right, sticking, directions)
    w = h / 6.0
    q_new = (q[0] + w * (qd[0] + 4.0 * v2[0] + v3[0]), q[1] + w * (qd[1] + 4.0 * v2[1] + v3[1]),
             q[2] + w * (qd[2] + 4.0 * v2[2] + v3[2]), q[3] + w * (qd[3] + 4.0 * v2[3] + v3[3]))
    qd_new = (qd[0] + w * (qdd[0] + 4.0 * a2[0] + a3[0]), qd[1] + w * (qdd[1] + 4.0 * a2[1] + a3[1]),
              qd[2] + w * (qdd[2] + 4.0 * a2[2] + a3[2]), qd[3] + w * (qdd[3] + 4.0 * a2[3] + a3[3]))
    ratio = 0.0
    error = (w * (qdd[0] - 2.0 * a2[0] + a3[0]), w * (qdd[1] - 2.0 * a2[1] + a3[1]),
             w * (qdd[2] - 2.0 * a2[2] + a3[2]), w * (qdd[3] - 2.0 * a2[3] + a3[3]))
    for i in range(4):
        bound = ERROR_ATOL + ERROR_RTOL * max(abs(qd[i]), abs(qd_new[i]))
        ratio = max(ratio, abs(error[i]) / bound)
    return q_new, qd_new, ratio, error, holds2 and holds3


@kernel
def reversal(t_start, qd_start, t_end, qd_end, sticking, directions) -> tuple:
    """(fraction, contact): where in the step the first slipping contact's slip speed reverses (1, −1: none).

    A slip that ends along its friction force (friction would do positive work) reversed inside the
    step: where, interpolated linearly between the slip speeds at the step's start and end; at once
    (fraction 0) for a contact that just broke away with no slip and slips the wrong way.
    """
    first, contact = 1.0, -1
    for i in range(5):
        if sticking[i] or directions[i] == 0.0:
            continue
        before = dot4(t_start.rows[i], qd_start)
        after = dot4(t_end.rows[i], qd_end)
        if after * directions[i] > 0.0:                   # friction would now push along the slip
            fraction = before / (before - after) if before * directions[i] < 0.0 else 0.0
            if fraction < first:
                first, contact = fraction, i
    return first, contact


@kernel
def advance(c, q, qd, was_sticking, was_direction, left, right, dt: float) -> tuple:
    """The state dt later: (q, q̇, normal forces, contact forces, sticking, directions, substeps).

    substeps is −1 when a sub-step of dt/2^MAX_HALVINGS still fails the error or energy check: the
    step is not resolved (the other numbers are those of the last accepted sub-step; do not use them).

    The normal and contact forces are those of the step's start (of its first sub-step); the flags
    and directions, the contact memory of the next step, those of the configuration it ended in.
    """
    done = 0.0
    h = dt
    h_min = dt / 2.0 ** MAX_HALVINGS
    must_stick = NONE5
    reversing = -1                                       # the contact whose reversal shortened this sub-step
    shortenings = 0
    substeps = 0
    normal, forces, sticking, directions = (0.0, 0.0, 0.0), ZERO5, NONE5, ZERO5
    rests, rest_done = 0, -dt                            # returns to rest that did not hold, and the last one
    while True:
        h = min(h, dt - done)
        eq = equations(c, q, qd)
        load = loads_at(c, eq.kinematics, left, right)
        limit = limits(c.mu, c.mu_n, load.normal)
        sticking, directions = candidates(c, was_sticking, was_direction, must_stick, eq.rows, qd, limit)
        v = qd
        newly = False
        for i in range(5):
            newly = newly or (sticking[i] and not was_sticking[i])
        if newly:
            v = project(c, eq, sticking, v)
            eq = equations(c, q, v)
        if v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0 and v[3] == 0.0 and spans_all_coordinates(eq.rows, sticking):
            held, held_forces = hold(c, eq, load.handle, limit, sticking)
            if held:                                   # statically held: exactly at rest, no creep
                if substeps == 0:
                    return q, v, load.normal, held_forces, sticking, ZERO5, 1
                return q, v, normal, forces, sticking, ZERO5, substeps + 1
            if done > rest_done:                       # a sub-step's start, not a retry of a shorter one
                rests = rests + 1 if done - rest_done <= REST_GAP * h_min else 1
                rest_done = done
            if rests > MAX_RESTS:                      # the stick-slip boundary: it stays where it is
                return q, v, normal, forces, sticking, ZERO5, substeps + 1
        qdd, step_forces, sticking, directions, step_normal = settle(c, eq, load, v, sticking, directions)
        q_new, v_new, error, velocity_error, holds = kutta(c, q, v, qdd, left, right, sticking, directions, h)
        eq_new = equations(c, q_new, v_new)
        energy_error, energy, energy_before = 0.0, 0.0, 0.0   # q̇ᵀ·M·δq̇: what the velocity error does to E, J
        for i in range(4):
            energy_error += v_new[i] * dot4(eq_new.mass[i], velocity_error)
            energy += 0.5 * v_new[i] * dot4(eq_new.mass[i], v_new)
            energy_before += 0.5 * v[i] * dot4(eq.mass[i], v)
        energy_bound = ENERGY_TOLERANCE + ERROR_RTOL * abs(energy - energy_before) + ENERGY_RTOL * energy
        resolved = error <= 1.0 and abs(energy_error) <= energy_bound
        if not (resolved and holds) and h > h_min:
            h *= 0.5                                    # too coarse (or not finite): halve and retry
            reversing = -1
            shortenings = 0
            continue
        if not resolved:                                # wrong even at h_min: never accept it
            return q, qd, normal, forces, sticking, directions, -1
        fraction, contact = reversal(eq, v, eq_new, v_new, sticking, directions)
        if contact >= 0 and h > h_min and (reversing < 0 or contact == reversing) and shortenings < MAX_SHORTENINGS:
            h = max(h * fraction, h_min)   # stop where the slip reverses (secant steps from the late side)
            reversing = contact
            shortenings += 1
            continue
        for i in range(5):
            if sticking[i]:
                v_new = project(c, eq_new, sticking, v_new)
                break
        if substeps == 0:
            normal, forces = step_normal, step_forces
        substeps += 1
        done += h
        q, qd = q_new, v_new
        was_sticking, was_direction = sticking, directions
        must_stick = with_item(NONE5, reversing, True) if reversing >= 0 else NONE5
        reversing = -1
        shortenings = 0
        if dt - done <= 1e-9 * dt or not math.isfinite(q[0] + q[1] + q[2] + q[3] + qd[0] + qd[1] + qd[2] + qd[3]):
            return q, qd, normal, forces, sticking, directions, substeps
        h = 2.0 * h


@kernel
def step_packed(p, state, wrenches, dt: float, out) -> int:
    """One step of the packed ``state`` (``layout.STATE_SIZE``) into ``out`` under wrenches (left 0:6, right 6:12).

    ``p`` is ``terms.Constants.array(params)``. Returns OK, BAD_INPUT or DIVERGED (``out`` untouched
    unless OK). ``out`` must not be ``state``: compiled array arguments do not alias.
    """
    return step_wrenches(p, state, (wrenches[0], wrenches[1], wrenches[2], wrenches[3], wrenches[4], wrenches[5]),
                         (wrenches[6], wrenches[7], wrenches[8], wrenches[9], wrenches[10], wrenches[11]), dt, out)


@kernel
def step_pair(p, state, left, right, dt: float, out) -> int:
    """``step_packed`` with the two wrenches as separate 6-arrays (``WalkerModel.step``: no copy in Python);
    BAD_INPUT also when a wrench does not hold 6 values or dt is not > 0."""
    if len(left) != 6 or len(right) != 6 or not dt > 0.0:
        return BAD_INPUT
    return step_wrenches(p, state, (left[0], left[1], left[2], left[3], left[4], left[5]),
                         (right[0], right[1], right[2], right[3], right[4], right[5]), dt, out)


@kernel
def step_wrenches(p, state, left, right, dt: float, out) -> int:
    """``step_packed`` with the wrenches as two 6-tuples (no array made per step)."""
    total = dt
    for i in range(6):
        total += left[i]
    for i in range(6):
        total += right[i]
    for i in range(4):
        total += state[Q + i]
    for i in range(4):
        total += state[QD + i]
    if not math.isfinite(total):          # NaN and ±Inf propagate through the sum (or it overflows)
        return BAD_INPUT
    c = constants(p)
    q = (state[Q], state[Q + 1], state[Q + 2], state[Q + 3])
    qd = (state[QD], state[QD + 1], state[QD + 2], state[QD + 3])
    was_sticking = (state[STICKING] != 0.0, state[STICKING + 1] != 0.0, state[STICKING + 2] != 0.0,
                    state[STICKING + 3] != 0.0, state[STICKING + 4] != 0.0)
    was_direction = (state[DIRECTIONS], state[DIRECTIONS + 1], state[DIRECTIONS + 2], state[DIRECTIONS + 3],
                     state[DIRECTIONS + 4])
    q, qd, normal, forces, sticking, directions, substeps = advance(c, q, qd, was_sticking, was_direction,
                                                                    left, right, dt)
    check = 0.0 if substeps > 0 else math.nan
    for i in range(4):
        check += q[i] + qd[i]
    for i in range(5):
        check += forces[i]
    if not math.isfinite(check):
        return DIVERGED
    pack(q, qd, normal, forces, sticking, directions, out)
    out[SUBSTEPS] = substeps
    return OK


@kernel
def pack(q, qd, normal, forces, sticking, directions, out) -> None:
    """Write a state into ``out`` (STATE_SIZE floats, ``layout``; all but SUBSTEPS)."""
    for i in range(4):
        out[Q + i] = q[i]
        out[QD + i] = qd[i]
    for i in range(3):
        out[NORMAL + i] = normal[i]
    for i in range(5):
        out[FORCES + i] = forces[i]
        out[STICKING + i] = 1.0 if sticking[i] else 0.0
        out[DIRECTIONS + i] = directions[i]


@kernel
def initial_packed(p, q, speed: float, yaw_rate: float, out) -> None:
    """A consistent packed state at pose q (4) with no hands on the walker, rolling at ``speed`` (m/s,
    forward) and ``yaw_rate`` (rad/s) with the caster swivel rate the rolling constraints demand."""
    c = constants(p)
    pose = (q[0], q[1], q[2], q[3])
    sw, cw = math.sin(pose[2]), math.cos(pose[2])
    qd = (-sw * speed, cw * speed, yaw_rate, swivel_rate(c, pose[3], speed, yaw_rate))
    zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    eq = equations(c, pose, qd)
    load = loads_at(c, eq.kinematics, zero, zero)       # = loads(c, pose, ...), as a step calls it (one compile)
    limit = limits(c.mu, c.mu_n, load.normal)
    sticking, directions = candidates(c, NONE5, ZERO5, NONE5, eq.rows, qd, limit)
    _, forces, normal, _ = solve_loaded(c, qd, eq, load, sticking, directions)
    pack(pose, qd, normal, forces, sticking, directions, out)
    out[SUBSTEPS] = 0.0


@kernel
def swivel_rate(c, theta_c: float, speed: float, yaw_rate: float) -> float:
    """rad/s: the caster swivel rate that keeps the caster rolling without sliding sideways when the rear
    axle rolls at ``speed`` (m/s, forward, no sideways slip) and turns at ``yaw_rate`` (rad/s), caster at
    ``theta_c`` (rad); linear in (speed, yaw_rate)."""
    arm = c.x_c * math.sin(theta_c) + c.y_c * math.cos(theta_c) + c.L_c
    return (speed * math.sin(theta_c) + yaw_rate * arm) / c.L_c


@kernel
def lateral_friction_rate(c, state) -> tuple:
    """(slip, ∂q̈/∂mu_n) of a packed state: the fastest slip speed of its sliding lateral contacts (m/s; 0 when
    none slides) and how q̈ (m/s², rad/s²) changes per unit mu_n, as its contact configuration responds to their
    forces mu_n·N·direction (N2 + N3 at the rear axle, N1 at the caster) with the normal forces held."""
    q = (state[Q], state[Q + 1], state[Q + 2], state[Q + 3])
    qd = (state[QD], state[QD + 1], state[QD + 2], state[QD + 3])
    eq = equations(c, q, qd)
    sticking = (state[STICKING] != 0.0, state[STICKING + 1] != 0.0, state[STICKING + 2] != 0.0,
                state[STICKING + 3] != 0.0, state[STICKING + 4] != 0.0)
    n1, n2, n3 = max(state[NORMAL], 0.0), max(state[NORMAL + 1], 0.0), max(state[NORMAL + 2], 0.0)
    slip, r0, r1, r2, r3 = 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(2):                  # REAR_LATERAL, CASTER_LATERAL
        force = state[DIRECTIONS + i] * (n2 + n3 if i == 0 else n1)
        if sticking[i] or force == 0.0:
            continue
        row = eq.rows[i]
        slip = max(slip, abs(dot4(row, qd)))
        r0, r1, r2, r3 = r0 + force * row[0], r1 + force * row[1], r2 + force * row[2], r3 + force * row[3]
    if slip == 0.0:
        return 0.0, ZERO4
    mass_factor = factor4(eq.mass)
    rate, _ = constrained_solve(mass_factor, columns5(mass_factor, eq.rows, sticking), (r0, r1, r2, r3), eq.rows,
                                sticking, ZERO5, c.regularization)
    return slip, rate


@kernel
def constraint_residual(p, state) -> float:
    """max abs(a_i·q̇) over the sticking contacts of a packed state, m/s (0 when none sticks)."""
    c = constants(p)
    q = (state[Q], state[Q + 1], state[Q + 2], state[Q + 3])
    qd = (state[QD], state[QD + 1], state[QD + 2], state[QD + 3])
    rows = equations(c, q, qd).rows
    worst = 0.0
    for i in range(5):
        if state[STICKING + i] != 0.0:
            worst = max(worst, abs(dot4(rows[i], qd)))
    return worst
