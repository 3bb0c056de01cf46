"""identify: fit a walker's parameters to its own bags of handle wrenches and measured motion (ROS-free core).

The model is driven by each bag's recorded wrenches exactly as ``offline`` drives it: the bag is read by
``wrench_input.wrench_samples`` and run once through ``engine.loop.run_loop``, whose ticks give the grid of
model steps and the wrenches each tick integrated (zero-order hold, drops, stale handles, mounting
rotation). The physics of the runner's rules does not depend on the parameters, so that grid is fixed;
the fit then re-runs the model steps (``integrator.step_packed``, the kernel of every step) on it.

Open-loop drift must not dominate the residuals, so the bag is cut into segments of a few seconds, each
started from the measured state (pose and speed from a local linear fit of the truth around its start,
the caster trailing the last measured direction of travel). Residuals are the differences truth −
model at every truth sample of a segment, in pose (x, y, yaw) and, where the truth has a twist, in
velocity (v_forward, v_left, yaw_rate), each divided by its SCALES entry; the directions in which a
segment's residuals move with its (noisy) start state are projected out (START_STEPS).

Frames: the truth (nav_msgs/Odometry or geometry_msgs/PoseStamped, REP 105: odom x = y_w, y = −x_w,
yaw = θ_w, twist in base_link) is aligned so that its first pose is the origin of the model's odom
frame at heading 0. Times are seconds on the bag's clock (wrench receive times, truth header stamps).
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import yaml
from scipy.optimize import least_squares

from walker_dynamics.bags import BagReader, BagWriter, message_class
from walker_dynamics.bags.bulk import pack_records
from walker_dynamics.bags.cdr import LITTLE_ENDIAN_HEADER, CdrLayout, cdr_string
from walker_dynamics.engine import HANDLES, RunnerConfig
from walker_dynamics.engine import rules
from walker_dynamics.engine.loop import INFO_STAMP, INFO_TIME_RESET, run_loop, tick_values_of
from walker_dynamics.nodes.messages import WRENCH_TOPICS, OutputConfig, TickEncoder
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.model.frames import TICK_VALUES
from walker_dynamics.model.integrator import OK, STATE_SIZE, step_packed
from walker_dynamics.tools import backends
from walker_dynamics.tools.ticks import Ticks
from walker_dynamics.tools.wrench_input import wrench_samples
from walker_dynamics.scenario import Scenario

LOG = logging.getLogger('identify')
"""Warnings about the bags (stderr, without a logging configuration)."""
TRUTH_TYPES = ('nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped')
"""Message types a truth topic may have."""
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
SCALES = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.02])
"""What one unit of residual is worth: x, y (m), yaw (rad), v_forward, v_left (m/s), yaw_rate (rad/s)."""
ERROR_COLUMNS = ('x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate')
F_SCALE = 2.0
"""soft_l1 loss: residuals beyond this many SCALES count linearly, not quadratically."""
DIFF_STEP = 1e-3
"""Forward-difference step of the Jacobian, relative to the fitted variable (stick-slip switching makes
the residuals rough on finer scales)."""
START_WINDOW = 0.1
"""s, half width of the local linear fit of the truth that gives a segment's start state."""
TRAIL_SPEED = 0.05
"""m/s: the caster's direction is taken from truth samples where the swivel axis moves faster."""
SLIDE_SPEED = 0.05
"""m/s: a truth lateral speed |v_left| above this is a slide (mu_n is then fitted by default)."""
CALM_YAW_RATE = 1.0
"""rad/s: a segment starts only where the truth has turned slower than this and not slid for SETTLE s:
the caster then trails its direction of travel and the start state needs no sideways speed."""
SETTLE = 0.5
"""s, see CALM_YAW_RATE."""
MIN_WRENCH_SAMPLES = 50
MIN_TRUTH_SAMPLES = 20
MIN_MOTION = (0.05, 0.05)
"""A truth that moves less than 0.05 m and turns less than 0.05 rad never moves."""
START_STEPS = (0.005, 0.005, 0.005, 0.01, 0.01)
"""Steps of a start state's x_w, y_w (m), θ_w (rad), speed (m/s) and yaw rate (rad/s) whose effect on its
segment the fit projects out of the residuals: the measured start state is noisy, and the parameters must
not be bent to explain its errors (computed once, with the start parameters)."""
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


class IdentifyInputError(ValueError):
    """The bags or the request cannot be fitted; the message says why in one line."""


@dataclass(frozen=True)
class Truth:
    """Measured motion, aligned: t (s, bag clock), pose (n, 3: x, y, yaw unwrapped; m, rad) in the model's
    odom frame, twist (n, 3: v_forward, v_left m/s, yaw_rate rad/s, base_link) measured or, for a pose-only
    truth (``has_twist`` False), differentiated from the poses."""

    t: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    has_twist: bool
    msgtype: str


@dataclass(frozen=True)
class BagData:
    """One bag ready to fit: the model-step grid (t: s of the state after each tick, steps per tick, the
    12 wrenches it integrated), the truth, and the segments (first tick, last tick, truth rows [i0, i1),
    start state (x_w, y_w, θ_w, θ_c, speed, yaw_rate))."""

    name: str
    t: np.ndarray
    steps: np.ndarray
    used: np.ndarray
    dt: float
    truth: Truth
    segments: tuple[tuple[int, int, int, int, tuple[float, ...]], ...]
    model_slides: bool

    @property
    def slides(self) -> bool:
        """The truth slides sideways, or the start model does somewhere in the bag."""
        return self.model_slides or bool(self.truth.has_twist and np.any(np.abs(self.truth.twist[:, 1]) > SLIDE_SPEED))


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


def read_truth(reader: BagReader, topic: str) -> Truth:
    """The truth topic of a bag, sorted by header stamp, checked and aligned (see Truth)."""
    info = reader.topics.get(topic)
    if info is None:
        raise IdentifyInputError(f'{reader.path}: no truth topic {topic} (topics: {", ".join(sorted(reader.topics))})')
    if info.msgtype not in TRUTH_TYPES:
        raise IdentifyInputError(f'{reader.path}: truth topic {topic} is {info.msgtype}, not one of {TRUTH_TYPES}')
    odometry = info.msgtype == TRUTH_TYPES[0]
    rows = []
    for message in reader.messages({topic: message_class(info.msgtype)}):
        msg = reader.decode(message)
        if msg is None:
            continue
        pose = msg.pose.pose if odometry else msg.pose
        o = pose.orientation
        yaw = math.atan2(2.0 * (o.w * o.z + o.x * o.y), 1.0 - 2.0 * (o.y * o.y + o.z * o.z))
        twist = (msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.angular.z) if odometry else ()
        rows.append((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, pose.position.x, pose.position.y,
                     yaw, *twist))
    data = np.array(rows, dtype=float).reshape(len(rows), 7 if odometry else 4)
    if not np.all(np.isfinite(data)):
        raise IdentifyInputError(f'{reader.path}: truth topic {topic} holds non-finite values')
    backwards = int(np.count_nonzero(np.diff(data[:, 0]) < 0.0))
    if backwards:
        LOG.warning(f'{reader.path}: {backwards} truth stamps on {topic} go back in time: the samples are sorted '
                    'by header stamp (a sensor clock that jumped?)')
    data = data[np.argsort(data[:, 0], kind='stable')]
    data = data[np.concatenate(([True], np.diff(data[:, 0]) > 0.0))] if len(data) else data
    if len(data) < MIN_TRUTH_SAMPLES:
        raise IdentifyInputError(f'{reader.path}: too few truth samples on {topic} ({len(data)}, need '
                                 f'{MIN_TRUTH_SAMPLES})')
    t = data[:, 0]
    yaw = np.unwrap(data[:, 3])
    c, s = math.cos(yaw[0]), math.sin(yaw[0])
    dx, dy = data[:, 1] - data[0, 1], data[:, 2] - data[0, 2]
    pose = np.column_stack((c * dx + s * dy, -s * dx + c * dy, yaw - yaw[0]))
    displacement = float(np.ptp(np.hypot(pose[:, 0], pose[:, 1])))
    if displacement < MIN_MOTION[0] and np.ptp(pose[:, 2]) < MIN_MOTION[1]:
        raise IdentifyInputError(f'{reader.path}: the truth on {topic} never moves ({displacement:.3f} m from '
                                 f'its start at most, {np.ptp(pose[:, 2]):.3f} rad of heading; needs '
                                 f'{MIN_MOTION[0]:g} m or {MIN_MOTION[1]:g} rad)')
    if odometry:
        twist = data[:, 4:7]
    else:
        vx, vy, yaw_rate = local_slopes(t, pose, START_WINDOW).T
        heading = pose[:, 2]
        twist = np.column_stack((np.cos(heading) * vx + np.sin(heading) * vy,
                                 -np.sin(heading) * vx + np.cos(heading) * vy, yaw_rate))
    return Truth(t, pose, twist, odometry, info.msgtype)


def local_slopes(t: np.ndarray, values: np.ndarray, half: float) -> np.ndarray:
    """d(values)/dt at each sample: the slope of a least-squares line through the samples within ±half s
    (a smoothing derivative for a pose-only truth); rows of values' columns."""
    lo, hi = np.searchsorted(t, t - half), np.searchsorted(t, t + half, side='right')
    tau = t - t[0]

    def window_sum(column):
        total = np.concatenate(([0.0], np.cumsum(column)))
        return total[hi] - total[lo]

    n, st, stt = hi - lo, window_sum(tau), window_sum(tau * tau)
    denominator = n * stt - st * st
    out = np.zeros(values.shape)
    ok = denominator > 1e-12 * np.maximum(n * stt, 1e-300)
    for j in range(values.shape[1]):
        slope = (n * window_sum(tau * values[:, j]) - st * window_sum(values[:, j]))
        out[ok, j] = slope[ok] / denominator[ok]
    return out


def load_bag(path: str | Path, truth_topic: str, params: WalkerParams, runner: RunnerConfig,
             segment_s: float) -> BagData:
    """Read a bag, run it once through ``run_loop`` (the tick grid; slides of the start model) and cut it
    into segments of ``segment_s`` s; raises IdentifyInputError for bags that cannot be fitted."""
    with BagReader(path, gap_s=runner.input_timeout) as reader:
        truth = read_truth(reader, truth_topic)
        samples = wrench_samples(reader)
    loop = run_loop(WalkerModel(params), runner, *samples)
    last = loop.counts[-1] if len(loop) else np.zeros(rules.COUNTS_SIZE, np.int64)
    accepted = int(last[rules.ACCEPTED_COUNT] + last[6 + rules.ACCEPTED_COUNT])
    if accepted < MIN_WRENCH_SAMPLES:
        raise IdentifyInputError(f'{path}: too few usable wrench samples ({accepted} of {len(samples[0])}, need '
                                 f'{MIN_WRENCH_SAMPLES}; non-finite and absurd ones are dropped)')
    if np.any(loop.info[:, INFO_TIME_RESET]):
        raise IdentifyInputError(f'{path}: the bag clock jumps back; split the bag there')
    stamps = loop.info[:, INFO_STAMP]
    periods = np.concatenate(([0], np.rint(np.diff(stamps) / runner.period).astype(np.int64)))
    keep = np.flatnonzero((periods > 0) | (np.arange(len(periods)) == 0))
    t, steps, used = stamps[keep], periods[keep] * runner.substeps, np.ascontiguousarray(loop.used[keep])
    slides = bool(np.any(loop.states[:, 16:18] == 0.0))
    segments = _segments(t, truth, params, segment_s)
    if sum(i1 - i0 for _, _, i0, i1, _ in segments) < MIN_TRUTH_SAMPLES:
        raise IdentifyInputError(f'{path}: too few truth samples overlap the wrenches (need {MIN_TRUTH_SAMPLES} in '
                                 f'segments of {segment_s:g} s)')
    return BagData(Path(path).name, t, steps, used, runner.dt, truth, tuple(segments), slides)


def _segments(t: np.ndarray, truth: Truth, params: WalkerParams, segment_s: float) -> list:
    """Segments of about ``segment_s`` s on the tick grid ``t`` inside the truth's time span. A segment
    starts at the first tick from its nominal start on where the truth is settled (see CALM_YAW_RATE);
    it needs 3 truth samples."""
    out = []
    nominal = max(t[0], truth.t[0] + START_WINDOW)
    end_of_data = min(t[-1], truth.t[-1])
    unsettled = truth.t[(np.abs(truth.twist[:, 1]) > SLIDE_SPEED) | (np.abs(truth.twist[:, 2]) > CALM_YAW_RATE)]
    while nominal < end_of_data:
        end = min(nominal + segment_s, end_of_data)
        a, start = int(np.searchsorted(t, nominal)), None
        while a < len(t) and t[a] < end:
            first = np.searchsorted(unsettled, t[a] - SETTLE)
            if first == len(unsettled) or unsettled[first] > t[a] + START_WINDOW:
                start = start_state(truth, t[a], params)
                if start is not None:
                    break
            a += 1
        nominal += segment_s
        b = int(np.searchsorted(t, end, side='right')) - 1
        if start is None or b <= a:
            continue
        i0, i1 = int(np.searchsorted(truth.t, t[a], side='right')), int(np.searchsorted(truth.t, t[b], side='right'))
        if i1 - i0 >= 3:
            out.append((a, b, i0, i1, start))
    return out


def start_state(truth: Truth, t0: float, params: WalkerParams) -> Optional[tuple[float, ...]]:
    """(x_w, y_w, θ_w, θ_c, speed, yaw_rate) at ``t0`` s for ``WalkerModel.initial_state``: pose and twist
    from a local linear fit over ±START_WINDOW, the caster trailing the swivel axis's last measured motion
    faster than TRAIL_SPEED (θ_c = π before any). None without 3 truth samples in the window."""
    near = np.flatnonzero(np.abs(truth.t - t0) <= START_WINDOW)
    if len(near) < 3:
        return None
    basis = np.column_stack((np.ones(len(near)), truth.t[near] - t0))
    values = np.column_stack((truth.pose[near], truth.twist[near]))
    x, y, yaw, v_forward, _, yaw_rate = np.linalg.lstsq(basis, values, rcond=None)[0][0]
    before = truth.t <= t0
    v_right, v_ahead = -truth.twist[before, 1] - truth.twist[before, 2] * params.y_c, \
        truth.twist[before, 0] + truth.twist[before, 2] * params.x_c
    moving = np.flatnonzero(np.hypot(v_right, v_ahead) > TRAIL_SPEED)
    theta_c = math.atan2(-v_right[moving[-1]], -v_ahead[moving[-1]]) if len(moving) else math.pi
    return (-y, x, yaw, theta_c, v_forward, yaw_rate)


def segment_errors(model: WalkerModel, bag: BagData, segment: int, start: Optional[Sequence[float]] = None
                   ) -> np.ndarray:
    """truth − model (rows of ERROR_COLUMNS) at the truth samples of one segment, the model started from
    the segment's start state (or ``start``) and stepped on the bag's tick grid with the wrenches each
    tick used."""
    a, b, i0, i1, measured = bag.segments[segment]
    start = measured if start is None else start
    state = model.initial_state(*start).packed.copy()
    after = np.empty(STATE_SIZE)
    states = np.empty((b - a + 1, STATE_SIZE))
    states[0] = state
    p, dt, used, steps = model.constants, bag.dt, bag.used, bag.steps
    for row in range(1, b - a + 1):
        wrenches = used[a + row]
        for _ in range(steps[a + row]):
            if step_packed(p, state, wrenches, dt, after) != OK:
                break                      # as the runner: keep the state, end the tick
            state, after = after, state
        states[row] = state
    values = tick_values_of(states)
    times = bag.t[a:b + 1]
    model_at = np.column_stack([np.interp(bag.truth.t[i0:i1], times, values[:, TICK_VALUES.index(name)])
                                for name in ERROR_COLUMNS])
    errors = np.column_stack((bag.truth.pose[i0:i1], bag.truth.twist[i0:i1])) - model_at
    errors[:, 2] = (errors[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return errors


def start_sensitivity(model: WalkerModel, bag: BagData, segment: int, columns: Sequence[int]) -> np.ndarray:
    """An orthonormal basis (rows × ≤ 5) of the ways the segment's scaled residuals move when its start
    state moves by START_STEPS (forward differences)."""
    start = bag.segments[segment][4]
    reference = (segment_errors(model, bag, segment) / SCALES)[:, columns].ravel()
    moves = []
    for index, step in zip((0, 1, 2, 4, 5), START_STEPS):
        moved = list(start)
        moved[index] += step
        moves.append(((segment_errors(model, bag, segment, moved) / SCALES)[:, columns].ravel() - reference) / step)
    u, singular, _ = np.linalg.svd(np.column_stack(moves), full_matrices=False)
    return u[:, singular > 1e-6 * max(singular.max(), 1e-300)]


def bag_errors(model: WalkerModel, bag: BagData, segments: Sequence[int]) -> np.ndarray:
    """``segment_errors`` of the given segments, stacked."""
    return np.concatenate([segment_errors(model, bag, k) for k in segments]) if len(segments) else np.zeros((0, 6))


def full_errors(model: WalkerModel, bag: BagData) -> np.ndarray:
    """truth − model at every truth sample of a bag (NaN rows outside the segments), for reports and plots."""
    return spread(bag, bag_errors(model, bag, range(len(bag.segments))))


def spread(bag: BagData, stacked: np.ndarray) -> np.ndarray:
    """The stacked errors of all a bag's segments on the rows of its truth samples (NaN outside)."""
    out = np.full((len(bag.truth.t), 6), np.nan)
    at = 0
    for _, _, i0, i1, _ in bag.segments:
        out[i0:i1] = stacked[at:at + i1 - i0]
        at += i1 - i0
    return out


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


def residual_columns(bag: BagData) -> list[int]:
    """Error columns that count: the pose, and the twist where it is measured."""
    return [0, 1, 2, 3, 4, 5] if bag.truth.has_twist else [0, 1, 2]


class Evaluator:
    """truth − model of all bags for many parameter vectors at once, on a ``tools.backends`` backend
    (``jobs`` local processes or the Dask cluster at ``scheduler``; each worker holds the bags and
    computes the blocks of a few segments) or in this process."""

    def __init__(self, bags: list[BagData], parametrisation: Parametrisation, jobs: int,
                 scheduler: Optional[str] = None):
        self.bags = bags
        self._backend = backends.backend(jobs, scheduler)
        self._shared = (bags, parametrisation)
        workers = self._backend.workers
        total = sum(len(bag.segments) for bag in bags)
        per_unit = max(1, math.ceil(total / (4 * workers))) if workers > 1 else total
        self.units = [(b, tuple(range(k, min(k + per_unit, len(bag.segments)))))
                      for b, bag in enumerate(bags) for k in range(0, len(bag.segments), per_unit)]
        self.evaluations = 0
        self.segment_runs = 0
        self.columns = [residual_columns(bag) for bag in bags]
        rows = [(segment[3] - segment[2]) * len(columns)
                for bag, columns in zip(bags, self.columns) for segment in bag.segments]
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


def rms(errors: Sequence[np.ndarray]) -> dict[str, float]:
    """RMS position (m), heading (rad) and speed (v_forward, m/s) error over the segment samples of all bags."""
    e = np.concatenate(errors)
    e = e[~np.isnan(e[:, 0])]
    return {'position': float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
            'heading': float(np.sqrt(np.mean(e[:, 2] ** 2))), 'speed': float(np.sqrt(np.mean(e[:, 3] ** 2)))}


def overlay_yaml(result: FitResult, node_name: str = 'model_node') -> str:
    """The parameters overlay: ``<node_name>: ros__parameters: model: {...}`` with the determined values
    (6 significant digits), for WalkerParams.from_yaml / offline / model_node after the start files."""
    values = {name: float(f'{value:.6g}') for name, value in result.determined.items()}
    skipped = [p.name for p in result.params if p.status == 'undetermined']
    header = '# Walker parameters identified from bags (walker_dynamics identify); load after the start files.\n'
    weak = [p.name for p in result.params if p.status == 'poorly determined']
    if skipped:
        header += f'# Not determined by the bags, left out: {", ".join(skipped)}\n'
    if weak:
        header += f'# Poorly determined (see report.md): {", ".join(weak)}\n'
    if not result.converged:
        header += '# The fit did NOT converge (see report.md)\n'
    return header + yaml.safe_dump({node_name: {'ros__parameters': {'model': values}}}, sort_keys=False)


def report_text(result: FitResult, truth_topic: str, params_files: Sequence[str], segment_s: float) -> str:
    """The fit report, markdown."""
    lines = ['# Walker parameter identification', '',
             f'Start parameters: {" + ".join(map(str, params_files))}; truth topic `{truth_topic}`; segments of '
             f'{segment_s:g} s restarted from the measured state.', '',
             '| bag | truth | samples | segments | duration |',
             '|---|---|---|---|---|']
    for bag in result.bags:
        lines.append(f'| {bag.name} | {bag.truth.msgtype} | {len(bag.truth.t)} | {len(bag.segments)} | '
                     f'{bag.t[-1] - bag.t[0]:.1f} s |')
    verdict = 'converged' if result.converged else '**did NOT converge**'
    lines += ['', f'Fit: {verdict} ({result.message}); {result.evaluations} parameter sets evaluated, '
              f'{result.segment_runs} segment runs of the model.', '',
              '| parameter | start | fitted | ± standard error | relative | ± segment-clustered | effect of 10 % '
              '| verdict |', '|---|---|---|---|---|---|---|---|']
    for p in result.params:
        relative = p.se / abs(p.value) if p.value else math.inf
        lines.append(f'| {p.name} | {p.start:.6g} | {p.value:.6g} | {p.se:.3g} | {relative:.1%} | {p.se_segments:.3g} '
                     f'| {p.effect:.1%} | {p.status} |')
    lines += ['', 'Correlation matrix (NaN: undetermined):', '', '| | ' + ' | '.join(p.name for p in result.params)
              + ' |', '|---' * (len(result.params) + 1) + '|']
    for p, row in zip(result.params, result.correlation):
        lines.append(f'| {p.name} | ' + ' | '.join(f'{v:+.3f}' for v in row) + ' |')
    before, after = rms(result.errors_before), rms(result.errors_after)
    lines += ['', '| RMS error over the segments | before | after |', '|---|---|---|',
              f'| position | {before["position"]:.4f} m | {after["position"]:.4f} m |',
              f'| heading | {math.degrees(before["heading"]):.3f} deg | {math.degrees(after["heading"]):.3f} deg |',
              f'| speed | {before["speed"]:.4f} m/s | {after["speed"]:.4f} m/s |', '']
    notes = result.notes or ['every fitted parameter is determined']
    lines += ['What the bags determine:', ''] + [f'- {note}' for note in notes]
    lines += ['', 'Standard errors: (JᵀJ)⁻¹ scaled by the residual variance assumes independent residuals, but the '
              'errors inside a segment are correlated (open-loop drift), so it is a lower bound; the segment-clustered '
              'one treats each segment as one independent observation. Verdicts use the larger. "Effect of 10 %": '
              'how much a 10 % change of the value changes the residual norm, relative to the misfit left after the '
              f'fit; below {WEAK_EFFECT:.0%} a value is called poorly determined whatever its standard error. Neither '
              'covers a bias from model errors.']
    return '\n'.join(lines) + '\n'


def plot_fit(result: FitResult, out_dir: Path, limit: int = 8) -> list[Path]:
    """One PNG per bag (the first ``limit``): truth vs model paths before and after, errors over time."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    written = []
    for index, bag in enumerate(result.bags[:limit]):
        figure, axes = plt.subplots(2, 2, figsize=(12, 8))
        truth, t = bag.truth, bag.truth.t - bag.truth.t[0]
        axes[0, 0].plot(truth.pose[:, 0], truth.pose[:, 1], 'k-', lw=1.5, label='truth')
        for errors, style, label in ((result.errors_before[index], 'r:', 'model before'),
                                     (result.errors_after[index], 'b-', 'model after')):
            model = truth.pose[:, :2] - errors[:, :2]
            axes[0, 0].plot(model[:, 0], model[:, 1], style, lw=1, label=label)
            axes[0, 1].plot(t, np.hypot(errors[:, 0], errors[:, 1]), style, lw=1, label=label)
            axes[1, 0].plot(t, np.degrees(errors[:, 2]), style, lw=1, label=label)
            axes[1, 1].plot(t, errors[:, 3], style, lw=1, label=label)
        for (_, _, i0, _, _) in bag.segments:
            axes[0, 1].axvline(t[i0], color='0.85', lw=0.5)
        axes[0, 0].set(xlabel='x (m, odom)', ylabel='y (m)', title=f'{bag.name}: path (segments restarted)')
        axes[0, 0].axis('equal')
        axes[0, 1].set(xlabel='t (s)', ylabel='m', title='position error')
        axes[1, 0].set(xlabel='t (s)', ylabel='deg', title='heading error')
        axes[1, 1].set(xlabel='t (s)', ylabel='m/s', title='speed error (v_forward)')
        for axis in axes.flat:
            axis.legend(loc='best', fontsize=8)
            axis.grid(True, alpha=0.3)
        figure.tight_layout()
        path = out_dir / f'fit_{index:02d}_{Path(bag.name).stem}.png'
        figure.savefig(path, dpi=90)
        plt.close(figure)
        written.append(path)
    return written


@dataclass(frozen=True)
class TruthNoise:
    """Gaussian noise of a synthetic truth: position (m), yaw (rad), speeds (m/s and rad/s)."""

    position: float = 0.002
    yaw: float = 0.005
    speed: float = 0.01


def scenario_samples(scenario: Scenario, start_s: float = 1000.0) -> tuple[np.ndarray, ...]:
    """A scenario's noisy handle wrenches (``noisy_wrench_at`` at its rate) as ``run_loop``'s arrays:
    receive time (ns), handle, header stamp (s), wrench; both handles sampled at the same instants."""
    rng = scenario.rng()
    times = np.arange(0.0, scenario.duration, 1.0 / scenario.rate_hz)
    wrenches = np.array([w for t in times for w in scenario.noisy_wrench_at(t, rng)]).reshape(2 * len(times), 6)
    stamps = np.repeat(start_s + times, 2)
    return np.rint(stamps * 1e9).astype(np.int64), np.tile([0, 1], len(times)), stamps, wrenches


def write_synthetic_bag(path: str | Path, samples: tuple[np.ndarray, ...], params: WalkerParams,
                        runner: RunnerConfig, *, truth_rate: float = 50.0, noise: TruthNoise = TruthNoise(),
                        seed: int = 0, truth_topic: str = '/walker/truth_odom') -> None:
    """A bag of the wrench samples (``run_loop``'s arrays) and the odometry of the model with ``params``
    driven by them (``run_loop``), every ``rate_hz/truth_rate``-th published tick, plus Gaussian noise:
    what ``identify`` needs, from known parameters."""
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    times_ns, handles, stamps, wrenches = samples
    loop = run_loop(WalkerModel(params), runner, times_ns, handles, stamps, wrenches)
    ticks = Ticks.of(loop, 0.0)
    every = max(1, int(round(runner.rate_hz / truth_rate)))
    values = ticks.values[::every].copy()
    noise_rng = np.random.default_rng(seed)
    column = {name: index for index, name in enumerate(TICK_VALUES)}
    for name, sigma in (('x', noise.position), ('y', noise.position), ('yaw', noise.yaw), ('v_forward', noise.speed),
                        ('v_left', noise.speed), ('yaw_rate', noise.speed)):
        values[:, column[name]] += sigma * noise_rng.standard_normal(len(values))
    values[:, column['qz']] = np.sin(values[:, column['yaw']] / 2.0)
    values[:, column['qw']] = np.cos(values[:, column['yaw']] / 2.0)
    sec, nanosec = np.divmod(ticks.stamp_ns[::every], 1_000_000_000)
    odometry = TickEncoder(OutputConfig()).encode_many(sec, nanosec, values)[0]
    messages = [(int(loop.clock_ns[row]), truth_topic, data) for row, data in zip(ticks.published[::every], odometry)]
    for handle, name in enumerate(HANDLES):
        rows = np.flatnonzero(handles == handle)
        frame = f'{name}_load_cell'
        sec, nanosec = np.divmod(np.rint(stamps[rows] * 1e9).astype(np.int64), 1_000_000_000)
        datas = pack_records(CdrLayout().header(frame).primitive('d', 6).compile(),
                             [LITTLE_ENDIAN_HEADER, sec, nanosec, *cdr_string(frame), *wrenches[rows].T])
        messages += [(int(t), WRENCH_TOPICS[name], d) for t, d in zip(times_ns[rows], datas)]
    messages.sort(key=lambda m: m[0])
    with BagWriter(path, storage='mcap') as writer:
        for topic in WRENCH_TOPICS.values():
            writer.add_topic(topic, WrenchStamped)
        writer.add_topic(truth_topic, Odometry)
        writer.write_many([m[1] for m in messages], [m[0] for m in messages], [m[2] for m in messages])
