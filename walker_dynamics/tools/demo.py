"""demo: the whole chain without hardware, in one command (the README's main command).

1. ``model_node`` starts as its own process with the parameters file;
2. in this process, on one single-threaded executor: the load-cell emulator plays the scenario as
   CAN frames on python-can's ``virtual`` bus (it only links buses inside one process), the CAN
   driver decodes them into the two handle wrenches, and a recorder writes the wrenches, the model's
   outputs and /diagnostics into a bag (walker_dynamics.bags);
3. ``offline`` runs on the recorded bag and writes the plots and the summary.

Nothing is left running: model_node is stopped in every case (also on Ctrl-C).
"""
from __future__ import annotations

import argparse
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

from walker_dynamics import processes
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID

DEFAULT_SCENARIO = 'scenarios/demo.yaml'
DEFAULT_PARAMS = ('walker.yaml', 'wet_floor.yaml')
CAN_CHANNEL = 'walker_demo'
MODEL_START_TIMEOUT = 30.0
STOP_TIMEOUT = 5.0


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``demo``."""
    parser = argparse.ArgumentParser(
        prog='demo', description=__doc__.splitlines()[0],
        epilog='Outputs: OUT/demo_bag (everything recorded), OUT/offline/ (plots, CSV, summary). '
               'See README.md and docs/bags.md.')
    parser.add_argument('--out', default='demo_output',
                        help='output directory (default ./demo_output; replaced if it holds a demo)')
    parser.add_argument('--scenario', default=DEFAULT_SCENARIO,
                        help=f'scenario file (default config/{DEFAULT_SCENARIO})')
    parser.add_argument('--params', nargs='+', default=list(DEFAULT_PARAMS), metavar='FILE',
                        help='model_node parameters files, later ones override earlier ones (default: '
                             + ' + '.join(f'config/{name}' for name in DEFAULT_PARAMS)
                             + ', a floor slippery enough for the shove to slide the walker)')
    parser.add_argument('--profile', default='can_profile_sri_m8123b2.yaml',
                        help='CAN protocol profile of the emulated load cells (default: SRI, streaming)')
    parser.add_argument('--sensor-rate', type=_positive_rate, default=500.0,
                        help='Hz, load-cell sample rate of the emulator (default 500)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage format of the recorded bag (default mcap)')
    parser.add_argument('--sample-out', metavar='DIR',
                        help='also write the wrench topics alone to the bag DIR (the test sample)')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    return parser


def _positive_rate(text: str) -> float:
    """argparse type of ``--sensor-rate``: a finite rate > 0, Hz."""
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a rate > 0 Hz, got {text}')
    return value


def model_node_command(params: list[Path]) -> list[str]:
    """model_node as its own process, from this interpreter (works in a venv and a colcon install)."""
    from walker_dynamics.tools.offline import params_file_args
    return [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', *params_file_args(params)]


def record(args: argparse.Namespace, params: list[Path], scenario_path: Path, bag: Path,
           model_log: Path) -> dict[str, int]:
    """Steps 1 and 2: run the live chain for the scenario's duration; returns messages per topic."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import UInt8

    from walker_dynamics.bags import BagWriter
    from walker_dynamics.nodes.can_driver_node import CanDriverNode
    from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
    from walker_dynamics.nodes.messages import ODOMETRY_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS
    from walker_dynamics.tools.offline import OUTPUT_TOPICS
    from walker_dynamics.progress import ProgressLine
    from walker_dynamics.bags.recorder import BagRecorder
    from walker_dynamics.scenario import Scenario

    scenario = Scenario.from_yaml(scenario_path)
    reliable = QoSProfile(depth=100)
    topics = {**{topic: (WrenchStamped, qos_profile_sensor_data) for topic in WRENCH_TOPICS.values()},
              **{topic: (msg_type, reliable) for topic, msg_type in OUTPUT_TOPICS}}
    bus = [Parameter('interface', value='virtual'), Parameter('channel', value=CAN_CHANNEL),
           Parameter('profile', value=args.profile)]
    with open(model_log, 'w', encoding='utf-8') as log:  # dies with the demo, even on SIGKILL
        model = processes.start(model_node_command(params), stdout=log, stderr=subprocess.STDOUT)
    signal.signal(signal.SIGINT, _on_ctrl_c)  # Ctrl-C = KeyboardInterrupt, also when started with SIGINT ignored
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    executor = SingleThreadedExecutor()
    try:
        with BagWriter(bag, storage=args.storage) as writer:
            recorder = BagRecorder(writer, topics)
            nodes.append(recorder)
            latest = {}
            recorder.create_subscription(Odometry, ODOMETRY_TOPIC,
                                         lambda m: latest.__setitem__('odom', m), reliable)
            recorder.create_subscription(UInt8, SLIP_MODE_TOPIC,
                                         lambda m: latest.__setitem__('mode', m.data), reliable)
            executor.add_node(recorder)
            _wait_for_model(executor, recorder, model, model_log)
            # the emulator listens before the driver opens the bus and sends its start command
            nodes.append(LoadCellEmulatorNode(scenario=scenario, parameter_overrides=[
                *bus, Parameter('rate_hz', value=float(args.sensor_rate))]))
            nodes.append(CanDriverNode(parameter_overrides=bus))
            for node in nodes[1:]:
                executor.add_node(node)
            progress = ProgressLine('demo', scenario.duration, enabled=not args.quiet)
            start = time.monotonic()
            while (elapsed := time.monotonic() - start) < scenario.duration + 0.3:
                executor.spin_once(timeout_sec=0.01)
                _CtrlC.check()
                if model.poll() is not None:
                    raise RuntimeError(f'model_node exited with {model.returncode}; see {model_log}')
                progress.update(min(elapsed, scenario.duration), _status(latest))
            progress.finish(scenario.duration, _status(latest))
            for node in (nodes.pop(), nodes.pop()):  # driver, emulator; the recorder drains the rest
                executor.remove_node(node)
                node.destroy_node()
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.02)
                _CtrlC.check()
            return dict(recorder.counts)
    finally:
        processes.stop(model, STOP_TIMEOUT)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


class _CtrlC:
    """Whether Ctrl-C came. The KeyboardInterrupt the handler raises can be lost: raised inside an
    rclpy callback it reaches main as another exception (pybind11: "RuntimeError: Unable to convert
    call argument"), raised inside a ``__del__`` Python prints and drops it. So every loop and every
    stage also checks the flag (``check``)."""

    seen = False

    @classmethod
    def check(cls) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came, even if its first KeyboardInterrupt was lost."""
        if cls.seen:
            raise KeyboardInterrupt


def _on_ctrl_c(signum: int, frame) -> None:
    """SIGINT handler: remember it, then raise KeyboardInterrupt as Python's default handler does."""
    _CtrlC.seen = True
    raise KeyboardInterrupt


def _wait_for_model(executor, recorder, model: subprocess.Popen, model_log: Path) -> None:
    from walker_dynamics.nodes.messages import ODOMETRY_TOPIC
    deadline = time.monotonic() + MODEL_START_TIMEOUT
    while recorder.count_publishers(ODOMETRY_TOPIC) == 0:
        if model.poll() is not None:
            raise RuntimeError(f'model_node exited with {model.returncode} at start-up:\n'
                               + model_log.read_text(encoding='utf-8'))
        if time.monotonic() > deadline:
            raise RuntimeError(f'model_node did not come up within {MODEL_START_TIMEOUT:g} s; '
                               f'see {model_log}')
        executor.spin_once(timeout_sec=0.05)
        _CtrlC.check()


def _status(latest: dict) -> str:
    odom = latest.get('odom')
    if odom is None:
        return 'waiting for the model'
    twist = odom.twist.twist.linear
    mode = latest.get('mode', 0)
    flags = ','.join(name for bit, name in ((1, 'rear sliding'), (2, 'caster sliding'), (4, 'lifted'))
                     if mode & bit) or 'rolling'
    return (f'x {odom.pose.pose.position.x:+6.2f} m  y {odom.pose.pose.position.y:+6.2f} m  '
            f'v {twist.x:+5.2f} m/s  {flags}')


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics demo`` and ``./run-demo.sh``."""
    argv = sys.argv if argv is None else argv
    from rclpy.utilities import remove_ros_args
    args = build_parser().parse_args(remove_ros_args(argv)[1:])

    import shutil

    from rclpy.executors import ExternalShutdownException

    from walker_dynamics.bags import copy_topics
    from walker_dynamics.can import InvalidCanParameterError
    from walker_dynamics.can.paths import resolve_config_path
    from walker_dynamics.nodes.messages import WRENCH_TOPICS
    from walker_dynamics.tools.offline import process, summarize
    from walker_dynamics.scenario import ScenarioError

    params = [resolve_config_path(name) for name in args.params]
    scenario = resolve_config_path(args.scenario)
    for option, path in (*(('--params', p) for p in params), ('--scenario', scenario),
                         ('--profile', resolve_config_path(args.profile))):
        if not path.is_file():
            print(f'demo: {option}: {path} not found', file=sys.stderr)
            return EXIT_INVALID
    out = Path(args.out).absolute()
    bag, offline_dir = out / 'demo_bag', out / 'offline'
    for old in (bag, offline_dir):
        if old.exists():
            shutil.rmtree(old)
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    print(f'demo: scenario {scenario.name}, parameters {" + ".join(p.name for p in params)}, '
          f'outputs in {out}', flush=True)
    try:
        counts = record(args, params, scenario, bag, out / 'model_node.log')
        _CtrlC.check()
        print('demo: recorded ' + ', '.join(f'{topic} {n}' for topic, n in sorted(counts.items())),
              flush=True)
        if args.sample_out:
            sample = copy_topics(bag, args.sample_out, list(WRENCH_TOPICS.values()), storage='mcap',
                                 compress=True)
            print(f'demo: wrench-only sample bag {args.sample_out}: {sample}')
        result = process(bag, offline_dir, params, show_progress=not args.quiet, horizon=True)
        _CtrlC.check()
    except (InvalidCanParameterError, ScenarioError) as error:  # a readable file with bad content
        print(f'demo: {error}', file=sys.stderr)
        return EXIT_INVALID
    except (KeyboardInterrupt, ExternalShutdownException, RuntimeError) as error:
        if isinstance(error, RuntimeError) and not _CtrlC.seen:  # else: Ctrl-C, converted by rclpy
            print(f'demo: {error}', file=sys.stderr)
            return EXIT_FAILED
        print('\ndemo: interrupted, everything stopped', file=sys.stderr)
        return EXIT_INTERRUPTED
    summary = (offline_dir / 'summary.txt').read_text(encoding='utf-8')
    print(summary, end='')
    s = summarize(result.table, result.settings.runner.period)
    if s.rear_sliding_time + s.caster_sliding_time == 0.0 or not s.lift_off_times:
        print('demo: note: this run shows no sliding or no lift-off; the scenario may need tuning')
    print(f'demo: done in {time.monotonic() - started:.1f} s. Plots: {offline_dir / "trajectory.png"}, '
          f'{offline_dir / "timeline.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
