"""Fixed-rate runner of the walker model for model_node: one sample or one tick per call (ROS-free).

The rules themselves are the compiled kernels of ``engine.rules``, which ``engine.loop`` runs over a
whole bag for offline runs: the live node and the offline path share them.

Times are seconds on one clock: the node clock live (sim time when replaying), the recorded stamps
offline. Wrenches arrive in each load cell's own axes, are rotated into frame-1 axes (x right along
the axle, y forward, z up) by the handle's mounting rotation, checked, and held (zero-order hold)
until the next accepted sample. ``tick(now)`` then advances the model on a fixed grid of periods
1/rate_hz, each made of ``substeps`` model steps, one TickResult per period. Which wrench a period
integrates depends on the samples' header stamps alone (``engine.rules``): the same samples give the
same ticks whenever the ticks run, as long as each sample comes within ``input_delay``.

Input handling (also in docs/model_node.md):

- non-finite, absurd (‖F‖ > max_force N or ‖T‖ > max_torque N·m) and out-of-order samples (header
  stamp older than the last accepted one of that handle) are dropped and counted, never integrated;
  ``resync_after`` out-of-order samples in a row re-anchor the order (a stamp from the future, a
  sensor clock that jumped back), so a handle is never locked out;
- a period ending at t integrates, per handle, the latest sample stamped up to t; it is integrated by
  the first tick at or past t + ``input_delay`` (to half a period); a sample stamped in a period
  already integrated is *late*: held from the next period on and counted;
- a handle whose held sample is stamped more than ``input_timeout`` s before a period's end is
  *stale* in that period: its wrench counts as zero (the user let go) until a good sample comes;
- a clock that jumps backwards (a bag looping) resets the model to the initial pose;
- a model step that fails (diverges) keeps the state of before it, ends the tick early and is counted;
- a tick that finds more than ``max_catchup_ticks`` periods due integrates only that many (each its
  own TickResult) and drops the rest of the lag (counted), so lag never accumulates.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Sequence

import numpy as np

from walker_dynamics.model import WalkerModel, WalkerState
from walker_dynamics.model.frames import tick_values
from walker_dynamics.model.layout import STATE_SIZE

from walker_dynamics.parameters import HANDLES, ParameterError, check_number

from . import layout, observer, rules
from .observer import ObserverConfig, ObserverCounters

IDENTITY_ROTATION = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
MAX_INPUT_DELAY_PERIODS = layout.BUFFER_SLOTS - 4
"""input_delay at most this many periods: the samples waiting for their period fit the rules' buffer."""
ROTATION_TOLERANCE = 1e-6
_ZERO_WRENCH = (0.0,) * 6


class InvalidRunnerParameterError(ParameterError):
    """A runner setting is out of range; ``name`` is the parameter's name as in the YAML file."""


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
    resync_after: int = 3
    input_rate_hz: float = 0.0
    input_delay: float = 0.0
    mounting: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {handle: IDENTITY_ROTATION for handle in HANDLES})
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        """Raise InvalidRunnerParameterError naming the first bad setting."""
        _require('rate_hz', self.rate_hz, lambda v: 0.0 < v <= 1000.0, 'must lie in (0, 1000] Hz')
        _require_int('substeps', self.substeps, 1, 1000)
        _require('input_timeout', self.input_timeout, lambda v: v > 0.0, 'must be > 0 s')
        _require('max_force', self.max_force, lambda v: v > 0.0, 'must be > 0 N')
        _require('max_torque', self.max_torque, lambda v: v > 0.0, 'must be > 0 N·m')
        _require_int('max_catchup_ticks', self.max_catchup_ticks, 1, 10000)
        _require_int('resync_after', self.resync_after, 1, 1000)
        _require('input_rate_hz', self.input_rate_hz, lambda v: 0.0 <= v <= 100000.0,
                 'must lie in [0, 100000] Hz (0: not known)')
        limit = MAX_INPUT_DELAY_PERIODS * self.period
        _require('input_delay', self.input_delay, lambda v: 0.0 <= v <= limit,
                 f'must lie in [0, {limit:g}] s ({MAX_INPUT_DELAY_PERIODS} periods)')
        for handle in HANDLES:
            _require_rotation(self.mounting.get(handle), f'{handle}_handle.mounting_rotation')
        if len(self.initial_pose) != 3:
            raise InvalidRunnerParameterError('initial_pose', 'needs x_w, y_w, theta_w')
        for name, value in zip(('x_w', 'y_w', 'theta_w'), self.initial_pose):
            _require(f'initial_pose.{name}', value)

    @property
    def period(self) -> float:
        """s, time between two ticks."""
        return 1.0 / self.rate_hz

    @property
    def dt(self) -> float:
        """s, one model step."""
        return 1.0 / (self.rate_hz * self.substeps)

    def settings(self) -> np.ndarray:
        """The settings array of the rule kernels (``layout.SETTINGS_SIZE``)."""
        out = np.empty(layout.SETTINGS_SIZE)
        out[layout.PERIOD], out[layout.DT], out[layout.SUBSTEPS] = self.period, self.dt, self.substeps
        out[layout.INPUT_TIMEOUT], out[layout.MAX_FORCE], out[layout.MAX_TORQUE] = (
            self.input_timeout, self.max_force, self.max_torque)
        out[layout.MAX_CATCHUP_TICKS], out[layout.RESYNC_AFTER] = self.max_catchup_ticks, self.resync_after
        out[layout.INITIAL_POSE:layout.INITIAL_POSE + 3] = self.initial_pose
        for h, handle in enumerate(HANDLES):
            at = layout.MOUNTING + layout.ROTATION_SIZE * h
            out[at:at + layout.ROTATION_SIZE] = self.mounting[handle]
        out[layout.INPUT_RATE_HZ], out[layout.INPUT_DELAY] = self.input_rate_hz, self.input_delay
        return out


@dataclass
class HandleCounters:
    """Cumulative counts of one handle's samples."""

    received: int = 0
    accepted: int = 0
    non_finite: int = 0
    absurd: int = 0
    out_of_order: int = 0
    resyncs: int = 0
    """out-of-order runs that re-anchored the order (the sample is counted as accepted)."""
    lost: int = 0
    """samples missing between accepted ones by their stamps at input_rate_hz (a full queue dropped them)."""
    late: int = 0
    """accepted samples not integrated in the period of their stamp (they came after it; see ``engine.rules``)."""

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

    @classmethod
    def of(cls, counts: Sequence[int]) -> 'RunnerCounters':
        """The counters in a counts array of the rule kernels (``layout.COUNTS_SIZE``)."""
        values = [int(v) for v in counts]
        size = layout.HANDLE_COUNTS
        handles = {handle: HandleCounters(*values[size * h:size * (h + 1)]) for h, handle in enumerate(HANDLES)}
        return cls(handles, *values[layout.TICKS:layout.FAILED_STEPS + 1])


@dataclass(frozen=True)
class TickResult:
    """What one tick produced.

    ``stamp`` (s) is the model time of ``state``, on the fixed grid (the end of the period); ``steps``
    the model steps done in this period (0: nothing new, e.g. the first tick, right after a reset or
    a tick with no period due); ``stale`` one flag per handle of HANDLES; ``used`` the wrenches the
    period integrated (left, right; frame 1, N and N·m, zero while stale); ``time_reset`` whether the
    clock jumped back and the model was reset; ``constraint_residual`` in m/s; ``step_time`` the wall
    time (s) the computation took.
    """

    stamp: float
    state: WalkerState
    steps: int
    stale: tuple[bool, bool]
    used: tuple[tuple[float, ...], tuple[float, ...]]
    time_reset: bool
    counters: RunnerCounters
    constraint_residual: float
    step_time: float = field(compare=False)
    observer: ObserverCounters | None = None
    """the observer's counts (None: no observer)."""
    estimates: dict[str, tuple[float, float]] = field(default_factory=dict)
    """name → (estimate, sd) of the adapted parameters after this period (``observer.estimates``)."""


class ModelRunner:
    """Holds the model, its state and the latest wrench per handle; advances on a fixed grid.

    A thin shell over the rule kernels: the settings, the held wrenches, stamps and the time grid
    and the counters are the arrays that ``engine.rules`` reads and writes; with an enabled
    ``observer`` (``engine.observer``) each period is corrected to the measurements given to
    ``on_odometry``, and the adapted parameters live in the constants the model steps with.
    """

    def __init__(self, model: WalkerModel, config: RunnerConfig, observer_config: ObserverConfig | None = None):
        self.config = config
        self.observer_config = observer_config if observer_config is not None else ObserverConfig()
        self._settings = config.settings()
        self._memory = np.empty(layout.MEMORY_SIZE)
        self._counts = np.zeros(layout.COUNTS_SIZE, dtype=np.int64)
        self._obs_memory = np.empty(layout.OBS_MEMORY_SIZE)
        self._obs_counts = np.zeros(layout.OBS_COUNTS_SIZE, dtype=np.int64)
        self._used = np.zeros(layout.WRENCHES_SIZE)
        self._set_model(model)
        self.reset()
        self.warm_up()

    def _set_model(self, model: WalkerModel) -> None:
        """Step with ``model``'s constants: a copy the observer may adapt, read by the rules through a
        read-only view (the same compiled form as a model's own constants)."""
        self.model = model
        self._constants = model.constants.copy()
        self._constants_view = self._constants.view()
        self._constants_view.flags.writeable = False
        self._obs_settings = self.observer_config.settings(model.params)

    @property
    def observing(self) -> bool:
        """Whether the observer corrects the state."""
        return self.observer_config.enabled

    @property
    def constants(self) -> np.ndarray:
        """The constants the model steps with (read-only; the adapted parameters included)."""
        return self._constants_view

    @property
    def observer_counters(self) -> ObserverCounters:
        """A snapshot of the observer's counts."""
        return ObserverCounters.of(self._obs_counts)

    @property
    def estimates(self) -> dict[str, tuple[float, float]]:
        """name → (estimate, sd) of the adapted parameters now."""
        return observer.estimates(self._constants, self._obs_memory, self.observer_config.adapt)

    def warm_up(self) -> None:
        """Compile (or load from the cache) every kernel of a sample and of a tick, on scratch copies,
        so that the first real tick does not pay for it; the runner's state is untouched."""
        memory, counts, packed = self._memory.copy(), self._counts.copy(), self._state.packed.copy()
        for now in (0.0, self.config.period + self.config.input_delay):
            rules.take_sample(self._settings, memory, counts, 0, now, np.zeros(layout.WRENCH_SIZE))
            rules.clock(self._settings, memory, counts, now)
        rules.period(self.constants, self._settings, memory, counts, packed, np.zeros(layout.WRENCHES_SIZE))
        if self.observing:
            obs_memory, obs_counts, constants = self._obs_memory.copy(), self._obs_counts.copy(), self._constants.copy()
            observer.take_measurement(self._obs_settings, obs_memory, obs_counts, math.nan, 0.0,
                                      np.zeros(layout.MEASUREMENT_SIZE))
            observer.correct(constants, self._obs_settings, obs_memory, obs_counts, packed, 0.0, self.config.period)
        state = WalkerState(packed)                # as a tick calls them: on a state's (read-only) array
        self.model.constraint_residual(state)
        tick_values(state.packed)

    @property
    def state(self) -> WalkerState:
        """The current model state."""
        return self._state

    @property
    def counters(self) -> RunnerCounters:
        """A snapshot of the counters."""
        return RunnerCounters.of(self._counts)

    def reset(self) -> None:
        """Back to the initial pose, caster trailing, at rest; forget held wrenches and the time grid."""
        packed = np.empty(STATE_SIZE)
        rules.reset(self.constants, self._settings, self._memory, packed)
        observer.reset_observer(self._obs_settings, self._obs_memory)
        self._state = WalkerState(packed)

    def update(self, model: WalkerModel | None = None, config: RunnerConfig | None = None) -> None:
        """From the next tick on, use ``model`` (new parameters; the state and its contact memory are
        kept) and/or ``config`` (only fields that may change live: not rate_hz or substeps); the held
        wrenches and the time grid are kept. The observer's estimates start again from ``model``'s values
        (which are the estimates themselves when the node set them as its parameters)."""
        if model is not None:
            self._set_model(model)
        if config is not None:
            self.config = config
            self._settings = config.settings()

    def on_wrench(self, handle: str, stamp: float, wrench: Sequence[float]) -> DropReason | None:
        """Take one sample: (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m in the load cell's axes.

        ``stamp`` (s, the header stamp on the tick clock's time base) orders the samples of one
        handle and decides the period that integrates it. Returns None if the sample is kept, else
        why it was dropped.
        """
        index = _HANDLE_INDEX.get(handle)
        if index is None:
            raise UnknownHandleError(handle)
        values = np.asarray(wrench, dtype=np.float64)
        if values.shape != (6,):
            raise ValueError(f'a wrench needs 6 numbers (Fx, Fy, Fz, Tx, Ty, Tz), got {wrench!r}')
        verdict = rules.take_sample(self._settings, self._memory, self._counts, index, float(stamp), values)
        return _DROP_REASONS[verdict]

    def on_odometry(self, stamp: float, values: Sequence[float]) -> int:
        """Take one odometry measurement (``layout.MEASUREMENT_SIZE`` values: pose, twist and their
        covariances, ``interface.messages.measurement``) stamped ``stamp`` (s, the tick clock's time
        base) for the period of its stamp; returns ``observer.take_measurement``'s verdict."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (layout.MEASUREMENT_SIZE,):
            raise ValueError(f'a measurement needs {layout.MEASUREMENT_SIZE} numbers, got {values.shape}')
        return observer.take_measurement(self._obs_settings, self._obs_memory, self._obs_counts,
                                         rules.grid_stamp(self._settings, self._memory), float(stamp), values)

    def held_wrench(self, handle: str) -> np.ndarray:
        """The wrench of the newest sample ``handle`` kept, in frame-1 axes (N, N·m): held, or waiting
        for its period; staleness ignored."""
        at = rules.newest(self._memory, _HANDLE_INDEX[handle])
        return self._memory[at:at + layout.WRENCH_SIZE].copy()

    @property
    def used(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The wrenches (left, right; frame 1, zero while stale) that the last period integrated."""
        used = self._used.tolist()
        return tuple(used[:layout.RIGHT]), tuple(used[layout.RIGHT:])

    def tick(self, now: float, limit: int | None = None) -> list[TickResult]:
        """Advance the model by every period due at ``now`` (s), see the module doc: one TickResult per
        period in order, or a single one with ``steps`` 0 when none is due. ``limit``: at most this
        many periods; the others stay due for the next tick."""
        started = time.perf_counter()
        if not math.isfinite(now):
            raise ValueError(f'tick time must be finite, got {now!r}')
        packed = self._state.packed.copy()
        constants, settings, memory, counts = self.constants, self._settings, self._memory, self._counts
        due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, float(now))
        time_reset = due == rules.TIME_RESET
        if time_reset:                       # the clock jumped back: the initial pose, and the grid anew
            rules.reset(constants, settings, memory, packed)
            observer.reset_observer(self._obs_settings, self._obs_memory)
            due, stamp, stale_left, stale_right = rules.clock(settings, memory, counts, float(now))
        if due == 0:
            self._state = WalkerState(packed)
            return [self._result(stamp, 0, (stale_left, stale_right), (_ZERO_WRENCH, _ZERO_WRENCH),
                                 time_reset, started)]
        results = []
        for _ in range(due if limit is None else min(due, limit)):
            packed = packed.copy()
            stamp, steps, stale_left, stale_right = rules.period(constants, settings, memory, counts, packed,
                                                                 self._used)
            if self.observing:
                observer.correct(self._constants, self._obs_settings, self._obs_memory, self._obs_counts, packed,
                                 stamp, self.config.period)
            self._state = WalkerState(packed)
            results.append(self._result(stamp, steps, (stale_left, stale_right), self.used,
                                        time_reset and not results, started))
            started = time.perf_counter()
        return results

    def _result(self, stamp: float, steps: int, stale: tuple[bool, bool],
                used: tuple[tuple[float, ...], tuple[float, ...]], time_reset: bool, started: float) -> TickResult:
        state = self._state
        observed = {} if not self.observing else {'observer': self.observer_counters, 'estimates': self.estimates}
        return TickResult(stamp=stamp, state=state, steps=steps, stale=(bool(stale[0]), bool(stale[1])), used=used,
                          time_reset=time_reset, counters=RunnerCounters.of(self._counts),
                          constraint_residual=self.model.constraint_residual(state),
                          step_time=time.perf_counter() - started, **observed)


_require = partial(check_number, InvalidRunnerParameterError)
_HANDLE_INDEX = {handle: index for index, handle in enumerate(HANDLES)}
_DROP_REASONS = (None, DropReason.NON_FINITE, DropReason.ABSURD, DropReason.OUT_OF_ORDER)


def _require_int(name: str, value: int, low: int, high: int) -> None:
    """``parameters.check_number`` for an integer setting in [low, high]."""
    _require(name, value, lambda v: isinstance(v, int) and low <= v <= high, f'must be an integer in [{low}, {high}]')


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
