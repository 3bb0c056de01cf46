"""offline: run the walker model over a bag's handle wrenches, as fast as possible, deterministically.

The run goes through the same code as ``model_node`` (walker_dynamics.engine.ModelRunner for the
physics and input handling, walker_dynamics.messages for the output messages, model_node's parameter
reading for the parameters file), on the bag's receive times instead of the node clock:

- every wrench message is handed to the runner as the node's subscription would, its arrival time
  being the clock before it (``replay`` publishes a message, then ``/clock`` at its bag time);
- the bag clock drives a tick timer of period 1/rate_hz as it drives the node's timer on sim time:
  the first message starts the runner's grid, later ticks fire at the first clock value at or past
  each multiple of the period (the runner rounds onto its grid and catches up after gaps).

Writes to ``--out DIR``: ``model_output/`` (a bag with model_node's topics), ``model_output.csv``,
PNG plots and ``summary.txt``; the summary is printed too. The outputs are made in a hidden staging
directory and moved into DIR once all are complete: a failure or Ctrl-C leaves DIR as it was.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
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
from nav_msgs.msg import Odometry
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8

from walker_dynamics.bags import BagOpenError, BagReader, BagWriter
from walker_dynamics.can.paths import resolve_config_path
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.engine import HANDLES, InvalidRunnerParameterError, ModelRunner, TickResult
from walker_dynamics.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, LIFTED_BIT, NORMAL_FORCES_TOPIC,
    ODOMETRY_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS, DiagnosticsWindow, NonFiniteOutputError,
    TickEncoder, TickOutputs, tick_outputs, wrench_sample)
from walker_dynamics.model import InvalidParameterError, Mode, WalkerModel
from walker_dynamics.model_node import DEFAULT_PARAMS_FILE, NODE_NAME, InvalidNodeParameterError, read_settings
from walker_dynamics.progress import ProgressLine

DEFAULT_PARAMS = DEFAULT_PARAMS_FILE
INVALID_PARAMETER_ERRORS = (InvalidNodeParameterError, InvalidRunnerParameterError, InvalidParameterError)
"""What reading a parameters file raises for a bad value (each names the parameter)."""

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
OUTPUTS = ('model_output', 'model_output.csv', 'trajectory.png', 'timeline.png', 'summary.txt')
"""What a run writes into ``--out DIR`` (a bag directory, then files)."""

OUTPUT_TOPICS = (
    (ODOMETRY_TOPIC, Odometry), (CASTER_JOINT_TOPIC, JointState),
    (NORMAL_FORCES_TOPIC, Vector3Stamped), (CONSTRAINT_FORCES_TOPIC, Vector3Stamped),
    (SLIP_MODE_TOPIC, UInt8), (DIAGNOSTICS_TOPIC, DiagnosticArray),
)


class OutputExistsError(FileExistsError):
    """``--out`` already holds outputs of a run (or is a file); replacing them needs ``overwrite``."""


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


def load_settings(params_files: str | Path | Sequence[str | Path]):
    """model_node's settings from parameters files (later files override earlier ones), read by
    model_node's own parameter code.

    A throw-away rclpy context holds a node named ``model_node`` (no topics, no services) that
    declares and validates the parameters exactly as the live node does.
    """
    files = [params_files] if isinstance(params_files, (str, Path)) else list(params_files)
    context = rclpy.Context()
    rclpy.init(args=['offline', '--ros-args', *params_file_args(files)], context=context)
    node = None
    try:
        node = Node(NODE_NAME, context=context, start_parameter_services=False, enable_rosout=False)
        return read_settings(node)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=context)


def params_file_args(files: Sequence[str | Path]) -> list[str]:
    """``--params-file F`` for each file, for ``--ros-args`` (later files override earlier ones)."""
    return [arg for path in files for arg in ('--params-file', str(path))]


def run(bag: str | Path | BagReader, settings, *, output_bag: Optional[BagWriter] = None,
        progress: Optional[Callable[[float, float], None]] = None) -> OfflineResult:
    """Run the model over the wrench topics of ``bag``; write model_node's topics to ``output_bag``.

    ``bag`` is a path, or a BagReader opened by the caller (who closes it). ``progress(position_s,
    duration_s)`` is called now and then. Raises BagOpenError if the bag cannot be read at all;
    every other problem ends up in ``OfflineResult.issues``.
    """
    started = time.perf_counter()
    runner = ModelRunner(WalkerModel(settings.params), settings.runner)
    diagnostics = DiagnosticsWindow('offline')
    encoder = TickEncoder(settings.output)
    period_ns = int(round(1e9 / settings.runner.rate_hz))
    diagnostics_ns = int(round(settings.diagnostics_period * 1e9))
    rows: list[tuple] = []
    unpublishable = 0
    handle_of = {topic: handle for handle, topic in WRENCH_TOPICS.items()}
    if output_bag is not None:
        qos = QoSProfile(depth=settings.output_qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        for topic, msg_type in OUTPUT_TOPICS:
            output_bag.add_topic(topic, msg_type, qos)
        write = output_bag.write

    opened = (contextlib.nullcontext(bag) if isinstance(bag, BagReader)
              else BagReader(bag, gap_s=settings.runner.input_timeout))
    with opened as reader:
        duration = reader.duration_ns / 1e9
        t0 = clock = next_fire = next_diagnostics = None

        def tick() -> None:
            nonlocal unpublishable, next_diagnostics
            result = runner.tick(clock * 1e-9)
            diagnostics.add(result)
            if clock >= next_diagnostics:
                array = diagnostics.build(clock * 1e-9)
                if output_bag is not None and array is not None:
                    write(DIAGNOSTICS_TOPIC, array, clock)
                next_diagnostics += diagnostics_ns
            if result.steps == 0:
                return
            try:
                outputs = tick_outputs(result)
            except NonFiniteOutputError:
                unpublishable += 1
                diagnostics.add_unpublishable()
                return
            rows.append(_row(result, outputs, runner, t0))
            if output_bag is not None:
                for topic, data in zip(TickEncoder.TOPICS, encoder.encode(outputs)):
                    write(topic, data, clock)

        expected = {topic: WrenchStamped for topic in handle_of}
        decode, on_wrench = reader.decode, runner.on_wrench
        for count, message in enumerate(reader.messages(expected)):
            time_ns = message.time_ns
            if clock is None:  # the first clock value starts the runner's grid
                t0 = clock = time_ns
                next_diagnostics = t0 + diagnostics_ns
                tick()
                next_fire = (clock // period_ns + 1) * period_ns
            sample = decode(message, wrench_sample)
            if sample is not None:
                on_wrench(handle_of[message.topic], sample.stamp, sample.wrench, clock * 1e-9)
            if time_ns > clock:
                clock = time_ns
            if clock >= next_fire:  # a timer on the bag clock, phase anchored at time 0 like rcl's
                tick()
                next_fire = (clock // period_ns + 1) * period_ns
            if progress is not None and count % 2000 == 0:
                progress((clock - t0) / 1e9, duration)
        foreign = {i.topic: reader.topics[i.topic].count for i in reader.issues
                   if i.kind == 'foreign_topic'}
        reader.issues[:] = [i for i in reader.issues if i.kind != 'foreign_topic']
        issues = reader.issue_summary()
        duration = (clock - t0) / 1e9 if clock is not None else 0.0
    return OfflineResult(_table(rows), issues, runner.counters, unpublishable, duration,
                         time.perf_counter() - started, settings, foreign)


def _row(result: TickResult, outputs: TickOutputs, runner: ModelRunner, t0_ns: int) -> tuple:
    """One CSV row (COLUMNS) of a published tick."""
    q = result.state.q
    stamp_ns = outputs.sec * 1_000_000_000 + outputs.nanosec
    left, right = runner.used_wrenches(result.stale)
    return ((stamp_ns - t0_ns) / 1e9, stamp_ns,
            outputs.x, outputs.y, outputs.yaw, outputs.v_forward, outputs.v_left, outputs.yaw_rate,
            float(q[0]), float(q[1]), float(q[2]), outputs.theta_c, outputs.theta_c_rate,
            outputs.n1, outputs.n2, outputs.n3, outputs.lam1, outputs.lam2, outputs.slip_mode,
            *left, *right, int(result.stale[0]), int(result.stale[1]))


def _dtype(name: str) -> type:
    """The array dtype of a table column."""
    return np.int64 if name in INTEGER_COLUMNS else float


def _table(rows: list[tuple]) -> dict[str, np.ndarray]:
    """COLUMNS → arrays (INTEGER_COLUMNS exact as int64, the rest float)."""
    columns = zip(*rows) if rows else [()] * len(COLUMNS)
    return {name: np.array(values, dtype=_dtype(name)) for name, values in zip(COLUMNS, columns)}


def write_csv(table: dict[str, np.ndarray], path: str | Path, columns: Sequence[str] = COLUMNS,
              every: int = 1) -> None:
    """The table as CSV (header = ``columns``, every ``every``-th row), full float precision."""
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream)
        writer.writerow(columns)
        # tolist(): Python ints and floats, whose repr is exact (shortest round-trip for floats)
        writer.writerows(zip(*(list(map(repr, table[name][::every].tolist())) for name in columns)))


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
    if result.unpublishable:
        lines.append(f'  {result.unpublishable} ticks not published (non-finite outputs)')
    lines += [f'  bag problem: {line}' for line in result.issues] or ['  bag problems: none']
    if result.foreign:
        lines.append('  other topics    ' + ', '.join(f'{topic} ({count})' for topic, count
                                                      in sorted(result.foreign.items())) + ' not used')
    if out_dir is not None:
        lines.append(f'  outputs in {out_dir}/: model_output/ (bag), model_output.csv, *.png, summary.txt')
    return '\n'.join(lines)


def existing_outputs(out_dir: str | Path) -> list[str]:
    """The OUTPUTS an earlier run left in ``out_dir`` (none if it does not exist)."""
    out = Path(out_dir)
    return [name for name in OUTPUTS if os.path.lexists(out / name)]


def process(bag: str | Path, out_dir: str | Path, params_files: Sequence[str | Path], *,
            storage: str = 'mcap', plots: bool = True, show_progress: bool = True,
            overwrite: bool = False) -> OfflineResult:
    """The whole ``offline`` command: run, then write bag, CSV, plots and summary into ``out_dir``.

    Nothing is written before the parameters are valid and the bag is open. The outputs are made in
    a hidden staging directory on the same file system and moved into ``out_dir`` (created with its
    parents if needed) only once all are complete, so an error or Ctrl-C leaves no partial output
    and earlier outputs as they were. OUTPUTS already in ``out_dir`` raise OutputExistsError unless
    ``overwrite``, which replaces them all; other files in ``out_dir`` are left alone.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f'--out {out} is a file, not a directory; choose another --out')
    existing = existing_outputs(out)
    if existing and not overwrite:
        raise OutputExistsError(f'--out {out} holds the outputs of an earlier run ({", ".join(existing)}); '
                                'pass --overwrite to replace them, or choose another --out')
    settings = load_settings(params_files)
    bar = ProgressLine('offline', 1.0, enabled=show_progress)

    def progress(position: float, duration: float) -> None:
        bar.total = max(duration, 1e-9)
        bar.update(position)

    with BagReader(bag, gap_s=settings.runner.input_timeout) as reader, _staging(out) as staging:
        with BagWriter(staging / 'model_output', storage=storage) as writer:
            result = run(reader, settings, output_bag=writer, progress=progress)
        bar.total = max(result.bag_duration, 1e-9)
        bar.finish(result.bag_duration)
        write_csv(result.table, staging / 'model_output.csv')
        if plots and len(result.table['t']):
            from walker_dynamics.plots import plot_all
            plot_all(result.table, settings.params, staging, period=settings.runner.period)
        (staging / 'summary.txt').write_text(summary_text(result, str(bag), out) + '\n', encoding='utf-8')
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
    parser.add_argument('bag', help='rosbag2 directory (sqlite3 or mcap) or a bare .db3/.mcap file')
    parser.add_argument('--out', required=True,
                        help='output directory (created if needed); other files in it are left alone')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace the outputs of an earlier run in --out (default: refuse, exit 2)')
    parser.add_argument('--params', nargs='+', default=[DEFAULT_PARAMS], metavar='FILE',
                        help='model_node parameters file(s), later ones override earlier ones '
                             '(default: the package config/walker.yaml)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage format of the output bag (default mcap)')
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    params = [resolve_config_path(name) for name in args.params]
    missing = [str(path) for path in params if not path.is_file()]
    if missing:
        print(f'offline: no parameters file {", ".join(missing)}', file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out)
    try:
        result = process(args.bag, out, params, storage=args.storage, plots=not args.no_plots,
                         show_progress=not args.quiet, overwrite=args.overwrite)
    except OutputExistsError as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_INVALID
    except BagOpenError as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print('\noffline: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED
    except INVALID_PARAMETER_ERRORS as error:
        print(f'offline: {" + ".join(map(str, params))}: {error}', file=sys.stderr)
        return EXIT_INVALID
    print(summary_text(result, args.bag, out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
