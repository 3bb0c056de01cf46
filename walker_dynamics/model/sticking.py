"""Which contacts stick, as compiled kernels: the stick candidates of a step, break-away, holding a
walker at rest, and the projection of q̇ onto the sticking constraints.

A contact with no slip (or whose slip reversed) tries to stick; a sticking contact whose force
exceeds (1 + breakaway_margin)·limit breaks away, worst first (``settle``). At rest five contacts
may be statically indeterminate on four coordinates: ``hold`` clamps the overloaded ones at their
limits while the others still lock every coordinate. Forces in N; rows of ``terms.Terms``.
"""
from __future__ import annotations

from walker_dynamics.kernels.jit import kernel

from .contact_solve import solve, solve_loaded
from .linalg import NONE5, ZERO4, ZERO5, dot4, factor4, project_velocity, sign, spans_all_coordinates, with_item


@kernel
def project(c, eq, sticking, qd) -> tuple:
    """q̇ minus its M-orthogonal component that violates the sticking constraints (0 if they lock all)."""
    if spans_all_coordinates(eq.rows, sticking):
        return ZERO4
    return project_velocity(factor4(eq.mass), eq.rows, sticking, qd, c.regularization)


@kernel
def candidates(c, was_sticking, was_direction, must_stick, rows, qd, limit) -> tuple:
    """Which contacts try to stick this step, and the force direction of the others.

    ``was_sticking`` and ``was_direction`` are the contact memory of the previous state; a contact
    with no memory (direction 0) sticks when it is slower than ``stick_velocity``; ``must_stick``
    marks contacts whose slip just reversed (the integrator stopped there).
    """
    sticking, directions = NONE5, ZERO5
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
    clamped = ZERO5
    active = sticking
    while True:
        _, forces = solve(c, eq, handle, ZERO4, active, clamped)
        worst = worst_breakaway(forces, active, limit, margin)
        if worst < 0:
            return True, forces
        active = with_item(active, worst, False)
        clamped = with_item(clamped, worst, limit[worst] * sign(forces[worst]))
        if not spans_all_coordinates(eq.rows, active):
            return False, forces
