"""offline: run the walker model over a bag's handle wrenches, as fast as possible, deterministically.

The run goes through the same code as ``model_node`` (walker_dynamics.engine.ModelRunner for the
physics and input handling, walker_dynamics.nodes.messages for the output messages, model_node's parameter
reading for the parameters file), on the bag's receive times instead of the node clock:

- every wrench message is handed to the runner as the node's subscription would, before the clock
  moves to its time (``replay`` publishes a message, then ``/clock`` at its bag time);
- the bag clock drives a tick timer of period 1/rate_hz as it drives the node's timer on sim time:
  the first message starts the runner's grid, later ticks fire at the first clock value at or past
  each multiple of the period and integrate the periods due then (``input_delay``), each its own tick.

Writes to ``--out DIR``: ``model_output/`` (a bag with model_node's topics), PNG plots and
``summary.txt``, with ``--csv`` also ``model_output.csv``; the summary is printed too. The outputs are
made in a hidden staging directory and moved into DIR once all are complete: a failure or Ctrl-C
leaves DIR as it was.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, UInt8
from visualization_msgs.msg import MarkerArray

from walker_dynamics.bags import BagMessage, BagOpenError, BagReader, BagWriter
from walker_dynamics.bags.bulk import RawMessages, decode_wrench_stamped
from walker_dynamics.bags.cdr import unpack_wrench_stamped
from walker_dynamics.engine.loop import INFO_RESIDUAL, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_STAMP, INFO_STEPS, \
    INFO_TIME_RESET, LoopResult, run_loop, tick_values_of
from walker_dynamics.can.paths import resolve_config_path
from walker_dynamics.compiling import announced
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.engine import RunnerCounters, TickResult
from walker_dynamics.engine.lookahead import (
    FIELDS, LIFT_PREDICTED_BIT, POSE_X, POSE_Y, SLIDE_PREDICTED_BIT, HorizonConfig, Prediction, Predictor,
    next_prediction)
from walker_dynamics.nodes.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, LIFTED_BIT, LOOKAHEAD_TOPIC, MARKERS_TOPIC,
    NORMAL_FORCES_TOPIC, ODOMETRY_TOPIC, PREDICTED_PATH_TOPIC, SLIP_MODE_TOPIC, STOP_PATH_TOPIC, WRENCH_TOPICS,
    DiagnosticsWindow, TickEncoder, wrench_sample)
from walker_dynamics.nodes.lookahead_messages import LookaheadEncoder
from walker_dynamics.model import Mode, WalkerModel, WalkerState
from walker_dynamics.model.frames import TICK_VALUES
from walker_dynamics.nodes.model_parameters import DEFAULT_PARAMS_FILE, settings_from, values_from_files
from walker_dynamics.optional import MissingOptionalLibraryError, require
from walker_dynamics.parameters import HANDLES, ParameterError, ParamsFileError
from walker_dynamics.progress import ProgressLine

DEFAULT_PARAMS = DEFAULT_PARAMS_FILE

COLUMNS = (
    't', 'stamp_ns',
    'x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate',           # odom / base_link (REP 105)
    'x_w', 'y_w', 'theta_w', 'theta_c', 'theta_c_rate',           # model coordinates (frame 0)
    'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'slip_mode',
    *(f'{h}_{c}' for h in HANDLES for c in ('Fx', 'Fy', 'Fz', 'Tx', 'Ty', 'Tz')),  # frame 1, as used
    'stale_left', 'stale_right',
)
"""CSV columns, one row per published tick: t in s from the first message, stamp_ns the message
stamp; metres, radians, m/s, rad/s, newtons, N·m."""
INTEGER_COLUMNS = ('stamp_ns', 'slip_mode', 'stale_left', 'stale_right')
"""Columns held as int64 and written as integers (ns, the slip-mode byte, 0/1 flags)."""
LOOKAHEAD_COLUMNS = ('lookahead_t', *FIELDS, 'stop_x', 'stop_y')
"""CSV columns added by ``--horizon``: the latest look-ahead made at or before the row (lookahead_t: the
time, s as ``t``, of the state it started from; then ``lookahead.FIELDS``: s, m, N, −1 for "none within
the horizon"; the end of its stop path in odom, m); slip_mode then also carries bits 3/4 of the
prediction before the row's own, as published."""
OUTPUTS = ('model_output', 'model_output.csv', 'trajectory.png', 'timeline.png', 'summary.txt')
"""What a run writes into ``--out DIR`` (a bag directory, then files)."""

OUTPUT_TOPICS = (
    (ODOMETRY_TOPIC, Odometry), (CASTER_JOINT_TOPIC, JointState),
    (NORMAL_FORCES_TOPIC, Vector3Stamped), (CONSTRAINT_FORCES_TOPIC, Vector3Stamped),
    (SLIP_MODE_TOPIC, UInt8), (DIAGNOSTICS_TOPIC, DiagnosticArray),
)
LOOKAHEAD_TOPICS = ((PREDICTED_PATH_TOPIC, PathMsg), (STOP_PATH_TOPIC, PathMsg), (LOOKAHEAD_TOPIC, Float64MultiArray),
                    (MARKERS_TOPIC, MarkerArray))
"""What ``--horizon`` adds to the output bag, in model_node's order."""


class OutputExistsError(FileExistsError):
    """``--out`` already holds outputs of a run (or is a file); replacing them needs ``overwrite``."""


class OutputDirError(OSError):
    """``--out`` cannot be made or written (a parent is a file, no permission, a read-only file system)."""


@dataclass
class OfflineResult:
    """What a run produced: the table (COLUMNS → arrays), bag problems (readable lines), runner
    counters, and the bag's other topics (name → message count), which a run does not use."""

    table: dict[str, np.ndarray]
    issues: list[str]
    counters: object
    unpublishable: int
    bag_duration: float
    wall_time: float
    settings: object
    foreign: dict[str, int] = field(default_factory=dict)
    outputs: tuple[str, ...] = ()
    """What ``process`` wrote into ``--out`` (for the summary)."""


def load_settings(params_files: str | Path | Sequence[str | Path]):
    """model_node's settings from parameters files (later files override earlier ones), read and
    validated by model_node's own parameter code without rclpy (``model_parameters.values_from_files``);
    raises ParamsFileError or a ParameterError naming the parameter."""
    files = [params_files] if isinstance(params_files, (str, Path)) else list(params_files)
    return settings_from(values_from_files(files))


def params_file_args(files: Sequence[str | Path]) -> list[str]:
    """``--params-file F`` for each file, for ``--ros-args`` (later files override earlier ones)."""
    return [arg for path in files for arg in ('--params-file', str(path))]


def run(bag: str | Path | BagReader, settings, *, output_bag: Optional[BagWriter] = None,
        progress: Optional[Callable[[float, float], None]] = None, horizon: bool = False) -> OfflineResult:
    """Run the model over the wrench topics of ``bag``; write model_node's topics to ``output_bag``.

    ``bag`` is a path, or a BagReader opened by the caller (who closes it). ``progress(position_s,
    duration_s)`` is called after reading and after the run. Raises BagOpenError if the bag cannot
    be read at all; every other problem ends up in ``OfflineResult.issues``.

    The bag is read and decoded in bulk (``wrench_samples``), the model and the runner's rules run
    over all samples in one compiled call (``engine.loop.run_loop``), and the outputs are encoded
    and written in bulk. ``horizon``: also the look-ahead of model_node (``settings.horizon``) at every
    horizon period of the bag clock, as model_node makes it (``lookahead_of``).
    """
    started = time.perf_counter()
    opened = (contextlib.nullcontext(bag) if isinstance(bag, BagReader)
              else BagReader(bag, gap_s=settings.runner.input_timeout))
    with opened as reader:
        duration = reader.duration_ns / 1e9
        samples = wrench_samples(reader)
        foreign = {i.topic: reader.topics[i.topic].count for i in reader.issues if i.kind == 'foreign_topic'}
        reader.issues[:] = [i for i in reader.issues if i.kind != 'foreign_topic']
        issues = reader.issue_summary()
    if progress is not None:
        progress(0.0, duration)
    model = WalkerModel(settings.params)
    loop = run_loop(model, settings.runner, *samples)
    ticks = Ticks.of(loop, time.perf_counter() - started)
    looks = lookahead_of(ticks, model, settings.horizon) if horizon else None
    if looks is not None:
        ticks = looks.ticks
    if output_bag is not None:
        write_outputs(output_bag, ticks, settings, looks)
    counters = RunnerCounters.of(loop.counts[-1]) if len(loop) else RunnerCounters()
    bag_duration = (loop.clock_ns[-1] - loop.clock_ns[0]) / 1e9 if len(loop) else 0.0
    if progress is not None:
        progress(bag_duration, bag_duration)
    table = ticks.table() if looks is None else {**ticks.table(), **looks.columns()}
    return OfflineResult(table, issues, counters, ticks.unpublishable, bag_duration,
                         time.perf_counter() - started, settings, foreign)


def wrench_samples(reader: BagReader) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The wrench messages of a bag as the arrays of ``engine.loop.run_loop``: receive time (ns),
    handle (−1: undecodable, reported, it only advances the clock), header stamp (s), wrench.

    Messages in the plain layout are decoded in bulk (``bulk.decode_wrench_stamped``); the rest one
    by one with ``messages.wrench_sample`` (the fast CDR path, else rclpy), as model_node reads them.
    """
    handle_of = {topic: index for index, topic in enumerate(WRENCH_TOPICS[h] for h in HANDLES)}
    parts = []
    for raw, rows, classes in reader.blocks({topic: WrenchStamped for topic in handle_of}):
        handles = np.full(len(rows), -1, np.int64)
        connection_handle = np.array([handle_of.get(t, -1) for t in raw.topics], dtype=np.int64)
        handles[:] = connection_handle[raw.connection[rows]]
        frame_ids = {}
        for index, topic in enumerate(raw.topics):
            first = rows[raw.connection[rows] == index][:1]
            sample = unpack_wrench_stamped(raw.data(int(first[0]))) if len(first) else None
            if sample is not None:
                frame_ids[index] = sample.frame_id.encode('utf-8')
        decoded = decode_wrench_stamped(raw, rows, frame_ids)
        stamps, wrenches = decoded.stamp, decoded.wrench
        for k in np.flatnonzero(~decoded.ok):
            i = int(rows[k])
            topic = raw.topics[raw.connection[i]]
            sample = reader.decode(BagMessage(topic, int(raw.time_ns[i]), raw.data(i), classes[topic]), wrench_sample)
            if sample is None:
                handles[k] = -1
            else:
                stamps[k], wrenches[k] = sample.stamp, sample.wrench
        parts.append((raw.time_ns[rows], handles, stamps, wrenches))
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 6))
    return tuple(np.concatenate(column) for column in zip(*parts))


@dataclass(frozen=True)
class Ticks:
    """The ticks of a run that publish (steps > 0, finite outputs), as arrays, and the loop behind them."""

    loop: LoopResult
    published: np.ndarray
    values: np.ndarray
    stamp_ns: np.ndarray
    unpublishable: int
    seconds_per_tick: float

    @classmethod
    def of(cls, loop: LoopResult, wall: float) -> 'Ticks':
        """Select and evaluate the publishing ticks of ``loop`` (``wall`` s: the run so far, for diagnostics)."""
        values = tick_values_of(loop.states)
        stepped = loop.info[:, INFO_STEPS] > 0
        finite = np.all(np.isfinite(values), axis=1)
        published = np.flatnonzero(stepped & finite)
        stamp_ns = np.rint(loop.info[published, INFO_STAMP] * 1e9).astype(np.int64)
        return cls(loop, published, values[published], stamp_ns, int(np.count_nonzero(stepped & ~finite)),
                   wall / max(len(loop), 1))

    def table(self) -> dict[str, np.ndarray]:
        """COLUMNS → arrays, one row per published tick."""
        rows, values, loop = self.published, self.values, self.loop
        t0 = loop.clock_ns[0] if len(loop) else 0
        columns = dict(zip(TICK_VALUES, values.T)) if len(rows) else {name: np.zeros(0) for name in TICK_VALUES}
        table = {'t': (self.stamp_ns - t0) / 1e9, 'stamp_ns': self.stamp_ns}
        for name in ('x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate'):
            table[name] = columns[name]
        for index, name in enumerate(('x_w', 'y_w', 'theta_w')):
            table[name] = loop.states[rows, index]
        table['theta_c'], table['theta_c_rate'] = columns['theta_c'], columns['theta_c_rate']
        for name, column in (('N1', 'n1'), ('N2', 'n2'), ('N3', 'n3'), ('lambda1', 'lam1'), ('lambda2', 'lam2')):
            table[name] = columns[column]
        table['slip_mode'] = columns['slip_mode'].astype(np.int64)
        for index, name in enumerate(COLUMNS[19:31]):
            table[name] = loop.used[rows, index]
        table['stale_left'] = loop.info[rows, INFO_STALE_LEFT].astype(np.int64)
        table['stale_right'] = loop.info[rows, INFO_STALE_RIGHT].astype(np.int64)
        return {name: np.asarray(table[name], dtype=_dtype(name)) for name in COLUMNS}


@dataclass(frozen=True)
class Lookahead:
    """The look-ahead of a run: ``ticks`` with slip_mode bits 3/4 as published, the published rows
    (indices into ``ticks.published``) that predicted, their predictions, and per published row the
    index of the latest prediction at or before it."""

    ticks: Ticks
    rows: np.ndarray
    predictions: list[Prediction]
    latest: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        """LOOKAHEAD_COLUMNS → arrays, one row per published tick."""
        t = self.ticks.table()['t']
        summaries = np.array([p.summary for p in self.predictions]).reshape(-1, len(FIELDS))
        columns = {'lookahead_t': t[self.rows][self.latest]}
        columns.update({name: summaries[self.latest, i] for i, name in enumerate(FIELDS)})
        stops = np.array([p.release_poses[-1, POSE_X:POSE_Y + 1] for p in self.predictions]).reshape(-1, 2)
        columns['stop_x'], columns['stop_y'] = stops[self.latest, 0], stops[self.latest, 1]
        return columns


def lookahead_of(ticks: Ticks, model: WalkerModel, horizon: HorizonConfig) -> Lookahead:
    """model_node's look-ahead over a run: at the first published tick at or past each multiple of
    ``horizon.period`` (HorizonConfig's default when the parameters turn it off) of the model time,
    from that tick's state with the wrenches it integrated; its warning bits go into the slip_mode of
    the ticks after it (the node predicts after publishing). A clock jumping back forgets it."""
    if not horizon.enabled:
        horizon = dataclasses.replace(horizon, period=HorizonConfig.period)
    loop, predictor = ticks.loop, Predictor(horizon)
    published = np.full(len(loop), -1, np.int64)
    published[ticks.published] = np.arange(len(ticks.published))
    values = ticks.values.copy()
    mode = TICK_VALUES.index('slip_mode')
    rows, predictions, latest = [], [], np.zeros(len(ticks.published), np.int64)
    bits, due = 0, -math.inf
    for k in range(len(loop)):
        if loop.info[k, INFO_TIME_RESET]:
            bits, due = 0, -math.inf
            predictor.forget()
        row = published[k]
        if row < 0:
            continue
        values[row, mode] = int(values[row, mode]) | bits
        stamp = loop.info[k, INFO_STAMP]
        if stamp >= due:
            due = next_prediction(stamp, horizon.period)
            prediction = predictor.predict(model.constants, loop.states[k], loop.used[k, 0:6], loop.used[k, 6:12],
                                           stamp)
            bits = prediction.warning_bits
            rows.append(row)
            predictions.append(prediction)
        latest[row] = len(predictions) - 1
    return Lookahead(dataclasses.replace(ticks, values=values), np.array(rows, np.int64), predictions, latest)


def write_outputs(output_bag: BagWriter, ticks: Ticks, settings, looks: Optional[Lookahead] = None) -> None:
    """model_node's topics of every published tick and /diagnostics, at the ticks' bag times, in bulk;
    with ``looks`` also the look-ahead topics after the outputs of each tick that predicted."""
    qos = QoSProfile(depth=settings.output_qos_depth, reliability=ReliabilityPolicy.RELIABLE)
    topics = OUTPUT_TOPICS + (LOOKAHEAD_TOPICS if looks is not None else ())
    for topic, msg_type in topics:
        output_bag.add_topic(topic, msg_type, qos)
    sec, nanosec = np.divmod(ticks.stamp_ns, 1_000_000_000)
    rows = TickEncoder(settings.output).encode_rows(sec, nanosec, ticks.values)
    count, names = len(ticks.published), [topic for topic, _ in topics]
    # message j of tick k: connection of TickEncoder.TOPICS[j], bytes rows[j][k], time: the tick's clock
    tick_connection = np.tile([names.index(topic) for topic in TickEncoder.TOPICS], count)
    sizes = np.array([r.shape[1] for r in rows], np.int64)
    starts = np.concatenate(([0], np.cumsum(sizes * count)[:-1]))
    tick_offset = (starts[None, :] + np.arange(count)[:, None] * sizes[None, :]).ravel()
    tick_time = np.repeat(ticks.loop.clock_ns[ticks.published], len(rows))
    extra = [(clock, names.index(DIAGNOSTICS_TOPIC), serialize_message(array), 0)   # before the tick's outputs
             for clock, array in diagnostics_messages(ticks, settings)]
    if looks is not None:                                                           # after them
        extra += [(clock, names.index(topic), data, 2) for clock, (topic, data) in lookahead_messages(looks, settings)]
    datas = [data for _, _, data, _ in extra]
    extra_length = np.fromiter(map(len, datas), np.int64, len(datas))
    extra_offset = int(np.sum(sizes * count)) + np.concatenate(([0], np.cumsum(extra_length)[:-1])).astype(np.int64)
    buffer = np.concatenate([r.ravel() for r in rows] + [np.frombuffer(b''.join(datas), np.uint8)])
    time_ns = np.concatenate((tick_time, np.array([e[0] for e in extra], np.int64)))
    kind = np.concatenate((np.ones(len(tick_time), np.int64), np.array([e[3] for e in extra], np.int64)))
    order = np.lexsort((np.arange(len(time_ns)), kind, time_ns))   # by time; at one time diagnostics, ticks, look-ahead
    connection = np.concatenate((tick_connection, np.array([e[1] for e in extra], np.int64)))
    offset = np.concatenate((tick_offset, extra_offset))
    length = np.concatenate((np.tile(sizes, count), extra_length))
    output_bag.write_raw(RawMessages(tuple(names), connection[order], time_ns[order], buffer, offset[order],
                                     length[order]))


def lookahead_messages(looks: Lookahead, settings) -> Iterator[tuple[int, tuple[str, bytes]]]:
    """(bag time ns, (topic, serialized message)) of model_node's look-ahead topics, in LOOKAHEAD_TOPICS order."""
    ticks, encoder = looks.ticks, LookaheadEncoder(settings.output.odom_frame_id)
    for row, prediction in zip(looks.rows.tolist(), looks.predictions):
        k = ticks.published[row]
        state, used, stamp = ticks.loop.states[k], ticks.loop.used[k], float(ticks.loop.info[k, INFO_STAMP])
        clock = int(ticks.loop.clock_ns[k])
        for (topic, _), data in zip(LOOKAHEAD_TOPICS, encoder.encode(prediction, state, used, settings.params, stamp)):
            yield clock, (topic, data)


def diagnostics_messages(ticks: Ticks, settings) -> list[tuple[int, DiagnosticArray]]:
    """(bag time ns, DiagnosticArray) as model_node publishes them every ``diagnostics_period`` on the
    bag clock: the runner's counters and flags of each window; the step time is the run's mean per tick."""
    loop = ticks.loop
    if not len(loop):
        return []
    diagnostics = DiagnosticsWindow('offline')
    period_ns = int(round(settings.diagnostics_period * 1e9))
    unpublishable = np.zeros(len(loop), bool)
    stepped = loop.info[:, INFO_STEPS] > 0
    unpublishable[stepped] = True
    unpublishable[ticks.published] = False
    out, next_at, start = [], int(loop.clock_ns[0]) + period_ns, 0
    diagnostics.add(_tick_result(loop, 0, ticks.seconds_per_tick, loop.info[0, INFO_RESIDUAL]))
    for k, clock in enumerate(loop.clock_ns.tolist()):
        if clock < next_at:
            continue
        for _ in range(int(np.count_nonzero(unpublishable[start + 1:k + 1]))):
            diagnostics.add_unpublishable()
        residual = float(loop.info[start + 1:k + 1, INFO_RESIDUAL].max()) if k > start else 0.0
        diagnostics.add(_tick_result(loop, k, ticks.seconds_per_tick, residual))
        array = diagnostics.build(clock * 1e-9)
        if array is not None:
            out.append((clock, array))
        next_at += period_ns
        start = k
    return out


def _tick_result(loop: LoopResult, k: int, step_time: float, residual: float) -> TickResult:
    """Tick k of ``loop`` as the TickResult model_node's diagnostics take."""
    info = loop.info[k]
    return TickResult(stamp=float(info[INFO_STAMP]), state=WalkerState(loop.states[k].copy()),
                      steps=int(info[INFO_STEPS]), stale=(bool(info[INFO_STALE_LEFT]), bool(info[INFO_STALE_RIGHT])),
                      used=(tuple(loop.used[k, 0:6].tolist()), tuple(loop.used[k, 6:12].tolist())),
                      time_reset=bool(info[INFO_TIME_RESET]), counters=RunnerCounters.of(loop.counts[k]),
                      constraint_residual=float(residual), step_time=step_time)


def _dtype(name: str) -> type:
    """The array dtype of a table column."""
    return np.int64 if name in INTEGER_COLUMNS else float


def write_csv(table: dict[str, np.ndarray], path: str | Path, columns: Sequence[str] = COLUMNS,
              every: int = 1) -> None:
    """The table as CSV (header = ``columns``, every ``every``-th row), full float precision."""
    # tolist(): Python ints and floats, whose repr is exact (shortest round-trip for floats); numbers
    # need no CSV quoting, so the lines are joined directly (what csv.writer writes, a quarter faster)
    rows = zip(*(list(map(repr, table[name][::every].tolist())) for name in columns))
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        stream.write(','.join(columns) + '\r\n')
        stream.writelines(line + '\r\n' for line in map(','.join, rows))


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A table written by write_csv (any subset of COLUMNS)."""
    data = np.genfromtxt(path, delimiter=',', names=True, dtype=None, encoding='utf-8')
    return {name: np.asarray(data[name], dtype=_dtype(name)) for name in data.dtype.names}


@dataclass(frozen=True)
class Summary:
    """Headline figures of a run (m, m/s, s, N)."""

    duration: float
    distance: float
    displacement: float
    heading_change: float
    max_speed: float
    rear_sliding_time: float
    caster_sliding_time: float
    lift_off_times: tuple[float, ...]
    min_normal: tuple[float, float, float]


def lift_off_onsets(slip_mode: np.ndarray) -> np.ndarray:
    """Row indices where a wheel lifts off: the lifted bit of ``slip_mode`` set, and clear in the row before."""
    lifted = (slip_mode.astype(int) & LIFTED_BIT) != 0
    return np.flatnonzero(lifted & ~np.concatenate(([False], lifted[:-1])))


def warnings_ahead(slip_mode: np.ndarray, event_bit: int, warning_bit: int) -> list[tuple[int, int]]:
    """(row where ``event_bit`` rises, row where the run of ``warning_bit`` that holds up to it began;
    −1 when the warning was not up at the event) for each rise of the event in ``slip_mode``."""
    mode = slip_mode.astype(int)
    warned = (mode & warning_bit) != 0
    out = []
    for onset in np.flatnonzero(((mode & event_bit) != 0) & ~np.concatenate(([False], (mode[:-1] & event_bit) != 0))):
        off = np.flatnonzero(~warned[:onset + 1])
        first = int(off[-1]) + 1 if len(off) else 0
        out.append((int(onset), first if first <= onset else -1))
    return out


def lookahead_summary(table: dict[str, np.ndarray]) -> str:
    """One line on the look-ahead of a ``--horizon`` run: predictions, warning lead times, stopping."""
    t, mode = table['t'], table['slip_mode']
    leads = []
    for name, event, warning in (('lift', LIFTED_BIT, LIFT_PREDICTED_BIT),
                                 ('rear slide', int(Mode.REAR_SLIDING), SLIDE_PREDICTED_BIT)):
        events = warnings_ahead(mode, event, warning)
        if events:
            if all(b >= 0 for _, b in events):
                leads.append(f'{name} warned ' + ', '.join(f'{t[a] - t[b]:.2f}' for a, b in events) + ' s ahead')
            else:
                leads.append(f'{name} ' + ', '.join(f'warned {t[a] - t[b]:.2f} s ahead' if b >= 0 else 'not warned'
                                                    for a, b in events))
    return (f'  look-ahead      {len(np.unique(table["lookahead_t"]))} predictions; '
            + '; '.join(leads or ['no slide or lift'])
            + f'; stopping distance up to {np.max(table["stop_distance"]):.2f} m')


def summarize(table: dict[str, np.ndarray], period: float) -> Summary:
    """Distance along the path, top speed, time each axle slid, lift-off onsets, minimum N per wheel."""
    if len(table['t']) == 0:
        return Summary(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (), (math.nan,) * 3)
    x, y, mode = table['x'], table['y'], table['slip_mode'].astype(int)
    onsets = lift_off_onsets(mode)
    return Summary(
        duration=float(table['t'][-1]),
        distance=float(np.sum(np.hypot(np.diff(x), np.diff(y)))),
        displacement=float(math.hypot(x[-1] - x[0], y[-1] - y[0])),
        heading_change=float(table['yaw'][-1] - table['yaw'][0]),
        max_speed=float(np.max(np.hypot(table['v_forward'], table['v_left']))),
        rear_sliding_time=float(np.count_nonzero(mode & int(Mode.REAR_SLIDING)) * period),
        caster_sliding_time=float(np.count_nonzero(mode & int(Mode.CASTER_SLIDING)) * period),
        lift_off_times=tuple(float(table['t'][i]) for i in onsets),
        min_normal=tuple(float(np.min(table[n])) for n in ('N1', 'N2', 'N3')),
    )


def summary_text(result: OfflineResult, bag: str, out_dir: Optional[Path] = None) -> str:
    """The one-screen text summary of a run."""
    period = result.settings.runner.period
    s = summarize(result.table, period)
    speed = result.bag_duration / result.wall_time if result.wall_time > 0 else math.inf
    lifts = ', '.join(f'{t:.2f}' for t in s.lift_off_times[:8]) or 'none'
    lines = [
        f'walker_dynamics offline: {bag}',
        f'  bag time        {result.bag_duration:8.2f} s, {len(result.table["t"])} ticks at '
        f'{result.settings.runner.rate_hz:g} Hz, run in {result.wall_time:.2f} s ({speed:.1f}x real time)',
        f'  distance        {s.distance:8.3f} m along the path, {s.displacement:.3f} m start to end, '
        f'heading change {math.degrees(s.heading_change):+.1f} deg',
        f'  max speed       {s.max_speed:8.3f} m/s',
        f'  time sliding    {s.rear_sliding_time:8.3f} s rear axle, {s.caster_sliding_time:.3f} s caster',
        f'  lift-off events {len(s.lift_off_times):8d} (at {lifts} s)',
        f'  min N           N1 caster {s.min_normal[0]:.1f} N, N2 left {s.min_normal[1]:.1f} N, '
        f'N3 right {s.min_normal[2]:.1f} N',
    ]
    for handle in HANDLES:
        c = result.counters.handles[handle]
        lines.append(f'  {handle:5s} wrenches {c.received:8d} received, {c.accepted} used, dropped: '
                     f'{c.non_finite} non-finite, {c.absurd} absurd, {c.out_of_order} out of order')
    if 'lookahead_t' in result.table and len(result.table['t']):
        lines.append(lookahead_summary(result.table))
    if result.unpublishable:
        lines.append(f'  {result.unpublishable} ticks not published (non-finite outputs)')
    lines += [f'  bag problem: {line}' for line in result.issues] or ['  bag problems: none']
    if result.foreign:
        lines.append('  other topics    ' + ', '.join(f'{topic} ({count})' for topic, count
                                                      in sorted(result.foreign.items())) + ' not used')
    if out_dir is not None:
        lines.append(f'  outputs in {out_dir}/: {", ".join(result.outputs)}')
    return '\n'.join(lines)


def check_output_dir(out_dir: str | Path) -> None:
    """Raise OutputDirError unless ``out_dir`` is a directory that can be written, or can be created:
    tried by making (and removing) a directory in it or in its nearest existing parent, before any work."""
    out = Path(out_dir)
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        what = 'is a file' if base == out else f'cannot be created: {base} is a file'
        raise OutputDirError(f'--out {out} {what}, not a directory; choose another --out')
    try:
        Path(tempfile.mkdtemp(prefix='.write-test-', dir=base)).rmdir()
    except OSError as error:
        raise OutputDirError(f'--out {out} cannot be written: {base}: {error.strerror}') from None


def existing_outputs(out_dir: str | Path) -> list[str]:
    """The OUTPUTS an earlier run left in ``out_dir`` (none if it does not exist)."""
    out = Path(out_dir)
    return [name for name in OUTPUTS if os.path.lexists(out / name)]


def process(bag: str | Path | BagReader, out_dir: str | Path, params_files: Sequence[str | Path], *,
            storage: str = 'mcap', plots: bool = True, show_progress: bool = True,
            overwrite: bool = False, horizon: bool = False, settings=None, csv: bool = False) -> OfflineResult:
    """The whole ``offline`` command: run, then write bag, CSV, plots and summary into ``out_dir``.

    Nothing is written before the parameters are valid and the bag is open. The outputs are made in
    a hidden staging directory on the same file system and moved into ``out_dir`` (created with its
    parents if needed) only once all are complete, so an error or Ctrl-C leaves no partial output
    and earlier outputs as they were. OUTPUTS already in ``out_dir`` raise OutputExistsError unless
    ``overwrite``, which replaces them all; other files in ``out_dir`` are left alone. ``horizon``: the
    look-ahead too (``run``): its topics in the bag, LOOKAHEAD_COLUMNS in the CSV, its warnings in the plots.
    ``settings``: model_node's settings already read (``load_settings``; then ``params_files`` is unused).
    ``csv``: also model_output.csv (every tick's outputs and the wrenches used; exact, so it costs more than
    the rest of the run). ``bag``: a path, or a BagReader opened by the caller (who closes it).
    """
    out = Path(out_dir)
    check_output_dir(out)
    existing = existing_outputs(out)
    if existing and not overwrite:
        raise OutputExistsError(f'--out {out} holds the outputs of an earlier run ({", ".join(existing)}); '
                                'pass --overwrite to replace them, or choose another --out')
    settings = load_settings(params_files) if settings is None else settings
    bar = ProgressLine('offline', 1.0, enabled=show_progress)

    def progress(position: float, duration: float) -> None:
        bar.total = max(duration, 1e-9)
        bar.update(position)

    opened = (contextlib.nullcontext(bag) if isinstance(bag, BagReader)
              else BagReader(bag, gap_s=settings.runner.input_timeout))
    with opened as reader, _staging(out) as staging:
        with BagWriter(staging / 'model_output', storage=storage) as writer:
            result = run(reader, settings, output_bag=writer, progress=progress, horizon=horizon)
        bar.total = max(result.bag_duration, 1e-9)
        bar.finish(result.bag_duration)
        if csv:
            write_csv(result.table, staging / 'model_output.csv', COLUMNS + (LOOKAHEAD_COLUMNS if horizon else ()))
        if plots and len(result.table['t']):
            from walker_dynamics.tools.plots import plot_all
            plot_all(result.table, settings.params, staging, period=settings.runner.period)
        result.outputs = ('model_output/ (bag)', *['model_output.csv'] * csv,
                          *['*.png'] * (plots and len(result.table['t']) > 0), 'summary.txt')
        text = summary_text(result, str(reader.path if isinstance(bag, BagReader) else bag), out)
        (staging / 'summary.txt').write_text(text + '\n', encoding='utf-8')
        _commit(staging, out)
    return result


@contextlib.contextmanager
def _staging(out: Path) -> Iterator[Path]:
    """A new hidden directory inside ``out`` (or beside it if ``out`` does not exist yet), so that
    its entries can be renamed into ``out``; removed with whatever is left in it on exit."""
    base = out if out.is_dir() else out.parent
    base.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix='.offline-partial-', dir=base))
    try:
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _commit(staging: Path, out: Path) -> None:
    """Move the finished outputs from ``staging`` into ``out``; earlier OUTPUTS there go into
    ``staging`` (deleted with it). SIGINT/SIGTERM wait until the renames are done."""
    with _signals_held():
        if not out.exists():
            staging.rename(out)  # one atomic rename
            return
        finished = list(staging.iterdir())
        replaced = Path(tempfile.mkdtemp(prefix='replaced-', dir=staging))
        for name in existing_outputs(out):
            (out / name).rename(replaced / name)
        for path in finished:
            path.rename(out / path.name)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Block SIGINT and SIGTERM in this thread; a signal that came meanwhile is handled on exit."""
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics offline BAG --out DIR``."""
    parser = argparse.ArgumentParser(
        prog='offline', description=__doc__.splitlines()[0],
        epilog='Example: offline test/data/sample_bag --out /tmp/walker_run  (see docs/bags.md)')
    parser.add_argument('bags', nargs='+', metavar='BAG_OR_DIR',
                        help='rosbag2 directory (sqlite3 or mcap), a bare .db3/.mcap file, or a folder of bags '
                             '(searched recursively); more than one bag: a batch (see docs/bags.md)')
    parser.add_argument('--out', required=True,
                        help='output directory (created if needed); other files in it are left alone; a batch '
                             'writes each bag into its own subfolder and the fleet report')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace the outputs of an earlier run in --out (default: refuse, exit 2)')
    parser.add_argument('--params', nargs='+', default=[DEFAULT_PARAMS], metavar='FILE',
                        help='model_node parameters file(s), later ones override earlier ones '
                             '(default: the package config/walker.yaml)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage format of the output bag (default mcap)')
    parser.add_argument('--horizon', action='store_true',
                        help="also model_node's look-ahead every horizon_period of the bag clock: its topics in the "
                             'bag, its fields in the CSV, stop points and predicted-lift warnings in the plots')
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    parser.add_argument('--csv', action=argparse.BooleanOptionalAction, default=False,
                        help="also write model_output.csv: every tick's outputs, model coordinates and the wrenches "
                             'used, exact (default off: it costs more than the rest of the run; the bag, summary.txt '
                             "and a batch's fleet report hold what a run found)")
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    from walker_dynamics.tools import batch     # not at the top: batch builds on this module
    batch.add_arguments(parser)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    params = [resolve_config_path(name) for name in args.params]
    missing = [str(path) for path in params if not path.is_file()]
    if missing:
        print(f'offline: no parameters file {", ".join(missing)}', file=sys.stderr)
        return EXIT_INVALID
    if not args.no_plots:
        try:
            require('matplotlib', 'plots', '--no-plots')
        except MissingOptionalLibraryError as error:
            print(f'offline: {error}', file=sys.stderr)
            return EXIT_INVALID
    out = Path(args.out)
    if len(args.bags) > 1 or Path(args.bags[0]).exists() and not batch.is_bag(Path(args.bags[0])):
        return batch.main(args, params)
    try:
        with announced('offline', lambda text: print(text, file=sys.stderr, flush=True)):
            result = process(args.bags[0], out, params, storage=args.storage, plots=not args.no_plots,
                             show_progress=not args.quiet, overwrite=args.overwrite, horizon=args.horizon,
                             csv=args.csv)
    except (OutputExistsError, OutputDirError, ParamsFileError) as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_INVALID
    except BagOpenError as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print('\noffline: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED
    except ParameterError as error:    # a bad value in a parameters file: it names the parameter
        print(f'offline: {" + ".join(map(str, params))}: {error}', file=sys.stderr)
        return EXIT_INVALID
    print(summary_text(result, args.bags[0], out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
