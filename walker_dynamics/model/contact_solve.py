"""The accelerations and contact forces of one contact configuration, as compiled kernels.

With the configuration given (which contacts stick, the friction direction of the others), q̈ and
the contact forces solve one KKT system: a sticking contact i is the constraint a_i·q̈ = −ȧ_i·q̇ whose
force is its multiplier, a slipping one has the known force limit_i·direction_i. The friction
limits depend on the normal forces; with load transfer (z1, z2 > 0) those depend on q̈ in turn, and
``transfer_solve`` solves both together (``coupled``: one 2×2 system on top of the KKT system),
dropping the wheels that lift. Forces in N, N·m; rows and terms of ``terms.Terms``.
"""
from __future__ import annotations

from walker_dynamics.kernels.jit import kernel

from .contacts import limits, wheel_friction
from .linalg import ZERO4, columns5, constrained_solve, constrained_solve3, dot4, factor4
from .terms import inertia_moments, transfer_columns

DET_MIN = 0.05
"""det(I − G) of the load transfer's friction feedback (``coupled``) at or below which the walker has no
planar state: the normal forces would amplify their own friction by 1/DET_MIN or more (it tips)."""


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
    wheels on the ground: the wheels loaded at q̈ = 0 when that set is consistent (one solve for a walker
    on two wheels), else all three, each round dropping the wheels whose N came out <= 0 (four solves at most).

    ``planar`` is False where neither finds a consistent planar state: the walker tips. That is where the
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
    carrying = (base[0] > 0.0, base[1] > 0.0, base[2] > 0.0)     # loaded at q̈ = 0: the first guess of the set
    on, gx, gy = carrying, kx, ky
    lifting, rounds = -1, 0
    while True:                # one call of ``coupled``: a kernel's second call site would compile it twice
        qdd, forces, normal, det = coupled(c.mu, c.mu_n, c.regularization, rows, cp, targets, start, mass_factor,
                                           columns, sticking, directions, gx, gy, base, ux, uy, on)
        if rounds < 0:                                  # the tipping state's solve: done
            break
        if rounds == 0 and on != (True, True, True):   # the guess: kept if consistent, else all wheels on
            if det > DET_MIN and consistent(normal, on):
                return qdd, forces, normal, True
            on = (True, True, True)
            continue
        rounds += 1
        kept = (on[0] and normal[0] > 0.0, on[1] and normal[1] > 0.0, on[2] and normal[2] > 0.0)
        if det > DET_MIN and kept != on:
            if lifting < 0:
                lifting = 0 if not kept[0] else (1 if not kept[1] else 2)
            on = kept
            if rounds < 4:                  # the set shrinks every round: four solves at most
                continue
        if det > DET_MIN and consistent(normal, on):
            return qdd, forces, normal, True
        if lifting < 0:
            lifting = 0 if base[0] <= min(base[1], base[2]) else (1 if base[1] <= base[2] else 2)
        on, gx, gy = carrying, ZERO4, ZERO4
        rounds = -1
    mx, my = dot4(kx, qdd), dot4(ky, qdd)
    normal = (base[0] + ux[0] * mx + uy[0] * my, base[1] + ux[1] * mx + uy[1] * my, base[2] + ux[2] * mx + uy[2] * my)
    normal = (0.0 if lifting == 0 else normal[0], 0.0 if lifting == 1 else normal[1],
              0.0 if lifting == 2 else normal[2])
    return qdd, forces, normal, False


@kernel
def consistent(normal, on) -> bool:
    """Whether normal forces ``normal`` (N) are those of wheels ``on`` the ground: > 0 on it, <= 0 off it."""
    return ((normal[0] > 0.0) == on[0]) and ((normal[1] > 0.0) == on[1]) and ((normal[2] > 0.0) == on[2])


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
