"""identify: fit a walker's parameters to its own bags of handle wrenches and measured motion (ROS-free core).

The fit (robust least squares over the residuals of ``identify_residuals``) and its statistics; the
bags come from ``identify_data``, the report from ``identify_report``, the command line is ``identify_cli``."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.optimize import least_squares

from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.tools.identify.identify_data import BagData, IdentifyInputError
from walker_dynamics.tools.identify.identify_residuals import (
    SCALES, bag_errors, residual_columns, spread, start_sensitivity)
from walker_dynamics.tools.offline import backends


DEFAULT_FIT = ('m1', 'mu', 'I1', 'v1', 'k')
"""Fitted when ``--fit`` is not given; ``mu_n`` joins them when the bags contain slides."""


BOUNDS = {
    'm1': (0.1, 500.0), 'm2': (1e-3, 50.0), 'u1': (-1.0, 1.0), 'v1': (-1.0, 1.0), 'u2': (-0.5, 0.5),
    'v2': (-0.5, 0.5), 'I1': (1e-5, 100.0), 'I2': (1e-8, 1.0), 'mu': (1e-5, 1.0), 'mu_n': (1e-3, 3.0),
    'k': (0.0, 10.0),
}
"""Fittable parameters and the range of their fitted variable (SI). For I1 and I2 that variable is the
inertia about the body's COM, I1 − m1·(u1² + v1²) and I2 − m2·(u2² + v2²): a positive value keeps
WalkerParams valid whatever the masses and COM offsets do. The geometry (L, y_c, x_lc, ...) is measured
with a tape, not fitted."""


SCALE_FLOORS = {'u1': 0.05, 'v1': 0.05, 'u2': 0.01, 'v2': 0.01, 'k': 1e-3}
"""The unit of a fitted variable is its start value, but at least this (for values that may start at 0)."""


F_SCALE = 2.0
"""soft_l1 loss: residuals beyond this many SCALES count linearly, not quadratically."""


DIFF_STEP = 1e-3
"""Forward-difference step of the Jacobian, relative to the fitted variable (stick-slip switching makes
the residuals rough on finer scales)."""


UNDETERMINED = 1e-9
"""A Jacobian column below this fraction of the largest has no effect: the bags cannot determine it."""


ILL_CONDITIONED = 1e4
"""Condition number of the column-normalised Jacobian above which the fit is ill-conditioned."""


POORLY_DETERMINED = 0.1
"""Relative standard error above which a value is called poorly determined."""


WEAK_EFFECT = 0.1
"""A value is also poorly determined when changing it by 10 % changes the residual norm by less than this
fraction of the misfit left after the fit: the standard errors then say little, since any small model
error (not noise) can pull it far."""


@dataclass(frozen=True)
class Fitted:
    """One fitted parameter: start and fitted value, standard errors (classic and segment-clustered; inf:
    undetermined), effect (residual change of a 10 % change, relative to the misfit), verdict
    (determined, poorly determined, undetermined)."""

    name: str
    start: float
    value: float
    se: float
    se_segments: float
    effect: float
    status: str


@dataclass(frozen=True)
class FitResult:
    """What ``identify`` found; ``errors_before``/``errors_after`` are truth − model per bag (rows of
    ERROR_COLUMNS at the truth samples inside segments, the rest NaN)."""

    params: list[Fitted]
    correlation: np.ndarray
    converged: bool
    message: str
    evaluations: int
    segment_runs: int
    notes: list[str]
    bags: list[BagData]
    errors_before: list[np.ndarray]
    errors_after: list[np.ndarray]
    base: WalkerParams
    fitted: WalkerParams

    @property
    def determined(self) -> dict[str, float]:
        """Fitted values the bags determine (those written to the overlay)."""
        return {p.name: p.value for p in self.params if p.status != 'undetermined'}


class Parametrisation:
    """The fitted variables z (dimensionless, 1 at the start unless the start is 0) ↔ WalkerParams.

    z_i · unit_i is the parameter itself, or for I1/I2 the inertia about the body's COM (see BOUNDS).
    """

    def __init__(self, base: WalkerParams, names: Sequence[str]):
        unknown = [name for name in names if name not in BOUNDS]
        if unknown:
            raise IdentifyInputError(f'--fit: {unknown[0]!r} cannot be fitted (fittable: {", ".join(BOUNDS)})')
        if len(set(names)) != len(names) or not names:
            raise IdentifyInputError('--fit: name each parameter once, at least one')
        self.base, self.names = base, tuple(names)
        bounds = {name: BOUNDS[name] for name in self.names}
        for body in ('1', '2'):
            inertia, mass, offsets = f'I{body}', f'm{body}', (f'u{body}', f'v{body}')
            if inertia in bounds:
                continue
            moved = [name for name in offsets if name in bounds]
            if moved:
                raise IdentifyInputError(f'--fit: fit {inertia} together with {moved[0]}: {inertia} is about the body '
                                         f'origin and must exceed {mass}·({offsets[0]}² + {offsets[1]}²)')
            if mass in bounds:      # keep I > m·(u² + v²) at every mass the fit may try
                arm = getattr(base, offsets[0]) ** 2 + getattr(base, offsets[1]) ** 2
                limit = getattr(base, inertia) / arm * (1.0 - 1e-6) if arm > 0.0 else math.inf
                bounds[mass] = (bounds[mass][0], min(bounds[mass][1], limit))
        start = np.array([self._variable(base, name) for name in self.names])
        self.unit = np.maximum(np.abs(start), [SCALE_FLOORS.get(name, 1e-6) for name in self.names])
        self.z0 = start / self.unit
        self.lower = np.array([bounds[name][0] for name in self.names]) / self.unit
        self.upper = np.array([bounds[name][1] for name in self.names]) / self.unit
        for name, z, low, high in zip(self.names, self.z0, self.lower, self.upper):
            if not low <= z <= high:
                raise IdentifyInputError(f'start value of {name!r} lies outside the fitted range {bounds[name]} '
                                         '(for I1/I2: of the inertia about the COM)')

    @staticmethod
    def _variable(params: WalkerParams, name: str) -> float:
        if name == 'I1':
            return params.I1 - params.m1 * (params.u1 ** 2 + params.v1 ** 2)
        if name == 'I2':
            return params.I2 - params.m2 * (params.u2 ** 2 + params.v2 ** 2)
        return getattr(params, name)

    def params(self, z: np.ndarray) -> WalkerParams:
        """WalkerParams at z (validated; InvalidParameterError names a bad value)."""
        values = dict(zip(self.names, (np.asarray(z) * self.unit).tolist()))
        merged = {**dataclasses.asdict(self.base), **values}
        if 'I1' in values:
            values['I1'] += merged['m1'] * (merged['u1'] ** 2 + merged['v1'] ** 2)
        if 'I2' in values:
            values['I2'] += merged['m2'] * (merged['u2'] ** 2 + merged['v2'] ** 2)
        return WalkerParams.from_mapping({**dataclasses.asdict(self.base), **values})

    def values(self, z: np.ndarray) -> np.ndarray:
        """The fitted parameters' values at z (I1, I2 about the body origins, as in WalkerParams)."""
        params = self.params(z)
        return np.array([getattr(params, name) for name in self.names])

    def value_jacobian(self, z: np.ndarray) -> np.ndarray:
        """∂values/∂z (central differences; the map is smooth and cheap)."""
        h = 1e-6 * np.maximum(1.0, np.abs(z))
        columns = []
        for i in range(len(z)):
            step = np.zeros(len(z))
            step[i] = h[i]
            columns.append((self.values(z + step) - self.values(z - step)) / (2.0 * h[i]))
        return np.column_stack(columns)


def _unit_errors(shared: tuple[list[BagData], Parametrisation], task: tuple[np.ndarray, int, tuple[int, ...]]
                 ) -> np.ndarray:
    (bags, parametrisation), (z, bag, segments) = shared, task
    return bag_errors(WalkerModel(parametrisation.params(z)), bags[bag], segments)


def _unit_starts(shared: tuple[list[BagData], Parametrisation], task: tuple[int, tuple[int, ...]]
                 ) -> list[np.ndarray]:
    (bags, parametrisation), (bag, segments) = shared, task
    model, data = WalkerModel(parametrisation.base), bags[bag]
    return [start_sensitivity(model, data, k, residual_columns(data)) for k in segments]


class Evaluator:
    """truth − model of all bags for many parameter vectors at once, on a ``tools.offline.backends`` backend
    (``jobs`` local processes or the Dask cluster at ``scheduler``; each worker holds the bags and
    computes the blocks of a few segments) or in this process."""

    def __init__(self, bags: list[BagData], parametrisation: Parametrisation, jobs: int,
                 scheduler: Optional[str] = None):
        self.bags = bags
        total = sum(len(bag.segments) for bag in bags)
        self._backend = backends.backend(jobs, scheduler, tasks=total)
        self._shared = (bags, parametrisation)
        workers = self._backend.workers
        per_unit = max(1, math.ceil(total / (4 * workers))) if workers > 1 else total
        self.units = [(b, tuple(range(k, min(k + per_unit, len(bag.segments)))))
                      for b, bag in enumerate(bags) for k in range(0, len(bag.segments), per_unit)]
        self.evaluations = 0
        self.segment_runs = 0
        self.columns = [residual_columns(bag) for bag in bags]
        rows = [(i1 - i0) * len(columns)
                for bag, columns in zip(bags, self.columns) for _, _, i0, i1, _ in bag.segments]
        self.clusters = np.repeat(np.arange(len(rows)), rows)
        """the segment (numbered over all bags) of each residual"""
        self._bounds = np.concatenate(([0], np.cumsum(rows)))
        try:
            self.starts = [basis for block in self._map(_unit_starts, self.units) for basis in block]
            """per segment, the residual directions of its start state (projected out)"""
        except BaseException:
            self.close()
            raise

    def _map(self, function, tasks: list) -> list:
        out = [None] * len(tasks)
        for index, result in self._backend.map(function, tasks, shared=self._shared):
            out[index] = result
        return out

    def errors(self, vectors: list[np.ndarray]) -> list[list[np.ndarray]]:
        """Per vector, per bag: the stacked errors of its segments (rows of ERROR_COLUMNS)."""
        tasks = [(np.asarray(z, float), bag, segments) for z in vectors for bag, segments in self.units]
        blocks = self._map(_unit_errors, tasks)
        self.evaluations += len(vectors)
        self.segment_runs += len(vectors) * sum(len(bag.segments) for bag in self.bags)
        out, at = [], 0
        for _ in vectors:
            per_bag = [[] for _ in self.bags]
            for bag, _segments in self.units:
                per_bag[bag].append(blocks[at])
                at += 1
            out.append([np.concatenate(parts) for parts in per_bag])
        return out

    def residuals(self, vectors: list[np.ndarray]) -> list[np.ndarray]:
        """The scaled residual vector of each parameter vector, each segment's start-state directions
        projected out."""
        out = []
        for per_bag in self.errors(vectors):
            r = np.concatenate([(e / SCALES)[:, columns].ravel() for e, columns in zip(per_bag, self.columns)])
            for lo, hi, basis in zip(self._bounds[:-1], self._bounds[1:], self.starts):
                r[lo:hi] -= basis @ (basis.T @ r[lo:hi])
            out.append(r)
        return out

    def close(self) -> None:
        """Stop the local workers, or disconnect from the cluster."""
        self._backend.close()


def default_fit(bags: Sequence[BagData]) -> tuple[str, ...]:
    """DEFAULT_FIT, plus mu_n if any bag slides."""
    return DEFAULT_FIT + (('mu_n',) if any(bag.slides for bag in bags) else ())


def identify(bags: list[BagData], base: WalkerParams, names: Sequence[str], *, jobs: int = 1,
             max_evaluations: int = 30, scheduler: Optional[str] = None) -> FitResult:
    """Fit ``names`` (from ``base``) to the bags: scipy least_squares (trf, bounds, soft_l1 loss) on the
    segment residuals, forward-difference Jacobian evaluated in parallel; then standard errors
    ((JᵀJ)⁻¹ scaled by the residual variance, through the parametrisation), correlations and verdicts."""
    parametrisation = Parametrisation(base, names)
    evaluator = Evaluator(bags, parametrisation, jobs, scheduler)
    memo: dict[bytes, np.ndarray] = {}

    def fun(z):
        key = np.asarray(z, float).tobytes()
        if key not in memo:
            memo.clear()
            memo[key] = evaluator.residuals([z])[0]
        return memo[key]

    def jac(z):
        h = DIFF_STEP * np.maximum(1.0, np.abs(z))
        h = np.where(z + h > parametrisation.upper, -h, h)
        vectors = [z + h[i] * np.eye(len(z))[i] for i in range(len(z))]
        f0 = fun(z)
        return np.column_stack([(f - f0) / h[i] for i, f in enumerate(evaluator.residuals(vectors))])

    try:
        result = least_squares(fun, parametrisation.z0, jac=jac, bounds=(parametrisation.lower, parametrisation.upper),
                               loss='soft_l1', f_scale=F_SCALE, method='trf', x_scale=1.0, xtol=1e-5, ftol=1e-6,
                               max_nfev=max_evaluations)
        before, after = ([spread(bag, stacked) for bag, stacked in zip(bags, per_bag)]
                         for per_bag in evaluator.errors([parametrisation.z0, result.x]))
    finally:
        evaluator.close()
    fitted = parametrisation.params(result.x)
    nuisance = sum(basis.shape[1] for basis in evaluator.starts)
    params, correlation, notes = _statistics(parametrisation, result, evaluator.clusters, nuisance)
    converged = result.status > 0
    return FitResult(params, correlation, converged, result.message, evaluator.evaluations, evaluator.segment_runs,
                     notes, bags, before, after, base, fitted)


def _statistics(parametrisation: Parametrisation, result, clusters: np.ndarray, nuisance: int
                ) -> tuple[list[Fitted], np.ndarray, list[str]]:
    """Standard errors, correlations and the verdict on each parameter (see the module constants).

    ``result.jac`` is scipy's Jacobian scaled for the robust loss; the residuals are scaled alike
    (soft_l1: f·(1 + (f/F_SCALE)²)^(-1/4)). The classic covariance is s²·(JᵀJ)⁻¹ with s² the residual
    variance; the segment-clustered one (a sandwich over the segments, ``clusters`` holds each residual's
    segment) allows for the correlation of the errors inside a segment. ``nuisance`` degrees of freedom
    went into the start states.
    """
    names, jac, z = parametrisation.names, np.asarray(result.jac), result.x
    residuals = result.fun * (1.0 + (result.fun / F_SCALE) ** 2) ** -0.25
    m, n = jac.shape
    norms = np.linalg.norm(jac, axis=0)
    determined = norms > UNDETERMINED * max(norms.max(), 1e-300)
    notes = []
    classic, clustered = np.zeros((n, n)), np.zeros((n, n))
    if np.any(determined) and m > n:
        sub = jac[:, determined] / norms[determined]
        singular, vt = np.linalg.svd(sub, full_matrices=False)[1:]
        condition = singular[0] / singular[-1] if singular[-1] > 0 else math.inf
        if condition > ILL_CONDITIONED:
            involved = [name for name, w in zip(np.array(names)[determined], vt[-1]) if abs(w) > 0.3]
            notes.append(f'the Jacobian is ill-conditioned (condition number {condition:.3g}): the bags determine '
                         f'only a combination of {", ".join(involved)}, not each of them')
        bread = np.linalg.pinv(sub.T @ sub) / np.outer(norms[determined], norms[determined])
        block = np.ix_(determined, determined)
        classic[block] = residuals @ residuals / max(m - n - nuisance, 1) * bread
        scores = np.zeros((int(clusters.max()) + 1, int(determined.sum())))
        np.add.at(scores, clusters, jac[:, determined] * residuals[:, None])
        groups = len(scores)
        clustered[block] = bread @ (scores.T @ scores) @ bread * (groups / max(groups - 1, 1))
    transform = parametrisation.value_jacobian(z)
    values, starts = parametrisation.values(z), parametrisation.values(parametrisation.z0)
    cov = transform @ classic @ transform.T
    unknown = np.abs(transform[:, ~determined]).sum(axis=1) > 0
    se = np.where(unknown, math.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    se_segments = np.where(unknown, math.inf, np.sqrt(np.maximum(np.diag(transform @ clustered @ transform.T), 0.0)))
    with np.errstate(invalid='ignore', divide='ignore'):
        correlation = cov / np.outer(se, se)
    correlation[unknown, :] = np.nan
    correlation[:, unknown] = np.nan
    floors = np.array([SCALE_FLOORS.get(name, 0.0) for name in names])
    steps = np.linalg.solve(transform, np.diag(0.1 * np.maximum(np.abs(values), floors)))
    effect = np.linalg.norm(jac @ steps, axis=0) / max(np.linalg.norm(residuals), 1e-300)
    fitted = []
    for i, name in enumerate(names):
        worst = max(se[i], se_segments[i])
        if not determined[i]:
            status = 'undetermined'
            notes.append(f'{name} has no effect on the residuals: the bags cannot determine it '
                         '(kept at its start value, not written to the overlay)'
                         + (' -- mu_n needs bags in which the wheels slide sideways' if name == 'mu_n' else ''))
        elif not worst <= POORLY_DETERMINED * abs(values[i]):
            status = 'poorly determined'
            notes.append(f'{name} is poorly determined: its standard error {worst:.3g} is more than '
                         f'{POORLY_DETERMINED:.0%} of its value; the bags barely excite it')
        elif effect[i] < WEAK_EFFECT:
            status = 'poorly determined'
            notes.append(f'{name} is poorly determined: changing it by 10 % changes the residuals by only '
                         f'{effect[i]:.1%} of the misfit left after the fit, so small model errors (the start '
                         'states, unmodelled effects) can move it far; the bags barely excite it')
        else:
            status = 'determined'
        fitted.append(Fitted(name, float(starts[i]), float(values[i]), float(se[i]), float(se_segments[i]),
                             float(effect[i]), status))
    return fitted, correlation, notes
