"""The fixed-step integrator and the contact rules of the walker, as compiled kernels.

A step of ``dt`` settles the contact configuration at its start (stick candidates from zero
crossings of the slip velocity, break-away when a sticking force exceeds (1 + breakaway_margin)·limit),
integrates Kutta's third-order Runge-Kutta step with that configuration frozen, and projects q̇ onto
the sticking constraints at the end (the constraints are nonholonomic: positions need no correction).

Three checks make the step safe at every force the runner admits:

- **its own error**: Kutta's RK3 carries the midpoint rule (second order) in its first two stages;
  their difference is a free estimate of the step's error. A step whose velocity error exceeds
  ``ERROR_RTOL``·|q̇| + ``ERROR_ATOL``, or would change the kinetic energy by more than
  ``ENERGY_TOLERANCE`` + ``ERROR_RTOL``·|ΔE| + ``ENERGY_RTOL``·E, is done as two halves (recursively,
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
"""
from __future__ import annotations

import math

from .contacts import limits, wheel_friction
from .jit import kernel
from .layout import DIRECTIONS, FORCES, NORMAL, Q, QD, STICKING, SUBSTEPS
from .linalg import columns5, constrained_solve, constrained_solve3, dot4, factor4, project_velocity
from .terms import constants, equations, inertia_moments, loads, loads_at, transfer_columns

OK = 0
"""Status of a step: done."""
BAD_INPUT = 1
"""Status of a step: a wrench, the state or dt is not finite."""
DIVERGED = 2
"""Status of a step: the result is not finite or not resolved at dt/2^MAX_HALVINGS (absurd input, a stiff
parameter or a singular system); nothing changed."""

ERROR_RTOL = 1e-3
"""relative velocity error per step above which a step is split (of max(|q̇| before, after))."""
ERROR_ATOL = 1e-4
"""m/s or rad/s: absolute velocity error per step above which a step is split."""
ENERGY_TOLERANCE = 1e-7
"""J: a step whose velocity error would change the kinetic energy by more (plus ERROR_RTOL of the step's
own energy change and ENERGY_RTOL of the energy) is split: a passive walker must not gain 1e-6 J a step."""
ENERGY_RTOL = 1e-8
"""relative to the kinetic energy: the energy check's share that grows with the walker's speed."""
MAX_HALVINGS = 12
"""a step is split down to dt/2^12 at most (there its error must be within bounds, or the step diverged)."""
DET_MIN = 0.05
"""det(I − G) of the load transfer's friction feedback (``coupled``) at or below which the walker has no
planar state: the normal forces would amplify their own friction by 1/DET_MIN or more (it tips)."""
MAX_SHORTENINGS = 6
"""secant steps at most towards a slip reversal inside one sub-step."""

_NONE5 = (False, False, False, False, False)
_ZERO5 = (0.0, 0.0, 0.0, 0.0, 0.0)
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


@kernel
def sign(value: float) -> float:
    """+1, −1 or 0."""
    return 1.0 if value > 0.0 else (-1.0 if value < 0.0 else 0.0)


@kernel
def with_item(values, i: int, value):
    """The 5-tuple ``values`` with item i replaced by ``value``."""
    return (value if i == 0 else values[0], value if i == 1 else values[1], value if i == 2 else values[2],
            value if i == 3 else values[3], value if i == 4 else values[4])


@kernel
def spans_all_coordinates(rows, active, tolerance: float = 1e-9) -> bool:
    """True when the active rows (contact constraints) have rank 4, i.e. they forbid every motion."""
    count = 0
    for i in range(5):
        if active[i]:
            count += 1
    if count < 4:
        return False
    b0 = b1 = b2 = b3 = _ZERO4
    rank = 0
    for i in range(5):
        if not active[i]:
            continue
        v = rows[i]
        scale = math.sqrt(dot4(v, v))
        for j in range(rank):
            b = b0 if j == 0 else (b1 if j == 1 else (b2 if j == 2 else b3))
            d = dot4(v, b)
            v = (v[0] - d * b[0], v[1] - d * b[1], v[2] - d * b[2], v[3] - d * b[3])
        norm = math.sqrt(dot4(v, v))
        if norm > tolerance * scale:
            unit = (v[0] / norm, v[1] / norm, v[2] / norm, v[3] / norm)
            if rank == 0:
                b0 = unit
            elif rank == 1:
                b1 = unit
            elif rank == 2:
                b2 = unit
            else:
                b3 = unit
            rank += 1
    return rank == 4


@kernel
def applied(c, eq, handle, qd, sticking, slip_forces) -> tuple:
    """Q: handle loads, swivel damping and the known forces of the slipping contacts, N / N·m."""
    return accumulated(damped(c, handle, qd), eq.rows, sticking, slip_forces)


@kernel
def damped(c, handle, qd) -> tuple:
    """The handle loads with the swivel damping −k·θ̇_c added, N / N·m (Q without the contacts)."""
    return (handle[0], handle[1], handle[2], handle[3] - c.k * qd[3])


@kernel
def accumulated(start, rows, sticking, slip_forces) -> tuple:
    """``start`` (4) plus the generalized force of the slipping contacts' forces ``slip_forces``, N / N·m."""
    r0, r1, r2, r3 = start
    for i in range(5):
        f = slip_forces[i]
        if not sticking[i] and f != 0.0:
            row = rows[i]
            r0 += f * row[0]
            r1 += f * row[1]
            r2 += f * row[2]
            r3 += f * row[3]
    return (r0, r1, r2, r3)


@kernel
def accumulated3(start, rows, sticking, slip_forces, slip_forces_x, slip_forces_y) -> tuple:
    """(``accumulated`` of ``start`` and ``slip_forces``, those of zero and ``slip_forces_x``,
    ``slip_forces_y``) in one pass over the rows (the three right-hand sides of ``coupled``; the same sums
    in the same order)."""
    r0, r1, r2, r3 = start
    x0 = x1 = x2 = x3 = y0 = y1 = y2 = y3 = 0.0
    for i in range(5):
        if sticking[i]:
            continue
        row = rows[i]
        f, fx, fy = slip_forces[i], slip_forces_x[i], slip_forces_y[i]
        if f != 0.0:
            r0 += f * row[0]
            r1 += f * row[1]
            r2 += f * row[2]
            r3 += f * row[3]
        if fx != 0.0:
            x0 += fx * row[0]
            x1 += fx * row[1]
            x2 += fx * row[2]
            x3 += fx * row[3]
        if fy != 0.0:
            y0 += fy * row[0]
            y1 += fy * row[1]
            y2 += fy * row[2]
            y3 += fy * row[3]
    return (r0, r1, r2, r3), (x0, x1, x2, x3), (y0, y1, y2, y3)


@kernel
def solve(c, eq, handle, qd, sticking, slip_forces) -> tuple:
    """(q̈, five contact forces) with the sticking contacts as constraints, the others at ``slip_forces``."""
    mass_factor = factor4(eq.mass)
    return factored(c, eq, mass_factor, columns5(mass_factor, eq.rows, sticking), handle, qd, sticking, slip_forces)


@kernel
def factored(c, eq, mass_factor, columns, handle, qd, sticking, slip_forces) -> tuple:
    """``solve`` with M factored and the columns M⁻¹·aᵢ of the sticking rows given (linalg.columns5)."""
    r0, r1, r2, r3 = applied(c, eq, handle, qd, sticking, slip_forces)
    cp = eq.coupling
    rhs = (r0 - cp[0], r1 - cp[1], r2 - cp[2], r3 - cp[3])
    rd = eq.rows_dot_qd
    targets = (-rd[0], -rd[1], -rd[2], -rd[3], -rd[4])
    qdd, multipliers = constrained_solve(mass_factor, columns, rhs, eq.rows, sticking, targets, c.regularization)
    forces = (multipliers[0] if sticking[0] else slip_forces[0], multipliers[1] if sticking[1] else slip_forces[1],
              multipliers[2] if sticking[2] else slip_forces[2], multipliers[3] if sticking[3] else slip_forces[3],
              multipliers[4] if sticking[4] else slip_forces[4])
    return qdd, forces


@kernel
def slip_forces_of(limit, directions) -> tuple:
    """The friction force of every contact that slips: limit · direction (N)."""
    return (limit[0] * directions[0], limit[1] * directions[1], limit[2] * directions[2],
            limit[3] * directions[3], limit[4] * directions[4])


@kernel
def solve_loaded(c, qd, eq, load, sticking, directions) -> tuple:
    """(q̈, contact forces, normal forces, limits): ``solve`` with the slipping contacts at the friction
    limits of normal forces that agree with the accelerations exactly.

    Without load transfer (z1 = z2 = 0) the normal forces are the quasi-static ones of ``load``: one
    solve. With it, N is affine in q̈ (``terms.inertia_moments``) and q̈ affine in N (the friction
    limits of the wheels on the ground): ``coupled`` solves both at once. A wheel whose N comes out
    <= 0 is lifted and carries no friction: it is dropped and the rest solved again; wheels are only
    ever dropped, so this ends after four solves at most (``test_model_exact_transfer.py``).
    """
    qdd, forces, normal, _ = loaded(c, qd, eq, load, sticking, directions)
    return qdd, forces, normal, limits(c.mu, c.mu_n, normal)


@kernel
def loaded(c, qd, eq, load, sticking, directions) -> tuple:
    """(q̈, contact forces, normal forces, planar) of ``solve_loaded``; ``planar``: see ``transfer_solve``."""
    normal = load.normal
    mass_factor = factor4(eq.mass)
    columns = columns5(mass_factor, eq.rows, sticking)
    if c.z1 == 0.0 and c.z2 == 0.0:
        limit = limits(c.mu, c.mu_n, normal)
        slipping = slip_forces_of(limit, directions)
        qdd, forces = factored(c, eq, mass_factor, columns, load.handle, qd, sticking, slipping)
        return qdd, forces, normal, True
    return transfer_solve(c, eq, mass_factor, columns, load, qd, sticking, directions)


@kernel
def transfer_solve(c, eq, mass_factor, columns, load, qd, sticking, directions) -> tuple:
    """(q̈, forces, normal forces, planar) of ``solve_loaded`` with load transfer, by an active set of the
    wheels on the ground (each round drops the wheels whose N came out <= 0; at most four solves).

    ``planar`` is False where no consistent planar state exists: the walker tips. That is where the
    transfer's own friction feedback has a gain near or above 1 (det(I − G) <= DET_MIN), or where a
    dropped wheel, without friction, would press on the ground again. Then q̈ and the forces are
    those of the friction of the loads before the walker's own acceleration (N at q̈ = 0, clamped at
    0), N the loads of that q̈, with the wheel that lifted first (the least loaded one if the gain
    was too high already) at N = 0: the state is flagged lifted, and every number stays bounded.
    """
    kinematics, rows, cp, rd = eq.kinematics, eq.rows, eq.coupling, eq.rows_dot_qd
    start, targets = damped(c, load.handle, qd), (-rd[0], -rd[1], -rd[2], -rd[3], -rd[4])
    kx, ky, k0x, k0y = inertia_moments(c, kinematics)
    ux, uy = transfer_columns(c, kinematics)                      # N per N·m of each inertial moment
    normal = load.normal
    base = (normal[0] + ux[0] * k0x + uy[0] * k0y, normal[1] + ux[1] * k0x + uy[1] * k0y,
            normal[2] + ux[2] * k0x + uy[2] * k0y)               # N at q̈ = 0, N
    on = (True, True, True)
    lifting = -1
    for _ in range(4):                                  # the set shrinks every round: four solves at most
        qdd, forces, normal, det = coupled(c.mu, c.mu_n, c.regularization, rows, cp, targets, start, mass_factor,
                                           columns, sticking, directions, kx, ky, base, ux, uy, on)
        kept = (on[0] and normal[0] > 0.0, on[1] and normal[1] > 0.0, on[2] and normal[2] > 0.0)
        if not det > DET_MIN or kept == on:
            break
        if lifting < 0:
            lifting = 0 if not kept[0] else (1 if not kept[1] else 2)
        on = kept
    planar = det > DET_MIN and kept == on
    for j in range(3):
        planar = planar and (on[j] or not normal[j] > 0.0)
    if planar:
        return qdd, forces, normal, True
    if lifting < 0:
        lifting = 0 if base[0] <= min(base[1], base[2]) else (1 if base[1] <= base[2] else 2)
    clamped = (base[0] > 0.0, base[1] > 0.0, base[2] > 0.0)
    qdd, forces, _, _ = coupled(c.mu, c.mu_n, c.regularization, rows, cp, targets, start, mass_factor, columns,
                                sticking, directions, _ZERO4, _ZERO4, base, ux, uy, clamped)
    mx, my = dot4(kx, qdd), dot4(ky, qdd)
    normal = (base[0] + ux[0] * mx + uy[0] * my, base[1] + ux[1] * mx + uy[1] * my, base[2] + ux[2] * mx + uy[2] * my)
    normal = (0.0 if lifting == 0 else normal[0], 0.0 if lifting == 1 else normal[1],
              0.0 if lifting == 2 else normal[2])
    return qdd, forces, normal, False


@kernel
def wheel_limits(mu: float, mu_n: float, normal, on) -> tuple:
    """The friction limits (N) with only the wheels ``on`` carrying friction, linear in ``normal``."""
    return wheel_friction(mu, mu_n, normal[0] if on[0] else 0.0, normal[1] if on[1] else 0.0,
                          normal[2] if on[2] else 0.0)


@kernel
def coupled(mu: float, mu_n: float, regularization: float, rows, cp, targets, start, mass_factor, columns, sticking,
            directions, kx, ky, base, ux, uy, on) -> tuple:
    """(q̈, forces, normal forces, det): the KKT system and N = base + ux·δx + uy·δy, δ = (kx·q̈, ky·q̈),
    solved together with the wheels ``on`` carrying friction (linear in N).

    ``rows``, ``cp`` (C) and ``targets`` (−ȧᵢ·q̇) are those of ``terms.Terms``, ``start`` the handle loads
    with the swivel damping (``damped``); the arguments are only what it reads (a compiled call copies
    every value it is passed).

    q̈ = x0 + Yx·δx + Yy·δy (x0: friction at ``base``; Y: the KKT response to the friction that a unit
    moment adds), so (I − G)·δ = (kx·x0, ky·x0) with G = [kx; ky]·[Yx Yy]: one 2×2 solve, three
    right-hand sides of one factored system. det = det(I − G) (1 without feedback)."""
    (r0, r1, r2, r3), bx, by = accumulated3(start, rows, sticking,
                                            slip_forces_of(wheel_limits(mu, mu_n, base, on), directions),
                                            slip_forces_of(wheel_limits(mu, mu_n, ux, on), directions),
                                            slip_forces_of(wheel_limits(mu, mu_n, uy, on), directions))
    x0, f0, yx, lx, yy, ly = constrained_solve3(mass_factor, columns, (r0 - cp[0], r1 - cp[1], r2 - cp[2], r3 - cp[3]),
                                                bx, by, rows, sticking, targets, regularization)
    a00, a01 = 1.0 - dot4(kx, yx), -dot4(kx, yy)
    a10, a11 = -dot4(ky, yx), 1.0 - dot4(ky, yy)
    det = a00 * a11 - a01 * a10
    e0, e1 = dot4(kx, x0), dot4(ky, x0)
    inverse = 1.0 / det
    dx, dy = (a11 * e0 - a01 * e1) * inverse, (a00 * e1 - a10 * e0) * inverse
    qdd = (x0[0] + dx * yx[0] + dy * yy[0], x0[1] + dx * yx[1] + dy * yy[1],
           x0[2] + dx * yx[2] + dy * yy[2], x0[3] + dx * yx[3] + dy * yy[3])
    normal = (base[0] + dx * ux[0] + dy * uy[0], base[1] + dx * ux[1] + dy * uy[1], base[2] + dx * ux[2] + dy * uy[2])
    slid = slip_forces_of(wheel_limits(mu, mu_n, normal, on), directions)
    forces = (f0[0] + dx * lx[0] + dy * ly[0] if sticking[0] else slid[0],
              f0[1] + dx * lx[1] + dy * ly[1] if sticking[1] else slid[1],
              f0[2] + dx * lx[2] + dy * ly[2] if sticking[2] else slid[2],
              f0[3] + dx * lx[3] + dy * ly[3] if sticking[3] else slid[3],
              f0[4] + dx * lx[4] + dy * ly[4] if sticking[4] else slid[4])
    return qdd, forces, normal, det


@kernel
def project(c, eq, sticking, qd) -> tuple:
    """q̇ minus its M-orthogonal component that violates the sticking constraints (0 if they lock all)."""
    if spans_all_coordinates(eq.rows, sticking):
        return _ZERO4
    return project_velocity(factor4(eq.mass), eq.rows, sticking, qd, c.regularization)


@kernel
def candidates(c, was_sticking, was_direction, must_stick, rows, qd, limit) -> tuple:
    """Which contacts try to stick this step, and the force direction of the others.

    ``was_sticking`` and ``was_direction`` are the contact memory of the previous state; a contact
    with no memory (direction 0) sticks when it is slower than ``stick_velocity``; ``must_stick``
    marks contacts whose slip just reversed (the integrator stopped there).
    """
    sticking, directions = _NONE5, _ZERO5
    for i in range(5):
        if limit[i] <= 0.0:
            continue
        speed = dot4(rows[i], qd)
        previous = was_direction[i]
        if was_sticking[i] or must_stick[i]:
            sticking = with_item(sticking, i, True)
        elif previous == 0.0:
            if abs(speed) <= c.stick_velocity:
                sticking = with_item(sticking, i, True)
            else:
                directions = with_item(directions, i, -sign(speed))
        elif sign(speed) != -previous:
            sticking = with_item(sticking, i, True)       # the slip speed reached or crossed zero
        else:
            directions = with_item(directions, i, previous)
    return sticking, directions


@kernel
def worst_breakaway(forces, sticking, limit, margin: float) -> int:
    """The sticking contact whose force exceeds margin·limit by the largest ratio, or −1."""
    worst, ratio = -1, margin
    for i in range(5):
        if sticking[i] and abs(forces[i]) > ratio * limit[i]:
            worst, ratio = i, abs(forces[i]) / limit[i]
    return worst


@kernel
def settle(c, eq, load, qd, sticking, directions) -> tuple:
    """Release sticking contacts that need more than their break-away force, worst first.

    Returns (q̈, forces, sticking, directions, normal forces) of the settled configuration.
    """
    margin = 1.0 + c.breakaway_margin
    while True:
        qdd, forces, normal, limit = solve_loaded(c, qd, eq, load, sticking, directions)
        worst = worst_breakaway(forces, sticking, limit, margin)
        if worst < 0:
            return qdd, forces, sticking, directions, normal
        sticking = with_item(sticking, worst, False)
        directions = with_item(directions, worst, sign(forces[worst]))


@kernel
def hold(c, eq, handle, limit, sticking) -> tuple:
    """(held, forces): contact forces within the limits that keep a walker at rest, if there are any.

    At rest, the sticking contacts may be statically indeterminate (five contacts, four
    coordinates). Contacts over their break-away force are clamped to their limit one by one,
    worst first; while the others still lock every coordinate, the walker does not move.
    """
    margin = 1.0 + c.breakaway_margin
    clamped = _ZERO5
    active = sticking
    while True:
        _, forces = solve(c, eq, handle, _ZERO4, active, clamped)
        worst = worst_breakaway(forces, active, limit, margin)
        if worst < 0:
            return True, forces
        active = with_item(active, worst, False)
        clamped = with_item(clamped, worst, limit[worst] * sign(forces[worst]))
        if not spans_all_coordinates(eq.rows, active):
            return False, forces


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

    The ratio is |RK3 − midpoint rule| over its tolerance, worst coordinate; ``holds`` is False when a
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
    must_stick = _NONE5
    reversing = -1                                       # the contact whose reversal shortened this sub-step
    shortenings = 0
    substeps = 0
    normal, forces, sticking, directions = (0.0, 0.0, 0.0), _ZERO5, _NONE5, _ZERO5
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
                    return q, v, load.normal, held_forces, sticking, _ZERO5, 1
                return q, v, normal, forces, sticking, _ZERO5, substeps + 1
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
        must_stick = with_item(_NONE5, reversing, True) if reversing >= 0 else _NONE5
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
    """``step_packed`` with the two wrenches as separate 6-arrays (``WalkerModel.step``: no copy in Python)."""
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
    arm = c.x_c * math.sin(pose[3]) + c.y_c * math.cos(pose[3]) + c.L_c
    qd = (-sw * speed, cw * speed, yaw_rate, (speed * math.sin(pose[3]) + yaw_rate * arm) / c.L_c)
    zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    load = loads(c, pose, zero, zero)
    limit = limits(c.mu, c.mu_n, load.normal)
    eq = equations(c, pose, qd)
    sticking, directions = candidates(c, _NONE5, _ZERO5, _NONE5, eq.rows, qd, limit)
    _, forces, normal, _ = solve_loaded(c, qd, eq, load, sticking, directions)
    pack(pose, qd, normal, forces, sticking, directions, out)
    out[SUBSTEPS] = 0.0


@kernel
def constraint_residual(p, state) -> float:
    """max |a_i·q̇| over the sticking contacts of a packed state, m/s (0 when none sticks)."""
    c = constants(p)
    q = (state[Q], state[Q + 1], state[Q + 2], state[Q + 3])
    qd = (state[QD], state[QD + 1], state[QD + 2], state[QD + 3])
    rows = equations(c, q, qd).rows
    worst = 0.0
    for i in range(5):
        if state[STICKING + i] != 0.0:
            worst = max(worst, abs(dot4(rows[i], qd)))
    return worst
