"""The observer: corrects the model's state to measured odometry and adapts named parameters, as compiled
kernels (ROS-free), one source for model_node (``runner.ModelRunner``) and offline runs (``loop.run_loop``).

An extended Kalman filter whose mean is the model itself: the filter states (``layout.FILTER_SIZE``) are
base_link's x, y, yaw in odom, v_forward and yaw_rate (REP 105, ``frames.odometry_from_state``) and the
adapted parameters (mu, m1, mu_n). Each period the model advances the state (``rules.period``); ``correct``
then grows the covariance by the period's Jacobian of a rolling walker (mu and m1 enter through v_forward:
∂v̇/∂mu = −sign(v)·(N1 + N2 + N3)/m, ∂v̇/∂m1 = −(mu·g·sign(v) + v̇)/m) and the process noise,
and applies every measurement stamped in the period, in stamp order. mu_n enters only while a lateral contact
slides: its force is then mu_n·N·d (N = N2 + N3 at the rear axle, N1 at the caster; d = ±1 against the slip),
so ∂q̈/∂mu_n is the response of the state's contact configuration (the KKT system of ``contact_solve``, the
sticking contacts held) to the generalized force Σ aᵢᵀ·N·d of the sliding ones, with the normal forces held
(``integrator.lateral_friction_rate``; load transfer's share, a few per cent, is left out): the Jacobian's
∂v̇_forward/∂mu_n = −sin θ_w·∂ẍ_w/∂mu_n + cos θ_w·∂ÿ_w/∂mu_n and ∂(yaw_rate)˙/∂mu_n = ∂θ̈_w/∂mu_n:

- a measurement (``layout.MEASUREMENT_*``: pose, twist and their covariances, as a nav_msgs/Odometry
  holds them) is carried to the period's end by its own twist, compared with the state (5 values; its
  v_left is not used) and gated: a squared Mahalanobis distance above ``gate`` (chi-square, 5 dof) is
  counted and not applied; ``resync_after`` gated in a row re-anchor the state on the measurement;
- an applied one moves the pose and the velocities (the caster's swivel rate by the rolling constraint,
  so a state that rolled without sliding still does; the caster angle, which odometry does not see, and
  the contact memory stay the model's) and the adapted parameters, each clamped to its physical range;
- a parameter is adapted only while the motion excites it (mu: abs(v) > min_speed; m1: abs(dv/dt) > min_accel;
  mu_n: a lateral contact of the model slides faster than min_slip, since only then does mu_n enter the model's
  dynamics: a sticking contact's force is a constraint force that mu_n does not change, and near a slide's start
  or end the friction's direction is not yet settled); otherwise its cross-covariances are cleared and its
  estimate and variance held (no drift). A slide of the walker that the model does not make (a floor with less
  grip than the estimate, under a shove the estimate still holds) therefore teaches nothing until the model
  slides too;
- a measurement is applied at the end of the period of its stamp, or of the first period corrected after
  it came (odometry of the state at t comes after the period ending at t was integrated); one stamped
  before the newest one applied, or more than ``max_age`` before the end of the last period corrected,
  is late: counted, never applied (``take_measurement``).

The adapted parameters live in the constants array ``p`` that the model steps with, so the next period
integrates with them. The arrays: ``layout.OBS_*`` (settings, memory, counts) and ``layout.MEASUREMENT_*``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from walker_dynamics.kernels.jit import kernel
from walker_dynamics.model.frames import frame0_from_odom, odom_from_frame0, odometry_from_state
from walker_dynamics.model.integrator import lateral_friction_rate, swivel_rate
from walker_dynamics.model.layout import NORMAL, Q, QD, THETA_C
from walker_dynamics.model.params import WalkerParams
from walker_dynamics.model.terms import Constants, constants
from walker_dynamics.parameters import ParameterError, check_number

from .layout import (
    ADAPTED, ADAPTED_NAMES, FILTER_SIZE, FM1, FMU, FMUN, FV, FW, FX, FY, FYAW, MEASURED, MEASUREMENT_POSE_COV,
    MEASUREMENT_SIZE, MEASUREMENT_TWIST_COV, OBS_ADAPT, OBS_APPLIED, OBS_BOUNDS, OBS_BUFFER_SLOTS, OBS_COUNTS_SIZE,
    OBS_COVARIANCE, OBS_ENABLED, OBS_FIRST, OBS_GATE, OBS_GATED, OBS_GATED_RUN, OBS_INITIAL_VARIANCE, OBS_LAST_STAMP,
    OBS_LATE, OBS_MAX_AGE, OBS_MIN_ACCEL, OBS_MIN_SLIP, OBS_MIN_SPEED, OBS_NON_FINITE, OBS_OVERFLOW, OBS_PROCESS_NOISE,
    OBS_RECEIVED, OBS_RESYNC_AFTER, OBS_RESYNCS, OBS_SETTINGS_SIZE, OBS_SLOT, OBS_SLOTS, OBS_SPEED,
    OBS_VARIANCE_FLOOR, OBS_WAITING, OBSERVED_ESTIMATES)

TAKEN, NON_FINITE, LATE, OVERFLOW = 0, 1, 2, 3
"""Verdicts of ``take_measurement``."""
PARAMETER_INDEX = tuple(Constants._fields.index(name) for name in ADAPTED_NAMES)
"""Where each adapted parameter sits in the constants array ``p``."""
P_MU, P_M1, P_MUN = PARAMETER_INDEX
BOUNDARY_TOLERANCE = 1e-6
"""Periods: a measurement stamped this close past a period's end still belongs to it (as ``rules``)."""
CHI2_5_999 = 20.515
"""The 99.9 % point of chi-square with 5 degrees of freedom: the default gate."""


class InvalidObserverParameterError(ParameterError):
    """An observer setting is out of range; ``name`` is its parameter name (``observer.*``)."""


@dataclass(frozen=True)
class ObserverConfig:
    """The observer's settings (``observer.*`` of model_node); ``adapt`` names parameters of ADAPTED_NAMES.

    ``process_noise``: variance gained a second by x, y (m²/s), yaw (rad²/s), v_forward (m²/s³), yaw_rate
    (rad²/s³), mu (1/s), m1 (kg²/s), mu_n (1/s); ``initial_sd``: the sd of the same at a reset (the parameters' also
    their largest). ``variance_floor``: the least variance of a measured x, y, yaw, v_forward, yaw_rate.
    """

    enabled: bool = False
    gate: float = CHI2_5_999
    resync_after: int = 10
    process_noise: tuple[float, ...] = (1e-4, 1e-4, 1e-4, 0.01, 0.05, 1e-5, 0.05, 1e-3)
    initial_sd: tuple[float, ...] = (1.0, 1.0, 0.5, 0.5, 0.5, 0.05, 2.0, 0.2)
    adapt: tuple[str, ...] = ()
    min_speed: float = 0.05
    min_accel: float = 0.2
    min_slip: float = 0.05
    variance_floor: tuple[float, ...] = (1e-8, 1e-8, 1e-8, 1e-8, 1e-8)
    max_age: float = 0.1
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    """low, high per adapted name (``physical_range`` of the parameters in use)."""

    def __post_init__(self) -> None:
        """Raise InvalidObserverParameterError naming the first bad setting."""
        _require('observer.gate', self.gate, lambda v: v > 0.0, 'must be > 0 (a squared Mahalanobis distance)')
        if not (isinstance(self.resync_after, int) and 1 <= self.resync_after <= 100000):
            raise InvalidObserverParameterError('observer.resync_after', 'must be an integer in [1, 100000]')
        for name, values, size in (('observer.process_noise', self.process_noise, FILTER_SIZE),
                                   ('observer.initial_sd', self.initial_sd, FILTER_SIZE),
                                   ('observer.variance_floor', self.variance_floor, MEASURED)):
            if len(values) != size:
                raise InvalidObserverParameterError(name, f'needs {size} numbers, got {len(values)}')
            for value in values:
                _require(name, value, lambda v: v >= 0.0, 'must be >= 0')
        for name in self.adapt:
            if name not in ADAPTED_NAMES:
                raise InvalidObserverParameterError(
                    'observer.adapt', f'{name!r} cannot be adapted (only {", ".join(ADAPTED_NAMES)})')
        if len(set(self.adapt)) != len(self.adapt):
            raise InvalidObserverParameterError('observer.adapt', f'names a parameter twice: {list(self.adapt)}')
        if self.adapt and not self.enabled:
            raise InvalidObserverParameterError('observer.adapt', 'needs the observer (an odometry topic)')
        _require('observer.min_speed', self.min_speed, lambda v: v >= 0.0, 'must be >= 0 m/s')
        _require('observer.min_accel', self.min_accel, lambda v: v >= 0.0, 'must be >= 0 m/s²')
        _require('observer.min_slip', self.min_slip, lambda v: v >= 0.0, 'must be >= 0 m/s')
        _require('observer.max_age', self.max_age, lambda v: 0.0 <= v <= 10.0, 'must lie in [0, 10] s')

    def settings(self, params: WalkerParams) -> np.ndarray:
        """The observer's settings array (``layout.OBS_SETTINGS_SIZE``) for a model with ``params``."""
        out = np.zeros(OBS_SETTINGS_SIZE)
        out[OBS_ENABLED] = 1.0 if self.enabled else 0.0
        out[OBS_GATE], out[OBS_RESYNC_AFTER] = self.gate, self.resync_after
        out[OBS_PROCESS_NOISE:OBS_PROCESS_NOISE + FILTER_SIZE] = self.process_noise
        out[OBS_INITIAL_VARIANCE:OBS_INITIAL_VARIANCE + FILTER_SIZE] = np.square(self.initial_sd)
        for j, name in enumerate(ADAPTED_NAMES):
            adapted = name in self.adapt
            out[OBS_ADAPT + j] = 1.0 if adapted else 0.0
            if not adapted:        # a parameter not adapted is not a filter state
                out[OBS_PROCESS_NOISE + FMU + j] = out[OBS_INITIAL_VARIANCE + FMU + j] = 0.0
            out[OBS_BOUNDS + 2 * j:OBS_BOUNDS + 2 * j + 2] = self.bounds.get(name, physical_range(params, name))
        out[OBS_MIN_SPEED], out[OBS_MIN_ACCEL], out[OBS_MIN_SLIP] = self.min_speed, self.min_accel, self.min_slip
        out[OBS_VARIANCE_FLOOR:OBS_VARIANCE_FLOOR + MEASURED] = self.variance_floor
        out[OBS_MAX_AGE] = self.max_age
        return out


def physical_range(params: WalkerParams, name: str) -> tuple[float, float]:
    """(low, high) that an adapted parameter may take with the other parameters of ``params`` fixed: the
    rules of ``WalkerParams.validate`` (mu in [0, 1]; m1 > 0 and m1·(u1² + v1²) < I1; mu_n >= 0, kept at
    least 1e-3 since a floor without grip never slides against a force and so could never be learnt again)."""
    if name == 'mu':
        return 0.0, 1.0
    if name == 'mu_n':
        return 1e-3, math.inf
    arm = params.u1 ** 2 + params.v1 ** 2
    return 1e-3, (params.I1 / arm) * (1.0 - 1e-9) if arm > 0.0 else math.inf


@dataclass(frozen=True)
class ObserverCounters:
    """Cumulative counts of the measurements (see ``layout.OBS_RECEIVED`` …)."""

    received: int = 0
    applied: int = 0
    late: int = 0
    gated: int = 0
    non_finite: int = 0
    resyncs: int = 0
    overflow: int = 0

    @classmethod
    def of(cls, counts) -> 'ObserverCounters':
        """The counters in an observer counts array (``layout.OBS_COUNTS_SIZE``)."""
        return cls(*(int(v) for v in counts[:OBS_COUNTS_SIZE]))


def estimates(p: np.ndarray, memory: np.ndarray, adapt: tuple[str, ...]) -> dict[str, tuple[float, float]]:
    """name → (estimate, sd) of the adapted parameters: their values in ``p``, sd from the filter's covariance."""
    out = {}
    for j, name in enumerate(ADAPTED_NAMES):
        if name in adapt:
            variance = memory[OBS_COVARIANCE + (FMU + j) * (FILTER_SIZE + 1)]
            out[name] = (float(p[PARAMETER_INDEX[j]]), math.sqrt(max(float(variance), 0.0)))
    return out


def estimates_of_row(observed_row: np.ndarray, adapt: tuple[str, ...]) -> dict[str, tuple[float, float]]:
    """name → (estimate, sd) of the adapted parameters in a row of ``loop.LoopResult.observed``."""
    return {name: (float(observed_row[OBSERVED_ESTIMATES + 2 * j]), float(observed_row[OBSERVED_ESTIMATES + 2 * j + 1]))
            for j, name in enumerate(ADAPTED_NAMES) if name in adapt}


def adapted_constants(constants: np.ndarray, estimates: dict[str, tuple[float, float]]) -> np.ndarray:
    """A read-only copy of a model's ``constants`` with the estimated parameters (``estimates``) in place: what
    the model stepped with after that period (the look-ahead predicts with it)."""
    out = constants.copy()
    for j, name in enumerate(ADAPTED_NAMES):
        if name in estimates:
            out[PARAMETER_INDEX[j]] = estimates[name][0]
    out.flags.writeable = False
    return out


@kernel
def reset_observer(settings, memory) -> None:
    """The filter at its initial variances, no measurement yet, none waiting."""
    memory[:] = 0.0
    for i in range(FILTER_SIZE):
        memory[OBS_COVARIANCE + i * (FILTER_SIZE + 1)] = settings[OBS_INITIAL_VARIANCE + i]
    memory[OBS_LAST_STAMP] = math.nan
    memory[OBS_SPEED] = math.nan


@kernel
def take_measurement(settings, memory, counts, corrected_to: float, stamp: float, values) -> int:
    """Keep one measurement (``layout.MEASUREMENT_SIZE`` values, stamped ``stamp`` s) for the period of its
    stamp (or the next one corrected); ``corrected_to`` (s) is the end of the last period corrected (NaN:
    none yet). Returns the verdict: TAKEN, NON_FINITE, LATE (stamped before the newest measurement applied,
    or more than max_age before ``corrected_to``) or OVERFLOW (OBS_BUFFER_SLOTS waiting), each counted."""
    counts[OBS_RECEIVED] += 1
    finite = math.isfinite(stamp)
    for i in range(MEASUREMENT_SIZE):
        finite = finite and math.isfinite(values[i])
    if not finite:
        counts[OBS_NON_FINITE] += 1
        return NON_FINITE
    if corrected_to - stamp > settings[OBS_MAX_AGE] or stamp < memory[OBS_LAST_STAMP]:   # NaN: False
        counts[OBS_LATE] += 1
        return LATE
    waiting = int(memory[OBS_WAITING])
    if waiting >= OBS_BUFFER_SLOTS:
        counts[OBS_OVERFLOW] += 1
        return OVERFLOW
    first = int(memory[OBS_FIRST])
    at = waiting                          # insert in stamp order: shift the later ones up by one
    while at > 0 and memory[OBS_SLOTS + OBS_SLOT * ((first + at - 1) % OBS_BUFFER_SLOTS)] > stamp:
        to = OBS_SLOTS + OBS_SLOT * ((first + at) % OBS_BUFFER_SLOTS)
        source = OBS_SLOTS + OBS_SLOT * ((first + at - 1) % OBS_BUFFER_SLOTS)
        for i in range(OBS_SLOT):
            memory[to + i] = memory[source + i]
        at -= 1
    slot = OBS_SLOTS + OBS_SLOT * ((first + at) % OBS_BUFFER_SLOTS)
    memory[slot] = stamp
    for i in range(MEASUREMENT_SIZE):
        memory[slot + 1 + i] = values[i]
    memory[OBS_WAITING] = waiting + 1
    return TAKEN


@kernel
def correct(p, settings, memory, counts, state, stamp: float, period: float) -> None:
    """After the model integrated the period ending at ``stamp`` (s; ``period`` s long) into ``state``
    (packed, in place): grow the covariance over the period, then apply the measurements waiting whose
    stamps lie in it, in stamp order (see the module doc); ``p`` (the constants) takes the adapted
    parameters."""
    cov = np.empty((FILTER_SIZE, FILTER_SIZE))
    for i in range(FILTER_SIZE):
        for j in range(FILTER_SIZE):
            cov[i, j] = memory[OBS_COVARIANCE + FILTER_SIZE * i + j]
    _propagate(p, settings, memory, state, cov, period)
    end = stamp + BOUNDARY_TOLERANCE * period
    while memory[OBS_WAITING] > 0:
        first = int(memory[OBS_FIRST])
        slot = OBS_SLOTS + OBS_SLOT * first
        if memory[slot] > end:
            break
        _apply(p, settings, memory, counts, state, cov, stamp, memory[slot], memory[slot + 1:slot + OBS_SLOT])
        memory[OBS_FIRST] = (first + 1) % OBS_BUFFER_SLOTS
        memory[OBS_WAITING] -= 1
    for i in range(FILTER_SIZE):
        for j in range(FILTER_SIZE):
            memory[OBS_COVARIANCE + FILTER_SIZE * i + j] = cov[i, j]
    memory[OBS_SPEED] = odometry_from_state(state[Q:Q + 4], state[QD:QD + 4])[3]


@kernel
def _propagate(p, settings, memory, state, cov, period: float) -> None:
    """cov ← F·cov·Fᵀ + noise·period over one period (a parameter not excited is held)."""
    c = constants(p)
    _, _, yaw, v, _, _ = odometry_from_state(state[Q:Q + 4], state[QD:QD + 4])
    accel = 0.0 if math.isnan(memory[OBS_SPEED]) else (v - memory[OBS_SPEED]) / period
    mass = c.m1 + c.m2
    direction = 1.0 if v > 0.0 else -1.0
    excited_mu = settings[OBS_ADAPT] != 0.0 and abs(v) > settings[OBS_MIN_SPEED]
    excited_m1 = settings[OBS_ADAPT + 1] != 0.0 and abs(accel) > settings[OBS_MIN_ACCEL]
    slip, rate = lateral_friction_rate(c, state) if settings[OBS_ADAPT + 2] != 0.0 else (0.0, (0.0, 0.0, 0.0, 0.0))
    excited_mu_n = slip > settings[OBS_MIN_SLIP]
    jac = np.zeros((FILTER_SIZE, FILTER_SIZE))
    for i in range(FILTER_SIZE):
        jac[i, i] = 1.0
    s, co = math.sin(yaw), math.cos(yaw)
    jac[FX, FYAW], jac[FX, FV] = -period * v * s, period * co
    jac[FY, FYAW], jac[FY, FV] = period * v * co, period * s
    jac[FYAW, FW] = period
    if excited_mu:
        jac[FV, FMU] = -period * direction * (state[NORMAL] + state[NORMAL + 1] + state[NORMAL + 2]) / mass
    if excited_m1:
        jac[FV, FM1] = -period * (c.mu * c.g * direction + accel) / mass
    if excited_mu_n:               # the frame-0 accelerations of the slide's friction, in base_link's forward axis
        jac[FV, FMUN] = period * (-s * rate[0] + co * rate[1])
        jac[FW, FMUN] = period * rate[2]
    half = np.zeros((FILTER_SIZE, FILTER_SIZE))
    for i in range(FILTER_SIZE):
        for k in range(FILTER_SIZE):
            if jac[i, k] != 0.0:
                for j in range(FILTER_SIZE):
                    half[i, j] += jac[i, k] * cov[k, j]
    for i in range(FILTER_SIZE):
        for j in range(FILTER_SIZE):
            total = 0.0
            for k in range(FILTER_SIZE):
                total += half[i, k] * jac[j, k]
            cov[i, j] = total
    for i in range(FMU):
        cov[i, i] += settings[OBS_PROCESS_NOISE + i] * period
    for k, excited in ((FMU, excited_mu), (FM1, excited_m1), (FMUN, excited_mu_n)):
        if excited:
            cov[k, k] += settings[OBS_PROCESS_NOISE + k] * period
            limit = settings[OBS_INITIAL_VARIANCE + k]
            if cov[k, k] > limit:       # never less sure than at the start: scale its row and column
                scale = math.sqrt(limit / cov[k, k])
                for i in range(FILTER_SIZE):
                    cov[k, i] *= scale
                    cov[i, k] *= scale
        else:                           # held: no information flows to or from it
            for i in range(FILTER_SIZE):
                if i != k:
                    cov[k, i] = 0.0
                    cov[i, k] = 0.0


@kernel
def _apply(p, settings, memory, counts, state, cov, stamp: float, measured_at: float, values) -> None:
    """One measurement (stamped ``measured_at``, carried by its own twist to ``stamp``): gated, or applied."""
    ahead = stamp - measured_at
    sm, cm = math.sin(values[2]), math.cos(values[2])
    measured = np.empty(MEASURED)
    measured[FX] = values[0] + ahead * (cm * values[3] - sm * values[4])
    measured[FY] = values[1] + ahead * (sm * values[3] + cm * values[4])
    measured[FYAW] = values[2] + ahead * values[5]
    measured[FV], measured[FW] = values[3], values[5]
    noise = np.zeros((MEASURED, MEASURED))
    _measurement_noise(values, noise)
    for i in range(MEASURED):
        noise[i, i] = max(noise[i, i], settings[OBS_VARIANCE_FLOOR + i])
    x, y, yaw, v, _, w = odometry_from_state(state[Q:Q + 4], state[QD:QD + 4])
    innovation = np.empty(MEASURED)
    innovation[FX], innovation[FY], innovation[FV], innovation[FW] = (
        measured[FX] - x, measured[FY] - y, measured[FV] - v, measured[FW] - w)
    turn = measured[FYAW] - yaw
    innovation[FYAW] = turn - 2.0 * math.pi * math.floor((turn + math.pi) / (2.0 * math.pi))   # in [−π, π)
    spread = np.empty((MEASURED, MEASURED))
    for i in range(MEASURED):
        for j in range(MEASURED):
            spread[i, j] = cov[i, j] + noise[i, j]
    inverse = np.empty((MEASURED, MEASURED))
    solvable = _inverse_spd(spread, inverse)
    weighted = np.zeros(MEASURED)
    for i in range(MEASURED):
        for j in range(MEASURED):
            weighted[i] += inverse[i, j] * innovation[j]
    distance = 0.0
    for i in range(MEASURED):
        distance += innovation[i] * weighted[i]
    memory[OBS_LAST_STAMP] = measured_at
    if not (solvable and distance <= settings[OBS_GATE]):
        counts[OBS_GATED] += 1
        memory[OBS_GATED_RUN] += 1.0
        if memory[OBS_GATED_RUN] < settings[OBS_RESYNC_AFTER]:
            return
        counts[OBS_RESYNCS] += 1       # the model is lost: take the measurement as it is
        _move(p, state, innovation, np.zeros(ADAPTED), settings)
        for i in range(FILTER_SIZE):
            for j in range(FILTER_SIZE):
                if i < MEASURED or j < MEASURED:
                    cov[i, j] = noise[i, j] if i < MEASURED and j < MEASURED else 0.0
        memory[OBS_GATED_RUN] = 0.0
        return
    memory[OBS_GATED_RUN] = 0.0
    counts[OBS_APPLIED] += 1
    gain = np.zeros((FILTER_SIZE, MEASURED))              # cov·Hᵀ·S⁻¹ (H picks the measured states)
    for i in range(FILTER_SIZE):
        for j in range(MEASURED):
            for k in range(MEASURED):
                gain[i, j] += cov[i, k] * inverse[k, j]
    step = np.zeros(FILTER_SIZE)
    for i in range(FILTER_SIZE):
        for j in range(MEASURED):
            step[i] += gain[i, j] * innovation[j]
    updated = np.empty((FILTER_SIZE, FILTER_SIZE))        # (I − K·H)·cov
    for i in range(FILTER_SIZE):
        for j in range(FILTER_SIZE):
            total = cov[i, j]
            for k in range(MEASURED):
                total -= gain[i, k] * cov[k, j]
            updated[i, j] = total
    for i in range(FILTER_SIZE):
        for j in range(FILTER_SIZE):
            cov[i, j] = 0.5 * (updated[i, j] + updated[j, i])
    _move(p, state, step[:MEASURED], step[MEASURED:], settings)


@kernel
def _inverse_spd(a, out) -> bool:
    """out = a⁻¹ of a symmetric positive definite ``a`` (MEASURED²) by Cholesky; False if it is not one."""
    n = MEASURED
    low = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            total = a[i, j]
            for k in range(j):
                total -= low[i, k] * low[j, k]
            if i == j:
                if not total > 0.0:
                    return False
                low[i, i] = math.sqrt(total)
            else:
                low[i, j] = total / low[j, j]
    inv_low = np.zeros((n, n))                 # L⁻¹, lower triangular
    for i in range(n):
        inv_low[i, i] = 1.0 / low[i, i]
        for j in range(i):
            total = 0.0
            for k in range(j, i):
                total -= low[i, k] * inv_low[k, j]
            inv_low[i, j] = total / low[i, i]
    for i in range(n):                         # a⁻¹ = L⁻ᵀ·L⁻¹
        for j in range(n):
            total = 0.0
            for k in range(max(i, j), n):
                total += inv_low[k, i] * inv_low[k, j]
            out[i, j] = total
    return True


@kernel
def _measurement_noise(values, noise) -> None:
    """The 5×5 covariance of x, y, yaw, v_forward, yaw_rate from a measurement's pose and twist blocks."""
    for i in range(3):
        for j in range(3):
            noise[i, j] = values[MEASUREMENT_POSE_COV + 3 * i + j]
    twist = (0, 2)                 # v_forward, yaw_rate in the twist block (v_left is not used)
    for a in range(2):
        for b in range(2):
            noise[3 + a, 3 + b] = values[MEASUREMENT_TWIST_COV + 3 * twist[a] + twist[b]]


@kernel
def _move(p, state, motion, parameters, settings) -> None:
    """Move ``state`` by ``motion`` (x, y, yaw, v_forward, yaw_rate; m, rad, m/s, rad/s) and the adapted
    parameters in ``p`` by ``parameters`` (mu, m1, mu_n), clamped to their bounds. The sideways velocity and
    the caster angle stay; the swivel rate changes as the rolling constraint demands."""
    c = constants(p)
    theta_w = state[Q + 2]
    s, co = math.sin(theta_w), math.cos(theta_w)
    xd, yd = state[QD], state[QD + 1]
    forward, right = -s * xd + co * yd, co * xd + s * yd
    x, y = odom_from_frame0(state[Q], state[Q + 1])
    state[Q], state[Q + 1] = frame0_from_odom(x + motion[FX], y + motion[FY])
    theta_w += motion[FYAW]
    state[Q + 2] = theta_w
    forward += motion[FV]
    s, co = math.sin(theta_w), math.cos(theta_w)
    state[QD], state[QD + 1] = -s * forward + co * right, co * forward + s * right
    state[QD + 2] += motion[FW]
    state[QD + THETA_C] += swivel_rate(c, state[Q + THETA_C], motion[FV], motion[FW])
    for j in range(ADAPTED):
        if settings[OBS_ADAPT + j] != 0.0:
            at = P_MU if j == 0 else (P_M1 if j == 1 else P_MUN)
            p[at] = min(max(p[at] + parameters[j], settings[OBS_BOUNDS + 2 * j]), settings[OBS_BOUNDS + 2 * j + 1])


_require = partial(check_number, InvalidObserverParameterError)
