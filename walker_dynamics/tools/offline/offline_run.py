"""offline_run: one bag through the walker model, as ``offline BAG --out DIR`` runs it (``run``, ``process``).

The run goes through the same code as ``model_node`` (walker_dynamics.engine.ModelRunner for the
physics and input handling, walker_dynamics.interface.messages for the output messages, model_node's parameter
reading for the parameters file), on the bag's receive times instead of the node clock:

- every wrench message is handed to the runner as the node's subscription would, before the clock
  moves to its time (``replay`` publishes a message, then ``/clock`` at its bag time);
- the bag clock drives a tick timer of period 1/rate_hz as it drives the node's timer on sim time:
  the first message starts the runner's grid, later ticks fire at the first clock value at or past
  each multiple of the period and integrate the periods due then (``input_delay``), each its own tick.

``process`` writes to ``--out DIR``: ``model_output/`` (a bag with model_node's topics), PNG plots and
``summary.txt``, with ``--csv`` also ``model_output.csv``; the summary is printed too. The outputs are
made in a hidden staging directory and moved into DIR once all are complete: a failure or Ctrl-C
leaves DIR as it was."""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.engine import RunnerCounters
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.interface.messages import WRENCH_TOPICS
from walker_dynamics.interface.model_parameters import settings_from, values_from_files
from walker_dynamics.model import WalkerModel
from walker_dynamics.parameters import HANDLES
from walker_dynamics.progress import ProgressLine
from walker_dynamics.tools.offline.events import lookahead_summary, summarize
from walker_dynamics.tools.offline.lookahead_replay import LOOKAHEAD_COLUMNS, lookahead_of
from walker_dynamics.tools.offline.odometry_input import check_odometry_topic, odometry_measurements
from walker_dynamics.tools.offline.output_bag import write_outputs
from walker_dynamics.tools.offline.output_dir import (
    OutputExistsError, check_output_dir, commit_outputs, existing_outputs, staging_dir)
from walker_dynamics.tools.offline.table_csv import write_csv
from walker_dynamics.tools.offline.ticks import COLUMNS, OBSERVER_COLUMNS_ALL, Ticks
from walker_dynamics.tools.offline.wrench_input import wrench_samples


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


def load_settings(params_files: str | Path | Sequence[str | Path], observer: str | None = None,
                  adapt: str | None = None):
    """model_node's settings from parameters files (later files override earlier ones), read and
    validated by model_node's own parameter code without rclpy (``model_parameters.values_from_files``);
    ``observer`` (a topic) and ``adapt`` ("mu,m1") stand for ``observer.odom_topic`` and ``observer.adapt``
    (``offline --observer/--adapt``). Raises ParamsFileError or a ParameterError naming the parameter."""
    files = [params_files] if isinstance(params_files, (str, Path)) else list(params_files)
    values = values_from_files(files)
    if observer is not None:
        values['observer.odom_topic'] = observer
    if adapt is not None:
        values['observer.adapt'] = adapt
    return settings_from(values)


def params_file_args(files: Sequence[str | Path]) -> list[str]:
    """``--params-file F`` for each file, for ``--ros-args`` (later files override earlier ones)."""
    return [arg for path in files for arg in ('--params-file', str(path))]


def run(bag: str | Path | BagReader, settings, *, output_bag: Optional[BagWriter] = None,
        progress: Optional[Callable[[float, float], None]] = None, horizon: bool = False,
        horizon_threads: Optional[int] = None) -> OfflineResult:
    """Run the model over the wrench topics of ``bag``; write model_node's topics to ``output_bag``.

    ``bag`` is a path, or a BagReader opened by the caller (who closes it). ``progress(position_s,
    duration_s)`` is called after reading and after the run. Raises BagOpenError if the bag cannot
    be read at all; every other problem ends up in ``OfflineResult.issues``.

    The bag is read and decoded in bulk (``wrench_samples``), the model and the runner's rules run
    over all samples in one compiled call (``engine.loop.run_loop``), and the outputs are encoded
    and written in bulk. ``horizon``: also the look-ahead of model_node (``settings.horizon``) at every
    horizon period of the bag clock, as model_node makes it (``lookahead_of``), its kernels on
    ``horizon_threads`` threads (None: one per CPU, ``lookahead.prediction_workers``).
    """
    started = time.perf_counter()
    opened = (contextlib.nullcontext(bag) if isinstance(bag, BagReader)
              else BagReader(bag, gap_s=settings.runner.input_timeout))
    observer = settings.observer
    with opened as reader:
        duration = reader.duration_ns / 1e9
        samples = wrench_samples(reader)
        odometry = odometry_measurements(reader, settings.odom_topic) if observer.enabled else None
        used = set(WRENCH_TOPICS.values()) | ({settings.odom_topic} if observer.enabled else set())
        foreign = {i.topic: reader.topics[i.topic].count for i in reader.issues
                   if i.kind == 'foreign_topic' and i.topic not in used}
        reader.issues[:] = [i for i in reader.issues if i.kind != 'foreign_topic']
        issues = reader.issue_summary()
    if progress is not None:
        progress(0.0, duration)
    model = WalkerModel(settings.params)
    loop = run_loop(model, settings.runner, *samples, observer, odometry)
    ticks = Ticks.of(loop, time.perf_counter() - started)
    looks = lookahead_of(ticks, model, settings.horizon, observer.adapt, horizon_threads) if horizon else None
    if looks is not None:
        ticks = looks.ticks
    if output_bag is not None:
        write_outputs(output_bag, ticks, settings, looks)
    counters = RunnerCounters.of(loop.counts[-1]) if len(loop) else RunnerCounters()
    bag_duration = (loop.clock_ns[-1] - loop.clock_ns[0]) / 1e9 if len(loop) else 0.0
    if progress is not None:
        progress(bag_duration, bag_duration)
    table = ticks.table() if looks is None else {**ticks.table(), **looks.columns()}
    if observer.enabled:
        table.update(ticks.observer_table(observer.adapt))
    return OfflineResult(table, issues, counters, ticks.unpublishable, bag_duration,
                         time.perf_counter() - started, settings, foreign)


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
    if 'obs_applied' in result.table and len(result.table['t']):
        lines.append(observer_summary(result.table, result.settings.observer.adapt, result.settings.odom_topic))
    if result.unpublishable:
        lines.append(f'  {result.unpublishable} ticks not published (non-finite outputs)')
    lines += [f'  bag problem: {line}' for line in result.issues] or ['  bag problems: none']
    if result.foreign:
        lines.append('  other topics    ' + ', '.join(f'{topic} ({count})' for topic, count
                                                      in sorted(result.foreign.items())) + ' not used')
    if out_dir is not None:
        lines.append(f'  outputs in {out_dir}/: {", ".join(result.outputs)}')
    return '\n'.join(lines)


def observer_summary(table: dict[str, np.ndarray], adapt: Sequence[str], topic: str) -> str:
    """The summary lines of the observer: its measurements and the final estimates."""
    counts = ', '.join(f'{int(table["obs_" + name][-1])} {name}' for name in ('applied', 'late', 'gated'))
    line = f'  observer        {topic}: {int(table["obs_received"][-1])} measurements, {counts}'
    for name in adapt:
        estimate, sd = table['est_' + name][-1], table['est_' + name + '_sd'][-1]
        line += f'\n  estimate        {name} = {estimate:.6g} ± {sd:.2g} (final)'
    return line


def csv_columns(table: dict[str, np.ndarray], horizon: bool) -> tuple[str, ...]:
    """The CSV's columns of a run's table: COLUMNS, the look-ahead's, the observer's (those it has)."""
    observed = tuple(name for name in OBSERVER_COLUMNS_ALL if name in table)
    return COLUMNS + (LOOKAHEAD_COLUMNS if horizon else ()) + observed


def process(bag: str | Path | BagReader, out_dir: str | Path, params_files: Sequence[str | Path], *,
            storage: str = 'mcap', plots: bool = True, show_progress: bool = True,
            overwrite: bool = False, horizon: bool = False, settings=None, csv: bool = False,
            horizon_threads: Optional[int] = None) -> OfflineResult:
    """The whole ``offline`` command: run, then write bag, CSV, plots and summary into ``out_dir``.

    Nothing is written before the parameters are valid and the bag is open. The outputs are made in
    a hidden staging directory on the same file system and moved into ``out_dir`` (created with its
    parents if needed) only once all are complete, so an error or Ctrl-C leaves no partial output
    and earlier outputs as they were. OUTPUTS already in ``out_dir`` raise OutputExistsError unless
    ``overwrite``, which replaces them all; other files in ``out_dir`` are left alone. ``horizon``: the
    look-ahead too (``run``, on ``horizon_threads``): its topics in the bag, LOOKAHEAD_COLUMNS in the CSV, its
    warnings in the plots.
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
    with opened as reader:
        if settings.observer.enabled:       # before any work: a bag without the topic is bad input
            check_odometry_topic(reader, settings.odom_topic)
        with staging_dir(out) as staging:
            with BagWriter(staging / 'model_output', storage=storage) as writer:
                result = run(reader, settings, output_bag=writer, progress=progress, horizon=horizon,
                             horizon_threads=horizon_threads)
            bar.total = max(result.bag_duration, 1e-9)
            bar.finish(result.bag_duration)
            if csv:
                write_csv(result.table, staging / 'model_output.csv', csv_columns(result.table, horizon))
            if plots and len(result.table['t']):
                from walker_dynamics.tools.offline.plots import plot_all
                plot_all(result.table, settings.params, staging, period=settings.runner.period)
            result.outputs = ('model_output/ (bag)', *['model_output.csv'] * csv,
                              *['*.png'] * (plots and len(result.table['t']) > 0), 'summary.txt')
            text = summary_text(result, str(reader.path if isinstance(bag, BagReader) else bag), out)
            (staging / 'summary.txt').write_text(text + '\n', encoding='utf-8')
            commit_outputs(staging, out)
    return result
