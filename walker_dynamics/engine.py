"""Fixed-rate runner of the walker model: the one code path of model_node and of offline runs (ROS-free).

Times are seconds on one clock: the node clock live (sim time when replaying), the recorded stamps
offline. Wrenches arrive in each load cell's own axes, are rotated into frame-1 axes (x right along
the axle, y forward, z up) by the handle's mounting rotation, checked, and held (zero-order hold)
until the next accepted sample. ``tick(now)`` then advances the model on a fixed grid of periods
1/rate_hz, each made of ``substeps`` model steps.

Input handling (also in docs/model_node.md):
- non-finite, absurd (|F| > max_force N or |T| > max_torque N·m) and out-of-order samples (header
  stamp older than the last accepted one of that handle) are dropped and counted, never integrated;
- a handle with no accepted sample for more than ``input_timeout`` s is *stale*: its wrench counts
  as zero (the user let go) until a good sample arrives again;
- a clock that jumps backwards (a bag looping) resets the model to the initial pose;
- a model step that fails (diverges) keeps the state of before it, ends the tick early and is counted;
- a tick that finds more than ``max_catchup_ticks`` periods elapsed integrates only that many and
  drops the rest of the lag (counted), so lag never accumulates.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from walker_dynamics.model import NonFiniteStateError, SingularSystemError, WalkerModel, WalkerState
from walker_dynamics.model.frames import wrench_to_frame1

HANDLES = ('left', 'right')
IDENTITY_ROTATION = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
ROTATION_TOLERANCE = 1e-6
_ZERO_WRENCH = (0.0,) * 6


class InvalidRunnerParameterError(ValueError):
    """A runner setting is out of range; ``name`` is the parameter's name as in the YAML file."""

    def __init__(self, name: str, message: str):
        super().__init__(f'invalid parameter {name!r}: {message}')
        self.name = name


class UnknownHandleError(KeyError):
    """A wrench was given for a handle other than 'left' or 'right'."""


class DropReason(enum.Enum):
    """Why a wrench sample was not used."""

    NON_FINITE = 'non_finite'
    ABSURD = 'absurd'
    OUT_OF_ORDER = 'out_of_order'


@dataclass(frozen=True)
class RunnerConfig:
    """Settings of the runner (the node-level parameters of config/walker.yaml).

    ``mounting`` holds, per handle, the row-major 3×3 rotation R taking load-cell axes to frame-1
    axes (v_frame1 = R · v_cell) for both force and torque; ``initial_pose`` is (x_w m, y_w m,
    theta_w rad) in the global frame 0 of the model.
    """

    rate_hz: float = 200.0
    substeps: int = 2
    input_timeout: float = 0.2
    max_force: float = 1500.0
    max_torque: float = 300.0
    max_catchup_ticks: int = 10
    mounting: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {handle: IDENTITY_ROTATION for handle in HANDLES})
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        """Raise InvalidRunnerParameterError naming the first bad setting."""
        _require(self.rate_hz, 'rate_hz', 0.0 < self.rate_hz <= 1000.0, 'must lie in (0, 1000] Hz')
        _require_int(self.substeps, 'substeps', 1, 1000)
        _require(self.input_timeout, 'input_timeout', self.input_timeout > 0.0, 'must be > 0 s')
        _require(self.max_force, 'max_force', self.max_force > 0.0, 'must be > 0 N')
        _require(self.max_torque, 'max_torque', self.max_torque > 0.0, 'must be > 0 N·m')
        _require_int(self.max_catchup_ticks, 'max_catchup_ticks', 1, 10000)
        for handle in HANDLES:
            _require_rotation(self.mounting.get(handle), f'{handle}_handle.mounting_rotation')
        if len(self.initial_pose) != 3:
            raise InvalidRunnerParameterError('initial_pose', 'needs x_w, y_w, theta_w')
        for name, value in zip(('x_w', 'y_w', 'theta_w'), self.initial_pose):
            _require(value, f'initial_pose.{name}', True, '')

    @property
    def period(self) -> float:
        """s, time between two ticks."""
        return 1.0 / self.rate_hz

    @property
    def dt(self) -> float:
        """s, one model step."""
        return 1.0 / (self.rate_hz * self.substeps)


@dataclass
class HandleCounters:
    """Cumulative counts of one handle's samples."""

    received: int = 0
    accepted: int = 0
    non_finite: int = 0
    absurd: int = 0
    out_of_order: int = 0

    @property
    def dropped(self) -> int:
        """All samples not used."""
        return self.non_finite + self.absurd + self.out_of_order


@dataclass
class RunnerCounters:
    """Cumulative counts since the runner was made (resets do not clear them)."""

    handles: dict[str, HandleCounters] = field(
        default_factory=lambda: {handle: HandleCounters() for handle in HANDLES})
    ticks: int = 0
    steps: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    time_resets: int = 0
    failed_steps: int = 0

    def snapshot(self) -> 'RunnerCounters':
        """An independent copy (a plain attribute copy: deepcopy or dataclasses.replace cost more per tick)."""
        copy = _shallow_copy(self)
        copy.handles = {h: _shallow_copy(c) for h, c in self.handles.items()}
        return copy


def _shallow_copy(counters):
    copy = object.__new__(type(counters))
    copy.__dict__.update(counters.__dict__)
    return copy


@dataclass(frozen=True)
class TickResult:
    """What one tick produced.

    ``stamp`` (s) is the model time of ``state``, on the fixed grid; ``steps`` the model steps done in
    this tick (0: nothing new, e.g. the first tick or right after a reset); ``stale`` one flag per
    handle of HANDLES; ``time_reset`` whether the clock jumped back and the model was reset;
    ``constraint_residual`` in m/s; ``step_time`` the wall time (s) the tick's computation took.
    """

    stamp: float
    state: WalkerState
    steps: int
    stale: tuple[bool, bool]
    time_reset: bool
    counters: RunnerCounters
    constraint_residual: float
    step_time: float = field(compare=False)


class ModelRunner:
    """Holds the model, its state and the latest wrench per handle; advances on a fixed grid.

    The per-sample path (``on_wrench``, up to a few kHz) works on plain floats: the settings are
    validated once by RunnerConfig and copied into attributes here, and a mounting equal to the
    identity is not multiplied out.
    """

    def __init__(self, model: WalkerModel, config: RunnerConfig):
        self.model = model
        self.config = config
        self._rotations = {h: None if tuple(config.mounting[h]) == IDENTITY_ROTATION
                           else np.asarray(config.mounting[h], dtype=float).reshape(3, 3).tolist()
                           for h in HANDLES}
        self._max_force = config.max_force
        self._max_torque = config.max_torque
        self._timeout = config.input_timeout
        self._period = config.period
        self._dt = config.dt
        self._substeps = config.substeps
        self.counters = RunnerCounters()
        self._counts = self.counters.handles
        self.reset()

    @property
    def state(self) -> WalkerState:
        """The current model state."""
        return self._state

    def reset(self) -> None:
        """Back to the initial pose, caster trailing, at rest; forget held wrenches and the time grid."""
        x_w, y_w, theta_w = self.config.initial_pose
        self._state = self.model.initial_state(x_w=x_w, y_w=y_w, theta_w=theta_w, theta_c=math.pi)
        self._held: dict[str, tuple[float, ...]] = {handle: _ZERO_WRENCH for handle in HANDLES}
        self._last_stamp: dict[str, float | None] = {handle: None for handle in HANDLES}
        self._last_arrival: dict[str, float | None] = {handle: None for handle in HANDLES}
        self._grid_start: float | None = None
        self._periods = 0
        self._last_now: float | None = None

    def on_wrench(self, handle: str, stamp: float, wrench: Sequence[float],
                  arrival: float | None = None) -> DropReason | None:
        """Take one sample: (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m in the load cell's axes.

        ``stamp`` (s) orders the samples of one handle; ``arrival`` (s, on the tick clock, default
        ``stamp``) tells when it came, for the stale timeout. Returns None if the sample is held,
        else why it was dropped.
        """
        counts = self._counts.get(handle)
        if counts is None:
            raise UnknownHandleError(handle)
        counts.received += 1
        fx, fy, fz, tx, ty, tz = wrench
        if arrival is None:
            arrival = stamp
        # a sum of finite numbers is finite unless it overflows: only then look at each one
        if not (math.isfinite(fx + fy + fz + tx + ty + tz + stamp + arrival)
                or all(math.isfinite(v) for v in (fx, fy, fz, tx, ty, tz, stamp, arrival))):
            counts.non_finite += 1
            return DropReason.NON_FINITE
        if math.hypot(fx, fy, fz) > self._max_force or math.hypot(tx, ty, tz) > self._max_torque:
            counts.absurd += 1
            return DropReason.ABSURD
        last = self._last_stamp[handle]
        if last is not None and stamp < last:
            counts.out_of_order += 1
            return DropReason.OUT_OF_ORDER
        counts.accepted += 1
        rotation = self._rotations[handle]
        if rotation is None:  # + 0.0: the same -0.0 → 0.0 as the sum of the matrix product
            self._held[handle] = (fx + 0.0, fy + 0.0, fz + 0.0, tx + 0.0, ty + 0.0, tz + 0.0)
        else:
            self._held[handle] = tuple(wrench_to_frame1(rotation, (fx, fy, fz, tx, ty, tz)))
        self._last_stamp[handle] = stamp
        self._last_arrival[handle] = arrival
        return None

    def held_wrench(self, handle: str) -> np.ndarray:
        """The latest accepted wrench of ``handle`` in frame-1 axes (N, N·m), staleness ignored."""
        return np.array(self._held[handle], dtype=float)

    def used_wrenches(self, stale: tuple[bool, bool]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The wrenches a tick with these stale flags integrates: held, or zero while stale (frame 1)."""
        return (_ZERO_WRENCH if stale[0] else self._held[HANDLES[0]],
                _ZERO_WRENCH if stale[1] else self._held[HANDLES[1]])

    def tick(self, now: float) -> TickResult:
        """Advance the model from the last tick to ``now`` (s) in whole periods; see the module doc."""
        started = time.perf_counter()
        if not math.isfinite(now):
            raise ValueError(f'tick time must be finite, got {now!r}')
        time_reset = self._last_now is not None and now < self._last_now
        if time_reset:
            self.counters.time_resets += 1
            self.reset()
        self._last_now = now
        arrivals = self._last_arrival
        if self._grid_start is None:
            self._grid_start = now
            for handle in HANDLES:
                if arrivals[handle] is None:
                    arrivals[handle] = now
        stale = (now - arrivals['left'] > self._timeout, now - arrivals['right'] > self._timeout)
        periods = self._periods_due(now)
        left, right = self.used_wrenches(stale)
        steps = 0
        state = self._state
        step, dt = self.model.step, self._dt
        try:
            for _ in range(periods * self._substeps):
                state = step(state, left, right, dt)
                steps += 1
        except (NonFiniteStateError, SingularSystemError):
            self.counters.failed_steps += 1
        self._state = state
        self.counters.ticks += 1
        self.counters.steps += steps
        return TickResult(
            stamp=self._grid_start + self._periods * self._period,
            state=state,
            steps=steps,
            stale=stale,
            time_reset=time_reset,
            counters=self.counters.snapshot(),
            constraint_residual=float(self.model.constraint_residual(state)),
            step_time=time.perf_counter() - started,
        )

    def _periods_due(self, now: float) -> int:
        """Whole periods to integrate now (grid rounding absorbs timer jitter below half a period)."""
        due = round((now - self._grid_start) / self._period) - self._periods
        if due <= 0:
            return 0
        if due > 1:
            self.counters.overruns += 1
        if due > self.config.max_catchup_ticks:
            skipped = due - self.config.max_catchup_ticks
            self.counters.skipped_periods += skipped
            self._grid_start += skipped * self._period
            due = self.config.max_catchup_ticks
        self._periods += due
        return due

    def update(self, model: WalkerModel | None = None, config: RunnerConfig | None = None) -> None:
        """From the next tick on, use ``model`` (new parameters; the state and its contact memory are
        kept) and/or ``config`` (only fields that may change live: not rate_hz or substeps)."""
        if model is not None:
            self.model = model
        if config is not None:
            self.config = config
            self._rotations = {h: None if tuple(config.mounting[h]) == IDENTITY_ROTATION
                               else np.asarray(config.mounting[h], dtype=float).reshape(3, 3).tolist()
                               for h in HANDLES}
            self._max_force = config.max_force
            self._max_torque = config.max_torque
            self._timeout = config.input_timeout


def _require(value: float, name: str, condition: bool, message: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidRunnerParameterError(name, f'must be a finite number, got {value!r}')
    if not condition:
        raise InvalidRunnerParameterError(name, f'{message}, got {value!r}')


def _require_int(value: int, name: str, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise InvalidRunnerParameterError(name, f'must be an integer in [{low}, {high}], got {value!r}')


def _require_rotation(values: tuple[float, ...] | None, name: str) -> None:
    try:
        matrix = np.asarray(values, dtype=float).reshape(3, 3)
    except (TypeError, ValueError):
        raise InvalidRunnerParameterError(name, f'needs 9 numbers (row-major 3×3), got {values!r}') from None
    if not np.all(np.isfinite(matrix)):
        raise InvalidRunnerParameterError(name, 'must be finite')
    if (not np.allclose(matrix @ matrix.T, np.eye(3), atol=ROTATION_TOLERANCE)
            or np.linalg.det(matrix) < 0.0):
        raise InvalidRunnerParameterError(name, 'must be a proper rotation (orthonormal, det +1)')
