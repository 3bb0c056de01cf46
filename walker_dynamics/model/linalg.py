"""Small dense linear algebra in plain floats for the 4-coordinate KKT systems of the walker (kernels),
and the tuple helpers of the kernels (``sign``, ``with_item``, the rank test ``spans_all_coordinates``).

The mass matrix is 4×4 and at most five contact rows are active, so everything is unrolled on tuples
(no allocation in the compiled code). Contact rows come as the five rows of ``terms.Terms.rows`` with
a mask of the active ones; forces come back as five values (0 for an inactive row). A matrix that
must be positive definite and is not gives NaN results: the integrator reports them as a diverged
(non-finite) step, and the Python API raises ``SingularSystemError``.
"""
from __future__ import annotations

import math

import numpy as np

from walker_dynamics.kernels.jit import kernel

NAN = math.nan
_NAN10 = (NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN)
ZERO4 = (0.0, 0.0, 0.0, 0.0)
ZERO5 = (0.0, 0.0, 0.0, 0.0, 0.0)
NONE5 = (False, False, False, False, False)
"""Zero 4- and 5-tuples of floats, a 5-tuple of False: the empty vectors and masks of the kernels."""


class SingularSystemError(ArithmeticError):
    """A matrix that must be symmetric positive definite is not (bad parameters or a broken state)."""


@kernel
def factor4(a) -> tuple:
    """Cholesky factor L of a symmetric positive definite 4×4 matrix, unrolled (the mass matrix), with
    its diagonal stored inverted (1/l_ii: ``solve4`` multiplies instead of dividing); NaNs if not PD.

    The mass matrix has a01 = +0 and a11 = a00 (the total mass, ``terms.equations``): then l10 = 0 and
    l11 = l00 exactly, taken without the division, square root and inverse (the same numbers)."""
    a00, a01, a02, a03 = a[0]
    a11, a12, a13 = a[1][1], a[1][2], a[1][3]
    a22, a23, a33 = a[2][2], a[2][3], a[3][3]
    d0 = a00
    if d0 > 0.0:
        l00 = math.sqrt(d0)
        i00 = 1.0 / l00
        l20, l30 = a02 / l00, a03 / l00
        plain = a01 == 0.0 and a11 == a00 and math.copysign(1.0, a01) > 0.0
        l10 = 0.0 if plain else a01 / l00
        d1 = a11 if plain else a11 - l10 * l10
        if d1 > 0.0:
            l11 = l00 if plain else math.sqrt(d1)
            i11 = i00 if plain else 1.0 / l11
            l21, l31 = (a12 - l20 * l10) / l11, (a13 - l30 * l10) / l11
            d2 = a22 - l20 * l20 - l21 * l21
            if d2 > 0.0:
                l22 = math.sqrt(d2)
                l32 = (a23 - l30 * l20 - l31 * l21) / l22
                d3 = a33 - l30 * l30 - l31 * l31 - l32 * l32
                if d3 > 0.0:
                    return (i00, l10, i11, l20, l21, 1.0 / l22, l30, l31, l32, 1.0 / math.sqrt(d3))
    return _NAN10


@kernel
def solve4(f, b) -> tuple:
    """x with a·x = b, for ``f = factor4(a)`` (two triangular solves, L·y = b and Lᵀ·x = y)."""
    i00, l10, i11, l20, l21, i22, l30, l31, l32, i33 = f
    y0 = b[0] * i00
    y1 = (b[1] - l10 * y0) * i11
    y2 = (b[2] - l20 * y0 - l21 * y1) * i22
    y3 = (b[3] - l30 * y0 - l31 * y1 - l32 * y2) * i33
    x3 = y3 * i33
    x2 = (y2 - l32 * x3) * i22
    x1 = (y1 - l21 * x2 - l31 * x3) * i11
    return ((y0 - l10 * x1 - l20 * x2 - l30 * x3) * i00, x1, x2, x3)


@kernel
def dot4(a, b) -> float:
    """Inner product of two 4-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


@kernel
def axpy4(f, col, x) -> tuple:
    """x + f·col for 4-vectors."""
    return (x[0] + f * col[0], x[1] + f * col[1], x[2] + f * col[2], x[3] + f * col[3])


@kernel
def columns5(mass_factor, rows, active) -> tuple:
    """M⁻¹·rᵢ for the active rows (zeros for the others)."""
    zero = (0.0, 0.0, 0.0, 0.0)
    return (solve4(mass_factor, rows[0]) if active[0] else zero, solve4(mass_factor, rows[1]) if active[1] else zero,
            solve4(mass_factor, rows[2]) if active[2] else zero, solve4(mass_factor, rows[3]) if active[3] else zero,
            solve4(mass_factor, rows[4]) if active[4] else zero)


@kernel
def constrained_solve(mass_factor, columns, rhs, rows, active, targets, regularization: float) -> tuple:
    """(x, f): the KKT system  M·x = rhs + Σ_active rᵢ·fᵢ,  rᵢ·x = targetsᵢ (i active).

    ``mass_factor`` is ``factor4(M)``, ``columns`` the M⁻¹·rᵢ of the active rows (``columns5``): a
    system solved for several right-hand sides (the load-transfer fixed point) factors once.
    ``rows`` are the five contact rows, ``active`` five flags, ``targets`` five values (those of
    inactive rows unused); f holds 0 for the inactive rows. ``regularization`` (relative to the mean
    diagonal of R·M⁻¹·Rᵀ) mixes a little compliance into the constraints, which keeps redundant ones
    solvable and changes independent ones by that relative amount only.
    """
    x = solve4(mass_factor, rhs)
    forces = _schur_solve(rows, columns, active, targets, x, regularization)
    for i in range(5):
        if active[i]:
            x = axpy4(forces[i], columns[i], x)
    return x, forces


@kernel
def constrained_solve3(mass_factor, columns, rhs, b1, b2, rows, active, targets, regularization: float) -> tuple:
    """(x, f, y1, g1, y2, g2): ``constrained_solve`` of ``rhs`` (with ``targets``) and of b1, b2 (targets 0)
    at once; with one or two active rows (a moving walker) they share one Schur complement."""
    k, first, second = _first_two_active(active)
    if k > 2:
        x, f = constrained_solve(mass_factor, columns, rhs, rows, active, targets, regularization)
        y1, g1 = constrained_solve(mass_factor, columns, b1, rows, active, ZERO5, regularization)
        y2, g2 = constrained_solve(mass_factor, columns, b2, rows, active, ZERO5, regularization)
        return x, f, y1, g1, y2, g2
    x, y1, y2 = solve4(mass_factor, rhs), solve4(mass_factor, b1), solve4(mass_factor, b2)
    if k == 0:
        return x, ZERO5, y1, ZERO5, y2, ZERO5
    if k == 1:
        r0, c0 = rows[first], columns[first]
        s00 = dot4(r0, c0)
        s00 += regularization * s00
        inverse = 1.0 / s00 if s00 > 0.0 else NAN
        f0 = (targets[first] - dot4(r0, x)) * inverse
        h0, j0 = -dot4(r0, y1) * inverse, -dot4(r0, y2) * inverse
        return (axpy4(f0, c0, x), _placed(first, f0, -1, 0.0), axpy4(h0, c0, y1), _placed(first, h0, -1, 0.0),
                axpy4(j0, c0, y2), _placed(first, j0, -1, 0.0))
    r0, r1 = rows[first], rows[second]
    c0, c1 = columns[first], columns[second]
    s00, s01, s11, det = _schur2(r0, r1, c0, c1, regularization)
    inverse = 1.0 / det if det > 0.0 else NAN
    e0, e1 = targets[first] - dot4(r0, x), targets[second] - dot4(r1, x)
    f0, f1 = (s11 * e0 - s01 * e1) * inverse, (s00 * e1 - s01 * e0) * inverse
    e0, e1 = -dot4(r0, y1), -dot4(r1, y1)
    h0, h1 = (s11 * e0 - s01 * e1) * inverse, (s00 * e1 - s01 * e0) * inverse
    e0, e1 = -dot4(r0, y2), -dot4(r1, y2)
    j0, j1 = (s11 * e0 - s01 * e1) * inverse, (s00 * e1 - s01 * e0) * inverse
    return (axpy4(f1, c1, axpy4(f0, c0, x)), _placed(first, f0, second, f1),
            axpy4(h1, c1, axpy4(h0, c0, y1)), _placed(first, h0, second, h1),
            axpy4(j1, c1, axpy4(j0, c0, y2)), _placed(first, j0, second, j1))


@kernel
def project_velocity(mass_factor, rows, active, v, regularization: float) -> tuple:
    """v minus its M-orthogonal component outside null(R_active): v − M⁻¹Rᵀ(R M⁻¹ Rᵀ)⁻¹ R v."""
    zero = (0.0, 0.0, 0.0, 0.0, 0.0)
    columns = columns5(mass_factor, rows, active)
    forces = _schur_solve(rows, columns, active, zero, (-v[0], -v[1], -v[2], -v[3]), regularization)
    out = (v[0], v[1], v[2], v[3])
    for i in range(5):
        if active[i]:
            out = axpy4(-forces[i], columns[i], out)
    return out


@kernel
def _schur_solve(rows, columns, active, targets, x, regularization: float) -> tuple:
    """f (five, 0 where inactive) with (S + ε·I)·f = targets − R·x over the active rows, S = R·M⁻¹·Rᵀ.

    One or two active rows (a moving walker) are solved in closed form without allocating; more
    (a walker at rest, statically indeterminate) by a Cholesky solve.
    """
    k, first, second = _first_two_active(active)
    if k == 0:
        return (0.0, 0.0, 0.0, 0.0, 0.0)
    if k == 1:
        r0 = rows[first]
        s00 = dot4(r0, columns[first])
        s00 += regularization * s00 / 1
        if not s00 > 0.0:
            return (NAN, NAN, NAN, NAN, NAN)
        low = math.sqrt(s00)
        return _placed(first, ((targets[first] - dot4(r0, x)) / low) / low, -1, 0.0)
    if k == 2:                                               # the common case, unrolled
        r0, r1 = rows[first], rows[second]
        c0, c1 = columns[first], columns[second]
        s00, s01, s11, det = _schur2(r0, r1, c0, c1, regularization)
        if not det > 0.0:
            return (NAN, NAN, NAN, NAN, NAN)
        e0, e1 = targets[first] - dot4(r0, x), targets[second] - dot4(r1, x)
        f0, f1 = (s11 * e0 - s01 * e1) / det, (s00 * e1 - s01 * e0) / det
        return _placed(first, f0, second, f1)
    index = (0, 0, 0, 0, 0)                                  # the active rows, in order
    a = 0
    for i in range(5):
        if active[i]:
            index = with_item(index, a, i)
            a += 1
    work = np.empty(2 * k * k + 3 * k)                       # _cholesky_solve's: one allocation, one form
    trace = 0.0
    for a in range(k):
        row = rows[index[a]]
        work[k * k + a] = targets[index[a]] - dot4(row, x)  # the residual
        for b in range(k):
            work[a * k + b] = dot4(row, columns[index[b]])   # S, row-major
    for a in range(k):
        trace += work[a * k + a]
    eps = regularization * trace / k
    for a in range(k):
        work[a * k + a] += eps
    if not _cholesky_solve(work, k):
        return (NAN, NAN, NAN, NAN, NAN)
    out = (0.0, 0.0, 0.0, 0.0, 0.0)
    for a in range(k):
        out = with_item(out, index[a], work[k * k + k + a])
    return out


@kernel
def _schur2(r0, r1, c0, c1, regularization: float) -> tuple:
    """(s00, s01, s11, det) of the regularized 2×2 Schur complement S + ε·I of two active rows r0, r1
    (c0, c1 = M⁻¹·r0, M⁻¹·r1; ε = regularization × the mean of S's diagonal)."""
    s00, s01, s11 = dot4(r0, c0), dot4(r0, c1), dot4(r1, c1)
    eps = regularization * 0.5 * (s00 + s11)
    s00 += eps
    s11 += eps
    return s00, s01, s11, s00 * s11 - s01 * s01


@kernel
def _first_two_active(active) -> tuple:
    """(number of active rows, the first, the second; -1 where there is none) of the five ``active`` flags."""
    k, first, second = 0, -1, -1
    for i in range(5):
        if active[i]:
            if k == 0:
                first = i
            elif k == 1:
                second = i
            k += 1
    return k, first, second


@kernel
def _placed(i: int, fi: float, j: int, fj: float) -> tuple:
    """Five values: fi at i, fj at j, 0 elsewhere."""
    return (fi if i == 0 else (fj if j == 0 else 0.0), fi if i == 1 else (fj if j == 1 else 0.0),
            fi if i == 2 else (fj if j == 2 else 0.0), fi if i == 3 else (fj if j == 3 else 0.0),
            fi if i == 4 else (fj if j == 4 else 0.0))


@kernel
def _cholesky_solve(work, n: int) -> bool:
    """x with a·x = b for a symmetric positive definite n×n ``a`` (False if it is not PD), in one
    1-D ``work`` of 2n² + 3n: a (row-major) at 0, b at n², x written at n² + n, then the
    Cholesky factor (row-major, lower triangle) and the forward solution."""
    b, x, low, y = n * n, n * n + n, n * n + 2 * n, 2 * n * n + 2 * n
    for i in range(n):
        for j in range(i + 1):
            s = work[i * n + j]
            for k in range(j):
                s -= work[low + i * n + k] * work[low + j * n + k]
            if i == j:
                if not s > 0.0:
                    return False
                work[low + i * n + i] = math.sqrt(s)
            else:
                work[low + i * n + j] = s / work[low + j * n + j]
    for i in range(n):
        s = work[b + i]
        for k in range(i):
            s -= work[low + i * n + k] * work[y + k]
        work[y + i] = s / work[low + i * n + i]
    for i in range(n - 1, -1, -1):
        s = work[y + i]
        for k in range(i + 1, n):
            s -= work[low + k * n + i] * work[x + k]
        work[x + i] = s / work[low + i * n + i]
    return True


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
    b0 = b1 = b2 = b3 = ZERO4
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
