"""identify_data: the bags of an identification as arrays: the model's tick grid and wrenches, the
measured motion (truth), its segments and their measured start states.

The model is driven by each bag's recorded wrenches exactly as ``offline`` drives it: the bag is read by
``wrench_input.wrench_samples`` and run once through ``engine.loop.run_loop``, whose ticks give the grid of
model steps and the wrenches each tick integrated (zero-order hold, drops, stale handles, mounting
rotation). The physics of the runner's rules does not depend on the parameters, so that grid is fixed;
the fit then re-runs the model steps on it by the runner's own rule of a period (``rules.integrate``).

Frames: the truth (nav_msgs/Odometry or geometry_msgs/PoseStamped, REP 105: odom x = y_w, y = −x_w,
yaw = θ_w, twist in base_link) is aligned so that its first pose is the origin of the model's odom
frame at heading 0. Times are seconds on the bag's clock (wrench receive times, truth header stamps)."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from walker_dynamics.bags import BagReader, message_class
from walker_dynamics.engine import RunnerConfig
from walker_dynamics.engine.layout import ACCEPTED_COUNT, COUNTS_SIZE, HANDLE_COUNTS, INFO_STAMP, INFO_TIME_RESET
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.model.contacts import CASTER_LATERAL, REAR_LATERAL
from walker_dynamics.model.frames import frame0_from_odom
from walker_dynamics.model.layout import STICKING
from walker_dynamics.tools.offline.wrench_input import wrench_samples


LOG = logging.getLogger('identify')
"""Warnings about the bags (stderr, without a logging configuration)."""


TRUTH_TYPES = ('nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped')
"""Message types a truth topic may have."""


START_WINDOW = 0.1
"""s, half width of the local linear fit of the truth that gives a segment's start state."""


TRAIL_SPEED = 0.05
"""m/s: the caster's direction is taken from truth samples where the swivel axis moves faster."""


SLIDE_SPEED = 0.05
"""m/s: a truth lateral speed abs(v_left) above this is a slide (mu_n is then fitted by default)."""


CALM_YAW_RATE = 1.0
"""rad/s: a segment starts only where the truth has turned slower than this and not slid for SETTLE s:
the caster then trails its direction of travel and the start state needs no sideways speed."""


SETTLE = 0.5
"""s, see CALM_YAW_RATE."""


MIN_WRENCH_SAMPLES = 50


MIN_TRUTH_SAMPLES = 20


MIN_MOTION = (0.05, 0.05)
"""A truth that moves less than 0.05 m and turns less than 0.05 rad never moves."""

TRUTH_T, TRUTH_X, TRUTH_Y, TRUTH_YAW, TRUTH_TWIST = 0, 1, 2, 3, slice(4, 7)
"""Columns of the truth rows ``read_truth`` collects: stamp (s), position x, y (m), yaw (rad) and, from an
Odometry truth, its twist (forward m/s, left m/s, yaw rate rad/s)."""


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
    data = np.array(rows, dtype=float).reshape(len(rows), TRUTH_TWIST.stop if odometry else TRUTH_TWIST.start)
    if not np.all(np.isfinite(data)):
        raise IdentifyInputError(f'{reader.path}: truth topic {topic} holds non-finite values')
    backwards = int(np.count_nonzero(np.diff(data[:, TRUTH_T]) < 0.0))
    if backwards:
        LOG.warning(f'{reader.path}: {backwards} truth stamps on {topic} go back in time: the samples are sorted '
                    'by header stamp (a sensor clock that jumped?)')
    data = data[np.argsort(data[:, TRUTH_T], kind='stable')]
    data = data[np.concatenate(([True], np.diff(data[:, TRUTH_T]) > 0.0))] if len(data) else data
    if len(data) < MIN_TRUTH_SAMPLES:
        raise IdentifyInputError(f'{reader.path}: too few truth samples on {topic} ({len(data)}, need '
                                 f'{MIN_TRUTH_SAMPLES})')
    t = data[:, TRUTH_T]
    yaw = np.unwrap(data[:, TRUTH_YAW])
    c, s = math.cos(yaw[0]), math.sin(yaw[0])
    dx, dy = data[:, TRUTH_X] - data[0, TRUTH_X], data[:, TRUTH_Y] - data[0, TRUTH_Y]
    pose = np.column_stack((c * dx + s * dy, -s * dx + c * dy, yaw - yaw[0]))
    displacement = float(np.ptp(np.hypot(pose[:, 0], pose[:, 1])))
    if displacement < MIN_MOTION[0] and np.ptp(pose[:, 2]) < MIN_MOTION[1]:
        raise IdentifyInputError(f'{reader.path}: the truth on {topic} never moves ({displacement:.3f} m from '
                                 f'its start at most, {np.ptp(pose[:, 2]):.3f} rad of heading; needs '
                                 f'{MIN_MOTION[0]:g} m or {MIN_MOTION[1]:g} rad)')
    if odometry:
        twist = data[:, TRUTH_TWIST]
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
    last = loop.counts[-1] if len(loop) else np.zeros(COUNTS_SIZE, np.int64)
    accepted = int(last[ACCEPTED_COUNT] + last[HANDLE_COUNTS + ACCEPTED_COUNT])
    if accepted < MIN_WRENCH_SAMPLES:
        raise IdentifyInputError(f'{path}: too few usable wrench samples ({accepted} of {len(samples[0])}, need '
                                 f'{MIN_WRENCH_SAMPLES}; non-finite and absurd ones are dropped)')
    if np.any(loop.info[:, INFO_TIME_RESET]):
        raise IdentifyInputError(f'{path}: the bag clock jumps back; split the bag there')
    stamps = loop.info[:, INFO_STAMP]
    periods = np.concatenate(([0], np.rint(np.diff(stamps) / runner.period).astype(np.int64)))
    keep = np.flatnonzero((periods > 0) | (np.arange(len(periods)) == 0))
    t, steps, used = stamps[keep], periods[keep] * runner.substeps, np.ascontiguousarray(loop.used[keep])
    slides = bool(np.any(loop.states[:, STICKING + REAR_LATERAL:STICKING + CASTER_LATERAL + 1] == 0.0))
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
    return (*frame0_from_odom(x, y), yaw, theta_c, v_forward, yaw_rate)
