"""The arrays of the runner's rules and of the look-ahead, one definition each (``engine.rules``,
``engine.loop``, ``engine.lookahead``, ``runner.RunnerConfig.settings`` and the tools that read them).

Offsets are module-level ints: a compiled kernel reads them as constants (``settings[MAX_FORCE]``).
Each ``*_FIELDS`` lists a layout's parts as (offset, length); ``test_layouts.py`` checks
that they tile the array to its declared size. Times in s, wrenches in N and N·m.
"""
from __future__ import annotations

# -- settings (float64, SETTINGS_SIZE): the RunnerConfig -------------------------------------------
PERIOD = 0
"""s between two ticks (1 / rate_hz)."""
DT = 1
"""s, one model step (period / substeps)."""
SUBSTEPS = 2
"""model steps a period (a whole number)."""
INPUT_TIMEOUT = 3
"""s: a held wrench stamped longer ago than this at a period's end is stale."""
MAX_FORCE = 4
"""N: a sample with a larger ‖F‖ is absurd."""
MAX_TORQUE = 5
"""N·m: a sample with a larger ‖T‖ is absurd."""
MAX_CATCHUP_TICKS = 6
"""periods a tick integrates at most (a whole number)."""
RESYNC_AFTER = 7
"""out-of-order samples in a row that re-anchor a handle's order (a whole number)."""
INITIAL_POSE = 8
"""(3) x_w, y_w (m), θ_w (rad) in frame 0."""
MOUNTING = 11
"""(18) the mounting rotations, row-major 3×3 each (load-cell axes → frame 1), left then right."""
INPUT_RATE_HZ = 29
"""Hz, the sensors' nominal sample rate (0: not known)."""
INPUT_DELAY = 30
"""s a period waits for its samples past its end."""
SETTINGS_SIZE = 31
ROTATION_SIZE = 9
"""floats of one mounting rotation (handle h at MOUNTING + ROTATION_SIZE·h)."""
SETTINGS_FIELDS = ((PERIOD, 1), (DT, 1), (SUBSTEPS, 1), (INPUT_TIMEOUT, 1), (MAX_FORCE, 1),
                   (MAX_TORQUE, 1), (MAX_CATCHUP_TICKS, 1), (RESYNC_AFTER, 1), (INITIAL_POSE, 3),
                   (MOUNTING, 2 * ROTATION_SIZE), (INPUT_RATE_HZ, 1), (INPUT_DELAY, 1))

# -- memory (float64, MEMORY_SIZE): the runner's mutable state --------------------------------------
HELD = 0
"""(6) per handle at HANDLE_STRIDE·h: the held wrench, frame-1 axes."""
LAST_STAMP = 6
"""per handle: stamp of the last accepted sample (orders them; NaN: none yet)."""
HELD_STAMP = 7
"""per handle: stamp of the held wrench (NaN: none yet; the grid start once it starts)."""
OUT_OF_ORDER_RUN = 8
"""per handle: out-of-order samples in a row."""
HANDLE_STRIDE = 9
HANDLE_FIELDS = ((HELD, 6), (LAST_STAMP, 1), (HELD_STAMP, 1), (OUT_OF_ORDER_RUN, 1))
"""One handle's block of ``memory`` (HANDLE_STRIDE floats)."""
GRID_START = 2 * HANDLE_STRIDE
"""s, the time grid's start (NaN: not started)."""
PERIODS = GRID_START + 1
"""periods integrated or skipped since the grid started."""
LAST_NOW = GRID_START + 2
"""s, the last tick's time (NaN: no tick yet)."""
BUFFER = GRID_START + 3
"""per handle h at BUFFER + BUFFER_STRIDE·h: the samples waiting for their period (BUFFER_FIELDS)."""
BUFFER_SLOTS = 8192
"""Periods ahead a handle's buffer holds (41 s at 200 Hz): input_delay (at most BUFFER_SLOTS − 4 periods)
and a node that holds its ticks back for a slow look-ahead meanwhile (model_node)."""
SLOT_PERIOD = 0
"""in a slot: the grid period (P) the sample belongs to."""
SLOT_STAMP = 1
"""in a slot: the sample's stamp."""
SLOT_WRENCH = 2
"""(6) in a slot: the sample's wrench, frame-1 axes."""
SLOT = 8
SLOT_FIELDS = ((SLOT_PERIOD, 1), (SLOT_STAMP, 1), (SLOT_WRENCH, 6))
"""One slot of a handle's buffer (SLOT floats)."""
FIRST_SLOT = 0
"""in a buffer: the ring index of the oldest waiting sample."""
SLOTS_USED = 1
"""in a buffer: the slots in use."""
SLOTS = 2
"""(SLOT·BUFFER_SLOTS) in a buffer: the ring of slots."""
BUFFER_STRIDE = 2 + SLOT * BUFFER_SLOTS
BUFFER_FIELDS = ((FIRST_SLOT, 1), (SLOTS_USED, 1), (SLOTS, SLOT * BUFFER_SLOTS))
"""One handle's buffer (BUFFER_STRIDE floats)."""
MEMORY_SIZE = BUFFER + 2 * BUFFER_STRIDE
MEMORY_FIELDS = ((HELD, HANDLE_STRIDE), (HANDLE_STRIDE + HELD, HANDLE_STRIDE), (GRID_START, 1), (PERIODS, 1),
                 (LAST_NOW, 1), (BUFFER, BUFFER_STRIDE), (BUFFER + BUFFER_STRIDE, BUFFER_STRIDE))
"""The blocks of ``memory``: the two handles', the grid, the two buffers."""

# -- counts (int64, COUNTS_SIZE) -------------------------------------------------------------------
RECEIVED, ACCEPTED_COUNT, NON_FINITE_COUNT, ABSURD_COUNT, OUT_OF_ORDER_COUNT, RESYNCS, LOST, LATE = range(8)
"""Offsets of one handle's counts (handle h at HANDLE_COUNTS·h): received, accepted, non-finite, absurd,
out-of-order, resynchronised, lost (missing between two accepted ones by their stamps at input_rate_hz),
late (not integrated in the period of their stamp)."""
HANDLE_COUNTS = 8
HANDLE_COUNT_FIELDS = ((RECEIVED, 1), (ACCEPTED_COUNT, 1), (NON_FINITE_COUNT, 1), (ABSURD_COUNT, 1),
                       (OUT_OF_ORDER_COUNT, 1), (RESYNCS, 1), (LOST, 1), (LATE, 1))
TICKS, STEPS, OVERRUNS, SKIPPED_PERIODS, TIME_RESETS, FAILED_STEPS = range(2 * HANDLE_COUNTS, 2 * HANDLE_COUNTS + 6)
"""The runner's own counts, after both handles'."""
COUNTS_SIZE = 2 * HANDLE_COUNTS + 6
COUNTS_FIELDS = ((RECEIVED, HANDLE_COUNTS), (HANDLE_COUNTS + RECEIVED, HANDLE_COUNTS), (TICKS, 1), (STEPS, 1),
                 (OVERRUNS, 1), (SKIPPED_PERIODS, 1), (TIME_RESETS, 1), (FAILED_STEPS, 1))

# -- wrenches (float64, WRENCHES_SIZE): what a period integrates, the look-ahead holds -------------
LEFT, RIGHT = 0, 6
"""(6 each) Fx, Fy, Fz (N), Tx, Ty, Tz (N·m) of the left and the right handle, frame-1 axes."""
WRENCH_SIZE = 6
WRENCHES_SIZE = 12
WRENCHES_FIELDS = ((LEFT, WRENCH_SIZE), (RIGHT, WRENCH_SIZE))

# -- the loop's rows (LoopResult.info, INFO_SIZE columns) ------------------------------------------
INFO_STAMP, INFO_STEPS, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_TIME_RESET, INFO_RESIDUAL = range(6)
"""Columns of ``LoopResult.info``: grid stamp (s), steps, stale flags (1/0), clock jumped back (1/0),
constraint residual (m/s)."""
INFO_SIZE = 6
INFO_FIELDS = ((INFO_STAMP, 1), (INFO_STEPS, 1), (INFO_STALE_LEFT, 1), (INFO_STALE_RIGHT, 1),
               (INFO_TIME_RESET, 1), (INFO_RESIDUAL, 1))

# -- the look-ahead's summary (and a roll-out's events), SUMMARY_SIZE --------------------------------
SUMMARY_NAMES = ('time_to_rear_slide', 'time_to_caster_slide', 'time_to_lift', 'stop_distance', 'stop_time',
                 'min_n1', 'min_n2', 'min_n3')
"""The summary of a prediction, in order: s from now to the rear axle sliding, the caster sliding, a
wheel lifting (N_i <= 0), the earlier of the hold path and the trend roll-out; m travelled by the
rear-axle midpoint and s until at rest on the release path; N, the least N1 (caster), N2 (left rear),
N3 (right rear) over the hold path. A roll-out's ``events`` have the same layout, for that roll-out."""
(TIME_TO_REAR_SLIDE, TIME_TO_CASTER_SLIDE, TIME_TO_LIFT, STOP_DISTANCE, STOP_TIME,
 MIN_N1, MIN_N2, MIN_N3) = range(8)
SUMMARY_SIZE = 8
SUMMARY_FIELDS = ((TIME_TO_REAR_SLIDE, 1), (TIME_TO_CASTER_SLIDE, 1), (TIME_TO_LIFT, 1), (STOP_DISTANCE, 1),
                  (STOP_TIME, 1), (MIN_N1, 1), (MIN_N2, 1), (MIN_N3, 1))

# -- the look-ahead's poses (Prediction.hold_poses / release_poses, POSE_SIZE columns) -------------
POSE_X, POSE_Y, POSE_QZ, POSE_QW, POSE_MODE = range(5)
"""base_link x, y (m) and the yaw quaternion's z, w in odom (REP 105, by frames.odometry_from_state), and
the slip-mode bits of the state (``contacts.slip_mode_bits``)."""
POSE_SIZE = 5
POSE_FIELDS = ((POSE_X, 1), (POSE_Y, 1), (POSE_QZ, 1), (POSE_QW, 1), (POSE_MODE, 1))


# -- the observer (``engine.observer``): its settings, memory and counts ------------------------------
FILTER_SIZE = 8
"""The observer's filter states: x, y (m, odom), yaw (rad), v_forward (m/s), yaw_rate (rad/s) of base_link,
then the adapted parameters mu, m1 (kg) and mu_n."""
FX, FY, FYAW, FV, FW, FMU, FM1, FMUN = range(FILTER_SIZE)
"""Offsets of the filter states (rows and columns of its covariance)."""
MEASURED = 5
"""Filter states a measurement gives: x, y, yaw, v_forward, yaw_rate."""
ADAPTED_NAMES = ('mu', 'm1', 'mu_n')
"""The parameters the observer can adapt, in the order of their filter states (FMU, FM1, FMUN)."""
ADAPTED = 3
"""len(ADAPTED_NAMES), for the kernels."""

OBS_ENABLED = 0
"""1: the observer corrects the state (0: off, no kernel of it runs)."""
OBS_GATE = 1
"""the squared Mahalanobis distance above which a measurement is gated (chi-square, MEASURED dof)."""
OBS_RESYNC_AFTER = 2
"""gated measurements in a row after which the state re-anchors on the measurement (a whole number)."""
OBS_PROCESS_NOISE = 3
"""(FILTER_SIZE) the variance each filter state gains a second (units² / s)."""
OBS_INITIAL_VARIANCE = OBS_PROCESS_NOISE + FILTER_SIZE
"""(FILTER_SIZE) the filter's variances at a reset (units²); a parameter's variance never exceeds its own."""
OBS_ADAPT = OBS_INITIAL_VARIANCE + FILTER_SIZE
"""(ADAPTED) 1.0 per parameter of ADAPTED_NAMES that is adapted."""
OBS_BOUNDS = OBS_ADAPT + ADAPTED
"""(2·ADAPTED) low, high of mu, then of m1, then of mu_n (the physical range of WalkerParams)."""
OBS_MIN_SPEED = OBS_BOUNDS + 2 * ADAPTED
"""m/s: mu is adapted only while abs(v_forward) is above this (rolling resistance acts)."""
OBS_MIN_ACCEL = OBS_MIN_SPEED + 1
"""m/s²: m1 is adapted only while the forward acceleration is above this."""
OBS_MIN_SLIP = OBS_MIN_ACCEL + 1
"""m/s: mu_n is adapted only while a lateral contact of the model slides faster than this."""
OBS_VARIANCE_FLOOR = OBS_MIN_SLIP + 1
"""(MEASURED) the least variance of each measured value (a message's zero covariance means unknown)."""
OBS_MAX_AGE = OBS_VARIANCE_FLOOR + MEASURED
"""s: a measurement stamped longer than this before the end of the last period corrected is late."""
OBS_SETTINGS_SIZE = OBS_MAX_AGE + 1
OBS_SETTINGS_FIELDS = ((OBS_ENABLED, 1), (OBS_GATE, 1), (OBS_RESYNC_AFTER, 1), (OBS_PROCESS_NOISE, FILTER_SIZE),
                       (OBS_INITIAL_VARIANCE, FILTER_SIZE), (OBS_ADAPT, ADAPTED), (OBS_BOUNDS, 2 * ADAPTED),
                       (OBS_MIN_SPEED, 1), (OBS_MIN_ACCEL, 1), (OBS_MIN_SLIP, 1), (OBS_VARIANCE_FLOOR, MEASURED),
                       (OBS_MAX_AGE, 1))

MEASUREMENT_VALUES = 6
"""(6) x, y (m, odom), yaw (rad), v_forward, v_left (m/s), yaw_rate (rad/s): a nav_msgs/Odometry's pose and twist."""
MEASUREMENT_POSE_COV = 6
"""(9) row-major 3×3 covariance of x, y, yaw (the x, y, yaw rows and columns of the message's 6×6 pose covariance)."""
MEASUREMENT_TWIST_COV = 15
"""(9) row-major 3×3 covariance of v_forward, v_left, yaw_rate (of the message's 6×6 twist covariance)."""
MEASUREMENT_SIZE = 24
MEASUREMENT_FIELDS = ((0, MEASUREMENT_VALUES), (MEASUREMENT_POSE_COV, 9), (MEASUREMENT_TWIST_COV, 9))

OBS_COVARIANCE = 0
"""(FILTER_SIZE²) the filter's covariance, row-major."""
OBS_LAST_STAMP = FILTER_SIZE * FILTER_SIZE
"""s: the stamp of the newest measurement applied or gated (NaN: none yet); older ones are late."""
OBS_GATED_RUN = OBS_LAST_STAMP + 1
"""gated measurements in a row."""
OBS_SPEED = OBS_GATED_RUN + 1
"""m/s: v_forward at the end of the last period corrected (NaN: none yet), for the acceleration."""
OBS_FIRST = OBS_SPEED + 1
"""the ring index of the oldest waiting measurement."""
OBS_WAITING = OBS_FIRST + 1
"""measurements waiting for their period."""
OBS_SLOTS = OBS_WAITING + 1
"""(OBS_SLOT·OBS_BUFFER_SLOTS) the ring of waiting measurements, each its stamp then MEASUREMENT_SIZE values,
in stamp order."""
OBS_SLOT = 1 + MEASUREMENT_SIZE
OBS_BUFFER_SLOTS = 256
"""measurements that wait at most (5 s of odometry at 50 Hz)."""
OBS_MEMORY_SIZE = OBS_SLOTS + OBS_SLOT * OBS_BUFFER_SLOTS
OBS_MEMORY_FIELDS = ((OBS_COVARIANCE, FILTER_SIZE * FILTER_SIZE), (OBS_LAST_STAMP, 1), (OBS_GATED_RUN, 1),
                     (OBS_SPEED, 1), (OBS_FIRST, 1), (OBS_WAITING, 1), (OBS_SLOTS, OBS_SLOT * OBS_BUFFER_SLOTS))

OBS_RECEIVED, OBS_APPLIED, OBS_LATE, OBS_GATED, OBS_NON_FINITE, OBS_RESYNCS, OBS_OVERFLOW = range(7)
"""The observer's counts: received, applied, late (stamped before the newest one applied, or more than
OBS_MAX_AGE before the end of the last period corrected), gated (beyond the gate), non-finite, re-anchored
after OBS_RESYNC_AFTER gated in a row, dropped because OBS_BUFFER_SLOTS were waiting."""
OBS_COUNTS_SIZE = 7
OBS_COUNTS_FIELDS = tuple((i, 1) for i in range(OBS_COUNTS_SIZE))

# -- the loop's observer rows (LoopResult.observed, OBSERVED_SIZE columns) -----------------------------
OBSERVED_ESTIMATES = 0
"""(2·ADAPTED) mu, its sd, m1 (kg), its sd, mu_n, its sd: the constants the next period steps with and the
filter's sds (0: not adapted)."""
OBSERVED_COUNTS = 2 * ADAPTED
"""(OBS_COUNTS_SIZE) the observer's counts, cumulative."""
OBSERVED_SIZE = OBSERVED_COUNTS + OBS_COUNTS_SIZE
OBSERVED_FIELDS = ((OBSERVED_ESTIMATES, 2 * ADAPTED), (OBSERVED_COUNTS, OBS_COUNTS_SIZE))

LAYOUTS = {'settings': (SETTINGS_FIELDS, SETTINGS_SIZE), 'memory handle': (HANDLE_FIELDS, HANDLE_STRIDE),
           'memory slot': (SLOT_FIELDS, SLOT), 'memory buffer': (BUFFER_FIELDS, BUFFER_STRIDE),
           'memory': (MEMORY_FIELDS, MEMORY_SIZE), 'handle counts': (HANDLE_COUNT_FIELDS, HANDLE_COUNTS),
           'counts': (COUNTS_FIELDS, COUNTS_SIZE), 'wrenches': (WRENCHES_FIELDS, WRENCHES_SIZE),
           'loop info': (INFO_FIELDS, INFO_SIZE), 'summary': (SUMMARY_FIELDS, SUMMARY_SIZE),
           'poses': (POSE_FIELDS, POSE_SIZE), 'observer settings': (OBS_SETTINGS_FIELDS, OBS_SETTINGS_SIZE),
           'measurement': (MEASUREMENT_FIELDS, MEASUREMENT_SIZE),
           'observer memory': (OBS_MEMORY_FIELDS, OBS_MEMORY_SIZE),
           'observer counts': (OBS_COUNTS_FIELDS, OBS_COUNTS_SIZE), 'loop observed': (OBSERVED_FIELDS, OBSERVED_SIZE)}
"""Every layout of this module: (fields, size), for ``test_layouts.py``."""
