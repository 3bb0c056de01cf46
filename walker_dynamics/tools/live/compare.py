"""compare: replay a bag into a live model_node on sim time, record its outputs, compare them tick for tick.

The regression check of docs/bags.md: ``model_node`` (a child process, ``use_sim_time``) gets the bag's
wrenches from ``replay`` (a child process too); its outputs are recorded here and compared with a
reference: ``offline`` on the same bag with the same parameters (default), or a stored bag of
model_node's topics (``--reference``: an earlier ``offline`` output bag or a ``--record``); with the
observer on (``observer.odom_topic``) the bag's odometry is replayed too and offline runs ``--observer``. Both sides
run with the same parameters files plus an overlay of ``input_delay`` (by default the bag's largest
receive − stamp latency plus one and a half periods and ``--margin`` for the node's scheduling, in
whole periods: every sample reaches the node in time), ``max_catchup_ticks`` and the queue depths
(a node held up, e.g. by a long look-ahead, loses no input and no output). The comparison itself
(tick and prediction tables, bit for bit) is ``tools.live.compare_tables``.

A tick is identified by its stamp (ns); its values are the fields of the odometry (pose, twist),
normal and constraint forces and the slip-mode byte, compared bit for bit; with the look-ahead on,
the predicted and stop paths and the summary of each prediction too. Prints the share of identical
ticks, the first tick that differs and by how much, and the worst difference. Exit codes: 0 they
agree (at least ``--min-share`` of the reference ticks published live, identical), 1 they do not
(or a child failed), 2 bad arguments or parameters, 130 Ctrl-C.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from walker_dynamics import processes
from walker_dynamics.can.paths import not_found, resolve_config_path
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.parameters import ParameterError
from walker_dynamics.tools.live.compare_tables import (
    TICK_FIELDS, Record, compare_tables, prediction_table, reference_record, tick_table, write_record)

NODE_NAME = 'walker_compare'
SILENCE_S = 60.0
"""s without a new output after replay ended, before the recording gives up waiting for the last tick."""
QUIET_S = 1.0
"""s without a new output after the last tick's odometry, before the recording ends: the tick's other
topics and the look-ahead that the node publishes after it are still on the way (a busy machine)."""
START_TIMEOUT_S = 300.0
"""s for model_node to subscribe (it compiles its kernels first when the cache is empty)."""


def bag_latency(bag: str | Path) -> float:
    """s: the largest bag receive time − header stamp of the bag's wrench messages (0 if none is later)."""
    from walker_dynamics.bags import BagReader
    from walker_dynamics.tools.offline.wrench_input import wrench_samples

    with BagReader(bag) as reader:
        times, handles, stamps, _ = wrench_samples(reader)
    good = (handles >= 0) & np.isfinite(stamps)
    return float(max(0.0, np.max(times[good] * 1e-9 - stamps[good]))) if np.any(good) else 0.0


def auto_delay(latency: float, margin: float, period: float, limit: float) -> float:
    """s: ``latency`` + ``margin`` + 1.5 periods (a period is integrated half a period early, and one
    period of rounding), in whole periods, at most ``limit``."""
    return min(limit, period * math.ceil((latency + margin) / period + 1.5))


def overlay_file(directory: Path, input_delay: float, catchup: int, depth: int) -> Path:
    """A parameters file for model_node with the comparison's settings (``depth``: both queue depths)."""
    path = directory / 'compare_overlay.yaml'
    path.write_text(f'model_node:\n  ros__parameters:\n    input_delay: {input_delay!r}\n'
                    f'    max_catchup_ticks: {catchup}\n    input_qos_depth: {depth}\n'
                    f'    output_qos_depth: {depth}\n', encoding='utf-8')
    return path


def offline_reference(bag: str | Path, settings, directory: Path) -> Path:
    """``offline``'s output bag of ``bag`` (with the look-ahead when the parameters turn it on)."""
    from walker_dynamics.bags import BagWriter
    from walker_dynamics.tools.offline.offline_run import run

    path = directory / 'offline_output'
    with BagWriter(path, storage='mcap') as writer:
        run(bag, settings, output_bag=writer, horizon=settings.horizon.enabled)
    return path


class Recorder:
    """A node that keeps model_node's outputs (serialized) and the latest /diagnostics values."""

    def __init__(self, node, topics: dict[str, type]):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.node = node
        self.record = Record()
        self.diagnostics: dict[str, dict[str, str]] = {}
        self.last_message = time.monotonic()
        self.last_stamp = -1
        self.diagnostics_stamp = -1
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, msg_type in topics.items():
            node.create_subscription(msg_type, topic, self._keeper(topic), qos, raw=True)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, qos)

    def _keeper(self, topic: str):
        from walker_dynamics.bags.bulk import header_stamp_ns
        from walker_dynamics.interface.messages import ODOMETRY_TOPIC

        def keep(data: bytes) -> None:
            self.record.add(topic, data, time.time_ns())
            self.last_message = time.monotonic()
            if topic == ODOMETRY_TOPIC:
                self.last_stamp = header_stamp_ns(data)
        return keep

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}
        self.diagnostics_stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def counts(self) -> str:
        """Samples received, dropped and late per handle (measurements received, applied, late and gated by the
        observer) and the dynamics' skipped periods, from the latest /diagnostics."""
        handles = [f'{name.split(": ")[-1].split()[0]} {v.get("received")} received, '
                   + (f'{v.get("applied")} applied, {v.get("late")} late, {v.get("gated")} gated' if 'applied' in v
                      else f'{v.get("dropped")} dropped, {v.get("late")} late')
                   for name, v in sorted(self.diagnostics.items()) if 'late' in v]
        dynamics = next((v for n, v in self.diagnostics.items() if n.endswith('dynamics')), {})
        return (f'{"; ".join(handles) or "no /diagnostics"}; skipped periods {dynamics.get("skipped_periods", "?")}, '
                f'overruns {dynamics.get("overruns", "?")} (model_node\'s last /diagnostics, stamped '
                f'{self.diagnostics_stamp * 1e-9:.2f} s: later samples are not counted there)')


def spin_until(node, predicate, timeout: float) -> bool:
    """Spin ``node`` until ``predicate()`` or ``timeout`` s; returns predicate()."""
    import rclpy

    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=0.02)
    return True


def record_live(bag: str, files: Sequence[Path], topics: dict[str, type], rate: float, logs: Path,
                last_stamp: int, inputs: Sequence[str]) -> Recorder:
    """Start model_node and replay (children; the bag's topics ``inputs``), record the outputs until replay is
    done, the node published the tick stamped ``last_stamp`` (ns; or went silent for SILENCE_S) and then
    nothing for QUIET_S."""
    import rclpy
    from rclpy.node import Node

    from walker_dynamics.tools.offline.offline_run import params_file_args

    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=['compare'], signal_handler_options=SignalHandlerOptions.NO)   # SIGINT, SIGTERM: main
    node = Node(NODE_NAME)
    children = []
    try:
        recorder = Recorder(node, topics)
        children.append(_start([sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args',
                                *params_file_args(files), '-p', 'use_sim_time:=true'], logs / 'model_node.log'))
        active = lambda: all(node.count_subscribers(topic) > 0 for topic in inputs)  # noqa: E731
        if not spin_until(node, lambda: active() or children[0].poll() is not None, START_TIMEOUT_S) \
                or children[0].poll() is not None:
            raise ChildFailedError(f'model_node did not start; see {logs / "model_node.log"}')
        children.append(_start([sys.executable, '-m', 'walker_dynamics.tools.live.replay', str(bag), '--quiet',
                                '--wait-for-subscribers', '--rate', repr(rate), '--topics', *inputs],
                               logs / 'replay.log'))
        spin_until(node, lambda: children[1].poll() is not None, math.inf)
        if children[1].returncode != 0:
            raise ChildFailedError(f'replay exited with {children[1].returncode}; see {logs / "replay.log"}')
        spin_until(node, lambda: recorder.last_stamp >= last_stamp
                   or time.monotonic() - recorder.last_message > SILENCE_S, math.inf)
        spin_until(node, lambda: time.monotonic() - recorder.last_message > QUIET_S, math.inf)
        if children[0].poll() is not None:
            raise ChildFailedError(f'model_node exited with {children[0].returncode}; see {logs / "model_node.log"}')
        return recorder
    finally:
        for child in reversed(children):
            processes.stop(child)
        node.destroy_node()
        rclpy.try_shutdown()


class ChildFailedError(RuntimeError):
    """model_node or replay did not start or ended with an error."""


def _start(command: list[str], log: Path):
    with open(log, 'w', encoding='utf-8') as out:
        return processes.start(command, stdout=out, stderr=subprocess.STDOUT)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``compare``."""
    parser = argparse.ArgumentParser(
        prog='compare', description=__doc__.splitlines()[0],
        epilog='Example: compare test/data/sample_bag --params walker.yaml wet_floor.yaml  (see docs/bags.md)')
    parser.add_argument('bag', help='rosbag2 directory (sqlite3 or mcap) or a bare .db3/.mcap file with the wrenches')
    parser.add_argument('--params', nargs='+', default=['walker.yaml'], metavar='FILE',
                        help='model_node parameters file(s), later ones override earlier ones (default walker.yaml)')
    parser.add_argument('--reference', metavar='BAG',
                        help="a bag of model_node's outputs to compare with (default: run offline on BAG)")
    parser.add_argument('--input-delay', type=float, metavar='S',
                        help='input_delay of both runs (default: from the bag\'s latency, see above)')
    parser.add_argument('--margin', type=float, default=1.0, metavar='S',
                        help='s added to the bag\'s latency for the automatic input_delay (default 1.0: the '
                             'node held up by a busy machine)')
    parser.add_argument('--catchup', type=int, default=10000, metavar='N',
                        help='max_catchup_ticks of both runs (default 10000: a stalled node catches up)')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed factor (default 1.0)')
    parser.add_argument('--min-share', type=float, default=1.0, metavar='F',
                        help='agree when at least this share of the reference ticks is identical (default 1)')
    parser.add_argument('--record', metavar='DIR', help='also keep the live outputs as a bag in DIR (a reference)')
    parser.add_argument('--logs', metavar='DIR', help='keep the children\'s logs here (default: a temporary directory)')
    return parser


class NothingToCompareError(RuntimeError):
    """The bag or the reference gives no tick to compare (exit 1: a check that cannot fail says so)."""


@processes.command
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics compare BAG``; exit codes in the module doc."""
    from walker_dynamics.bags import BagOpenError
    from walker_dynamics.parameters import ParamsFileError
    from walker_dynamics.tools.offline.output_dir import OutputDirError

    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    processes.interrupt_on_stop_signals()
    if not (math.isfinite(args.rate) and args.rate > 0.0):
        parser.error('--rate must be a finite number > 0')
    if not 0.0 <= args.min_share <= 1.0:
        parser.error('--min-share must lie in [0, 1]')
    if not (math.isfinite(args.margin) and args.margin >= 0.0):
        parser.error('--margin must be a finite number of seconds >= 0')
    params = [resolve_config_path(name) for name in args.params]
    missing = [name for name, path in zip(args.params, params) if not path.is_file()]
    if missing:
        print(f'compare: --params: {not_found(missing[0])}', file=sys.stderr)
        return EXIT_INVALID
    try:
        return run_comparison(args, params)
    except (ParameterError, ParamsFileError, OutputDirError, InputError) as error:
        print(f'compare: {error}', file=sys.stderr)
        return EXIT_INVALID
    except (ChildFailedError, NothingToCompareError, BagOpenError) as error:
        print(f'compare: {error}', file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print('\ncompare: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED


class InputError(ValueError):
    """A command-line value that cannot be used (exit 2); the message names it."""


def check_outputs(args: argparse.Namespace) -> None:
    """``--record`` (a new folder, or an empty one) and ``--logs`` can be written: InputError or
    OutputDirError naming them, before any work."""
    from walker_dynamics.tools.offline.output_dir import check_output_dir

    if args.record:
        record = Path(args.record)
        if record.is_file() or record.is_dir() and any(record.iterdir()):
            raise InputError(f'--record {record}: exists and is not an empty folder; give a new folder for the bag')
        check_output_dir(record.parent, '--record')
    if args.logs:
        check_output_dir(Path(args.logs), '--logs')


def check_bags(args: argparse.Namespace, topics: dict[str, type]) -> None:
    """The bag has handle wrenches and ``--reference`` is a bag of model_node's ticks; otherwise
    NothingToCompareError (or InputError: a reference that is no bag), before any work."""
    from walker_dynamics.bags import BagOpenError, BagReader
    from walker_dynamics.interface.messages import ODOMETRY_TOPIC, WRENCH_TOPICS

    with BagReader(args.bag) as reader:
        if not sum(reader.topics[t].count for t in WRENCH_TOPICS.values() if t in reader.topics):
            raise NothingToCompareError(f'{args.bag} holds no handle wrenches ({", ".join(WRENCH_TOPICS.values())}): '
                                        'nothing to compare')
    if args.reference is None:
        return
    try:
        with BagReader(args.reference) as reader:
            ticks = reader.topics[ODOMETRY_TOPIC].count if ODOMETRY_TOPIC in reader.topics else 0
    except BagOpenError as error:
        raise InputError(f'--reference {args.reference}: not a bag ({error})') from None
    if not ticks:
        raise NothingToCompareError(f'--reference {args.reference} holds no ticks of model_node ({ODOMETRY_TOPIC}): '
                                    'nothing to compare')


def verdict(agree: bool, rate: float) -> str:
    """The last line of a comparison; a difference at ``rate`` > 1 says that the replay may have outrun
    the live chain (best-effort wrenches lost on the way change the ticks)."""
    if agree:
        return 'compare: agree'
    if rate > 1.0:
        return (f'compare: DIFFER (at --rate {rate:g} the replay may outrun the live chain: wrenches lost on the '
                'way change the ticks; compare at --rate 1 to tell)')
    return 'compare: DIFFER'


def run_comparison(args: argparse.Namespace, params: list[Path]) -> int:
    """The whole command after the arguments are checked; returns the exit code."""
    from walker_dynamics.engine.runner import MAX_INPUT_DELAY_PERIODS
    from walker_dynamics.interface.messages import WRENCH_TOPICS
    from walker_dynamics.tools.offline.offline_run import load_settings
    from walker_dynamics.tools.offline.output_bag import LOOKAHEAD_TOPICS, OUTPUT_TOPICS

    base = load_settings(params)
    check_outputs(args)
    period = base.runner.period
    topics = dict(OUTPUT_TOPICS[:-1] + (LOOKAHEAD_TOPICS if base.horizon.enabled else ()))
    check_bags(args, topics)
    latency = bag_latency(args.bag)
    limit = MAX_INPUT_DELAY_PERIODS * period
    delay = auto_delay(latency, args.margin, period, math.inf) if args.input_delay is None else args.input_delay
    if args.input_delay is None and delay > limit:
        raise InputError(f'--margin {args.margin:g}: the input_delay would be {delay:g} s, more than model_node '
                         f'takes ({limit:g} s, {MAX_INPUT_DELAY_PERIODS} periods)')
    with tempfile.TemporaryDirectory(prefix='walker-compare-') as tmp:
        directory = Path(tmp)
        logs = Path(args.logs) if args.logs else directory
        logs.mkdir(parents=True, exist_ok=True)
        files = [*params, overlay_file(directory, delay, args.catchup, 10000)]
        settings = load_settings(files)
        reference_bag = args.reference or offline_reference(args.bag, settings, directory)
        print(f'compare: {args.bag}, input_delay {delay:g} s (bag latency up to {1e3 * latency:.1f} ms), '
              f'reference {"offline" if args.reference is None else args.reference}', flush=True)
        reference = reference_record(reference_bag, topics)
        expected = tick_table(reference)
        if not expected:
            raise NothingToCompareError('the reference holds no ticks (the bag gave the model no tick): '
                                        'nothing to compare')
        inputs = [*WRENCH_TOPICS.values(), *([settings.odom_topic] if settings.observer.enabled else [])]
        recorder = record_live(args.bag, files, topics, args.rate, logs, max(expected, default=-1), inputs)
        if args.record:
            with contextlib.suppress(OSError):
                Path(args.record).rmdir()       # an empty folder given: the bag takes its place
            write_record(recorder.record, topics, Path(args.record))
        results = [('ticks', compare_tables(tick_table(recorder.record), expected, TICK_FIELDS))]
        if settings.horizon.enabled:
            results.append(('predictions', compare_tables(prediction_table(recorder.record),
                                                          prediction_table(reference))))
    agree = True
    for name, result in results:
        print(f'  {name:11s} {result.identical} of {result.reference} identical ({100 * result.share:.2f} %), '
              f'{result.missing} not published live, {result.live} published live')
        print(f'  {"":11s} first difference: {result.first or "none"}')
        worst = f'{result.worst:.3g} ({result.worst_field})' if result.worst else 'none (bit-identical)'
        print(f'  {"":11s} worst difference: {worst}')
        agree = agree and result.share >= args.min_share
    print(f'  live        {recorder.counts()}')
    print(verdict(agree, args.rate))
    return 0 if agree else EXIT_FAILED


if __name__ == '__main__':
    sys.exit(main())
