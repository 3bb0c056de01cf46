"""Small dense linear algebra in plain floats for the 4-coordinate KKT systems of the walker.

For matrices this small (4×4 mass matrix, at most 5 contacts) Python floats beat numpy's per-call
overhead by an order of magnitude; both routines are exact Cholesky solves, deterministic.
"""
from __future__ import annotations

import math
from typing import Sequence

Matrix = Sequence[Sequence[float]]


class SingularSystemError(ArithmeticError):
    """A matrix that must be symmetric positive definite is not (bad parameters or a broken state)."""


def cholesky(a: Matrix) -> list[list[float]]:
    """Lower-triangular L with L·Lᵀ = a for a symmetric positive definite ``a``."""
    n = len(a)
    low = [[0.0] * n for _ in range(n)]
    for i in range(n):
        row_i = low[i]
        for j in range(i + 1):
            row_j = low[j]
            s = a[i][j]
            for k in range(j):
                s -= row_i[k] * row_j[k]
            if i == j:
                if not s > 0.0:
                    raise SingularSystemError(f'matrix is not positive definite (pivot {i}: {s!r})')
                row_i[i] = math.sqrt(s)
            else:
                row_i[j] = s / row_j[j]
    return low


def cholesky_solve(low: list[list[float]], b: Sequence[float]) -> list[float]:
    """x with (L·Lᵀ)·x = b, for L from ``cholesky``."""
    n = len(b)
    y = [0.0] * n
    for i in range(n):
        row = low[i]
        s = b[i]
        for k in range(i):
            s -= row[k] * y[k]
        y[i] = s / row[i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= low[k][i] * y[k]
        y[i] = s / low[i][i]
    return y


def factor4(a: Matrix) -> tuple[float, ...]:
    """Cholesky factor of a symmetric positive definite 4×4 matrix, unrolled (the mass matrix)."""
    a00, a01, a02, a03 = a[0]
    a11, a12, a13 = a[1][1], a[1][2], a[1][3]
    a22, a23, a33 = a[2][2], a[2][3], a[3][3]
    d0 = a00
    if d0 > 0.0:
        l00 = math.sqrt(d0)
        l10, l20, l30 = a01 / l00, a02 / l00, a03 / l00
        d1 = a11 - l10 * l10
        if d1 > 0.0:
            l11 = math.sqrt(d1)
            l21, l31 = (a12 - l20 * l10) / l11, (a13 - l30 * l10) / l11
            d2 = a22 - l20 * l20 - l21 * l21
            if d2 > 0.0:
                l22 = math.sqrt(d2)
                l32 = (a23 - l30 * l20 - l31 * l21) / l22
                d3 = a33 - l30 * l30 - l31 * l31 - l32 * l32
                if d3 > 0.0:
                    return (l00, l10, l11, l20, l21, l22, l30, l31, l32, math.sqrt(d3))
    raise SingularSystemError(f'mass matrix is not positive definite: {a!r}')


def solve4(f: tuple[float, ...], b: Sequence[float]) -> list[float]:
    """x with a·x = b, for ``f = factor4(a)``."""
    l00, l10, l11, l20, l21, l22, l30, l31, l32, l33 = f
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    y3 = (b[3] - l30 * y0 - l31 * y1 - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = (y1 - l21 * x2 - l31 * x3) / l11
    return [(y0 - l10 * x1 - l20 * x2 - l30 * x3) / l00, x1, x2, x3]


def dot4(a: Sequence[float], b: Sequence[float]) -> float:
    """Inner product of two 4-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


def constrained_solve(mass_factor: tuple[float, ...], rhs: Sequence[float], rows: Sequence[Sequence[float]],
                      targets: Sequence[float], regularization: float) -> tuple[list[float], list[float]]:
    """Solve the KKT system  M·x = rhs + Rᵀ·f,  R·x = targets  for (x, f).

    ``mass_factor`` is ``factor4(M)``. ``regularization`` (relative to the mean diagonal of
    R·M⁻¹·Rᵀ) mixes a little compliance into the constraints, which keeps redundant ones solvable and
    changes independent ones by that relative amount only.
    """
    x = solve4(mass_factor, rhs)
    if not rows:
        return x, []
    columns = [solve4(mass_factor, row) for row in rows]     # M⁻¹·rᵢ
    forces = _schur_solve(rows, columns, [targets[i] - dot4(rows[i], x) for i in range(len(rows))],
                          regularization)
    _add_columns(x, forces, columns, 1.0)
    return x, forces


def project_velocity(mass_factor: tuple[float, ...], rows: Sequence[Sequence[float]], v: Sequence[float],
                     regularization: float) -> list[float]:
    """v minus its M-orthogonal component outside null(R): v − M⁻¹Rᵀ(R M⁻¹ Rᵀ)⁻¹ R v."""
    out = list(v)
    if rows:
        columns = [solve4(mass_factor, row) for row in rows]
        forces = _schur_solve(rows, columns, [dot4(row, v) for row in rows], regularization)
        _add_columns(out, forces, columns, -1.0)
    return out


def _schur_solve(rows, columns, residual, regularization: float) -> list[float]:
    """f with (R·M⁻¹·Rᵀ + ε·I)·f = residual, given the columns M⁻¹·rᵢ."""
    k = len(rows)
    if k == 2:                                               # the common case, unrolled
        r0, r1 = rows
        c0, c1 = columns
        s00, s01, s11 = dot4(r0, c0), dot4(r0, c1), dot4(r1, c1)
        eps = regularization * 0.5 * (s00 + s11)
        s00 += eps
        s11 += eps
        det = s00 * s11 - s01 * s01
        if not det > 0.0:
            raise SingularSystemError(f'contact constraints are degenerate (det {det!r})')
        return [(s11 * residual[0] - s01 * residual[1]) / det, (s00 * residual[1] - s01 * residual[0]) / det]
    schur = [[dot4(rows[i], columns[j]) for j in range(k)] for i in range(k)]
    eps = regularization * sum(schur[i][i] for i in range(k)) / k
    for i in range(k):
        schur[i][i] += eps
    return cholesky_solve(cholesky(schur), residual)


def _add_columns(x: list[float], forces: Sequence[float], columns, sign: float) -> None:
    for f, col in zip(forces, columns):
        f *= sign
        x[0] += f * col[0]
        x[1] += f * col[1]
        x[2] += f * col[2]
        x[3] += f * col[3]
