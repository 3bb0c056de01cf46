"""Benchmark of the look-ahead, figures printed, never asserted (≤ ~30 s).

1. One prediction (``engine.lookahead.Predictor.predict``: hold and release roll-outs, 2 s at 5 ms,
   i.e. 400 steps each, plus the trend roll-out of the wrenches' recent rate, 60 steps) from a walker
   rolling at walking pace under a forward push that varies, compiled; then its four messages as CDR
   bytes (two nav_msgs/Path, the summary, the MarkerArray: interface/lookahead_messages.py), as model_node
   publishes them. Target ≤ 1 ms a prediction.
2. model_node CPU (% of one core, from /proc, as bench/bench_node.py measures it) at 200 Hz × 2
   substeps with the look-ahead at 20 Hz (horizon_period 0.05) and with it off (0), in the same run:
   without input (at rest) and with both handles pushing forward at 100 Hz (rolling: full roll-outs).
   Target ≤ 10 % of a core in total.
3. Per stream, every prediction of an ``offline --horizon`` run (``lookahead_of`` on one thread), by
   thread CPU time around ``Predictor.predict``: min, median, p99, max (targets max ≤ 5× and p99 ≤ 3×
   the median) on the sample bag (shipped and wet-floor parameters), the demo scenario's stream (walker.yaml +
   wet_floor.yaml, as the demo records it) and a generated stream of leans and shoves that lift and
   slide; then ``offline --horizon`` against the plain run on the sample bag (the summary's ``run in``
   of the command, and warm in-process CPU; no plots; target ≤ 3×) and the encoding of a 200-pose
   prediction (target ≤ 0.2 ms). With ``--baseline REV`` the same in a worker process on that
   revision's package, interleaved stream by stream with this tree's.

Run: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=<yours> python bench/bench_lookahead.py
     [--only streams --baseline d807263]
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from walker_dynamics import processes

REPO = Path(__file__).absolute().parent.parent
CONFIG = REPO / 'config' / 'walker.yaml'
WALK = [0.0, 4.0, -20.0, 0.0, 0.0, 0.0]
"""N: a forward push per handle (frame 1), the walker rolls at about 1 m/s after 2 s."""
INPUT_RATE_HZ = 100.0
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
WET = REPO / 'config' / 'wet_floor.yaml'
STREAMS = {'sample, shipped': [CONFIG], 'sample, wet floor': [CONFIG, WET], 'demo scenario': [CONFIG, WET],
           'lifts and slides': [CONFIG, WET]}
"""Streams of section 3 and their parameters files."""
LIFTS_AND_SLIDES = {'rate_hz': 1000, 'noise': {'force': 0.3, 'torque': 0.01, 'seed': 3}, 'segments': [
    {'until': 0.5 + 2.5 * k + dt, 'ramp': ramp, 'left': left, 'right': right}
    for k, (lean, shove) in enumerate(((350, 13), (300, 16), (380, 11), (330, 14)))
    for dt, ramp, left, right in ((0.0, 0.0, [0, 0, -10, 0, 0, 0], [0, 0, -10, 0, 0, 0]),
                                  (0.8, 0.3, [shove, 0, -40, 0, 0, 0], [shove, 0, -40, 0, 0, 0]),
                                  (1.3, 0.2, [0, 0, -10, 0, 0, 0], [0, 0, -10, 0, 0, 0]),
                                  (2.2, 0.4, [-25, 0, -lean, 0, 0, 0], [0, 0, 0, 0, 0, 0]))]}
"""A scenario (``scenario.Scenario.from_mapping``) of four shoves that slide the walker sideways on the wet
floor, each followed by a lean on the left handle that lifts the right rear wheel, from rest in between."""


def prediction_figures(repeats: int) -> tuple[list[float], list[float], int, int]:
    """(µs per prediction, µs per translation into messages, hold steps, release steps, trend steps)."""
    from walker_dynamics.engine.lookahead import HorizonConfig, Predictor
    from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
    from walker_dynamics.model import WalkerModel, WalkerParams
    params = WalkerParams.from_yaml(CONFIG)
    model, config = WalkerModel(params), HorizonConfig()
    state, push = model.initial_state(), np.array(WALK)
    for _ in range(400):
        state = model.step(state, push, push, config.step)
    predictor, encoder = Predictor(config), LookaheadEncoder('odom')
    prediction = predictor.predict(model.constants, state.packed, push, push)       # compile / load
    kernel, shell = [], []
    for k in range(repeats):
        stamp = k * config.period
        varying = push * (1.0 + 0.01 * (k % 2))              # a trend on every prediction (its worst case)
        started = time.perf_counter()
        prediction = predictor.predict(model.constants, state.packed, varying, varying, stamp)
        middle = time.perf_counter()
        encoder.encode(prediction, state.packed, (*varying, *varying), params, stamp)
        kernel.append(1e6 * (middle - started))
        shell.append(1e6 * (time.perf_counter() - middle))
    release_steps = int(round(prediction.release_times[-1] / config.step))
    return kernel, shell, config.steps, release_steps, config.trend_steps


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux /proc)."""
    import os
    fields = Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def node_cpu(horizon_period: float, window: float) -> tuple[float, float, int]:
    """model_node at 200 Hz × 2 with ``horizon_period``: (CPU % at rest, CPU % pushed, look-ahead
    messages received while pushed)."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray

    from walker_dynamics.interface.messages import LOOKAHEAD_TOPIC, ODOMETRY_TOPIC, WRENCH_TOPICS, array_to_wrench
    process = processes.start([sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args',
                               '--params-file', str(CONFIG), '-p', 'rate_hz:=200.0', '-p', 'substeps:=2',
                               '-p', f'horizon_period:={horizon_period}'],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    node = rclpy.create_node('bench_lookahead_probe')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    state = {'push': False, 'looks': 0}
    pubs = [node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data) for h in ('left', 'right')]
    node.create_subscription(Float64MultiArray, LOOKAHEAD_TOPIC,
                             lambda _: state.__setitem__('looks', state['looks'] + 1),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def publish() -> None:
        if state['push']:
            stamp = node.get_clock().now().nanoseconds * 1e-9
            for pub in pubs:
                pub.publish(array_to_wrench(WALK, stamp, 'load_cell'))
    node.create_timer(1.0 / INPUT_RATE_HZ, publish)

    def spin(seconds: float, predicate=lambda: False) -> bool:
        deadline = time.monotonic() + seconds
        while not predicate() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        return predicate()

    def measure() -> float:
        start_cpu, start = cpu_seconds(process.pid), time.monotonic()
        spin(window)
        return 100.0 * (cpu_seconds(process.pid) - start_cpu) / (time.monotonic() - start)
    try:
        if not spin(30.0, lambda: node.count_publishers(ODOMETRY_TOPIC) > 0 and pubs[0].get_subscription_count() > 0):
            raise RuntimeError('model_node did not come up')
        spin(1.0)
        idle = measure()
        state['push'] = True
        spin(1.0)
        state['looks'] = 0
        pushed = measure()
        return idle, pushed, state['looks']
    finally:
        executor.shutdown()
        node.destroy_node()
        processes.stop(process)


def stream_samples(name: str, runner):
    """``run_loop``'s wrench arrays of stream ``name`` (STREAMS)."""
    from walker_dynamics.bags import BagReader
    from walker_dynamics.scenario import Scenario
    from walker_dynamics.tools.offline.wrench_input import wrench_samples
    sys.path.insert(0, str(REPO / 'test'))   # synthetic_bags, shared with the tests
    from synthetic_bags import scenario_samples
    if name.startswith('sample'):
        with BagReader(SAMPLE, gap_s=runner.input_timeout) as reader:
            return wrench_samples(reader)
    scenario = (Scenario.from_yaml(REPO / 'config' / 'scenarios' / 'demo.yaml') if name == 'demo scenario'
                else Scenario.from_mapping(LIFTS_AND_SLIDES))
    return scenario_samples(scenario)


def stream_figures(name: str) -> dict:
    """ms of thread CPU per prediction of stream ``name``, and for a sample stream the CPU s of a plain
    and a ``--horizon`` offline run (best of 3, interleaved) and ms per 200-pose encoding."""
    from walker_dynamics.engine import lookahead
    from walker_dynamics.engine.loop import run_loop
    from walker_dynamics.model import WalkerModel
    from walker_dynamics.tools.offline.lookahead_replay import lookahead_of
    from walker_dynamics.tools.offline.offline_run import load_settings, process
    from walker_dynamics.tools.offline.ticks import Ticks
    settings = load_settings(STREAMS[name])
    model = WalkerModel(settings.params)
    samples = stream_samples(name, settings.runner)
    original, times = lookahead.Predictor.predict, []

    def timed(self, *args, **kwargs):
        started = time.thread_time()
        prediction = original(self, *args, **kwargs)
        times.append(1e3 * (time.thread_time() - started))
        return prediction
    ticks = Ticks.of(run_loop(model, settings.runner, *samples), 0.0)
    one_thread = {'workers': 1} if 'workers' in inspect.signature(lookahead_of).parameters else {}   # a baseline's
    lookahead_of(ticks, model, settings.horizon, **one_thread)   # compiled / loaded
    times.clear()
    lookahead.Predictor.predict = timed
    lookahead_of(ticks, model, settings.horizon, **one_thread)   # each prediction on this thread
    lookahead.Predictor.predict = original
    figures = {'predict_ms': times}
    if name.startswith('sample'):
        with tempfile.TemporaryDirectory() as out:
            runs = {False: [], True: []}
            for _ in range(4):
                for horizon in (False, True):
                    started = time.process_time()
                    process(SAMPLE, out, [], settings=settings, plots=False, show_progress=False, overwrite=True,
                            horizon=horizon)
                    runs[horizon].append(time.process_time() - started)
        figures['offline_s'] = [min(runs[False][1:]), min(runs[True][1:])]
        figures['offline_cli_s'] = offline_cli_figures(STREAMS[name])
        figures['encode_ms'] = encode_figures()
    return figures


def offline_cli_figures(params: list[Path], rounds: int = 3) -> list[float]:
    """The ``run in`` s of ``offline``'s summary (bag read, run, look-ahead, output bag; no plots) on the
    sample, each run a process of its own as a user starts it: [plain, --horizon], medians of ``rounds``."""
    import re
    import statistics
    runs: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as out:
        for _ in range(rounds):
            for horizon in (False, True):
                done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.offline.offline', str(SAMPLE),
                                       '--out', out, '--overwrite', '--no-plots', '--quiet', '--params',
                                       *map(str, params), *(['--horizon'] if horizon else [])],
                                      capture_output=True, text=True, check=True)
                runs[horizon].append(float(re.search(r'run in ([\d.]+) s', done.stdout).group(1)))
    return [statistics.median(runs[False]), statistics.median(runs[True])]


def encode_figures(repeats: int = 300) -> list[float]:
    """ms per encoding (LookaheadEncoder.encode) of a prediction whose two paths have 200 poses each, other
    predictions' lengths between."""
    import dataclasses
    from walker_dynamics.engine.lookahead import HorizonConfig, Predictor
    from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
    from walker_dynamics.model import WalkerModel, WalkerParams
    params = WalkerParams.from_yaml(CONFIG)
    model, push = WalkerModel(params), np.array(WALK)
    state = model.initial_state(speed=1.0).packed
    rolling = Predictor(HorizonConfig(horizon=10.0, path_dt=0.05, step=0.01, trend=0.0, period=0.5)).predict(
        model.constants, state, push, push)
    full = dataclasses.replace(rolling, release_poses=rolling.hold_poses, release_times=rolling.hold_times)
    encoder, wrenches, rng, times = LookaheadEncoder('odom'), np.concatenate([push, push]), np.random.default_rng(1), []
    for k in range(2 * repeats):
        n, m = (200, 200) if k % 2 else (int(v) for v in rng.integers(1, 200, 2))
        cut = dataclasses.replace(full, hold_poses=full.hold_poses[:n], hold_times=full.hold_times[:n],
                                  release_poses=full.release_poses[:m], release_times=full.release_times[:m])
        started = time.thread_time()
        encoder.encode(cut, state, wrenches, params, 1.0)
        if k % 2:
            times.append(1e3 * (time.thread_time() - started))
    return times


def baseline_tree(revision: str) -> tuple[Path, Path]:
    """(package root, kernel cache) of ``revision``'s walker_dynamics, extracted once into the temp dir."""
    sha = subprocess.run(['git', '-C', str(REPO), 'rev-parse', revision], capture_output=True, text=True,
                         check=True).stdout.strip()
    root = Path(tempfile.gettempdir()) / f'bench_lookahead-{sha[:12]}'
    if not (root / 'walker_dynamics').is_dir():
        root.mkdir(exist_ok=True)
        archive = subprocess.run(['git', '-C', str(REPO), 'archive', sha, 'walker_dynamics'], capture_output=True,
                                 check=True).stdout
        subprocess.run(['tar', '-x', '-C', str(root)], input=archive, check=True)
    return root, root / 'cache'


def worker(name: str, tree: tuple[Path, Path] | None) -> dict:
    """stream_figures(name) in a process of its own, on ``tree``'s package (None: this one)."""
    env = dict(os.environ)
    if tree is not None:
        env['PYTHONPATH'], env['WALKER_DYNAMICS_CACHE'] = str(tree[0]), str(tree[1])
    done = subprocess.run([sys.executable, __file__, '--worker', name], env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f'worker {name!r} failed: {done.stderr[-2000:]}')
    return json.loads(done.stdout.splitlines()[-1])


def print_streams(baseline: str | None) -> None:
    trees = {'this tree': None, **({baseline: baseline_tree(baseline)} if baseline else {})}
    print('3. ms of thread CPU per prediction (offline --horizon\'s predictions): min | median | p99 | max '
          '(p99/median, max/median; targets 3x, 5x)', flush=True)
    offline = {}
    for name in STREAMS:
        for label, tree in trees.items():
            figures = worker(name, tree)
            t = np.array(figures['predict_ms'])
            median = np.median(t)
            print(f'  {name:18s} {label:10s} {len(t):4d} predictions: {t.min():6.2f} | {median:6.2f} | '
                  f'{np.percentile(t, 99):7.2f} | {t.max():8.2f}  ({np.percentile(t, 99) / median:.1f}x, '
                  f'{t.max() / median:.1f}x)', flush=True)
            if 'offline_s' in figures:
                offline[name, label] = figures
    print('   offline on the sample, plain | --horizon (ratio; target 3x): the summary\'s "run in" of the command '
          '(a process each, median of 3) and in-process CPU s (warm, best of 3, no plots); '
          'encoding a 200-pose prediction, ms: median | p99 (target 0.2)')
    for (name, label), figures in offline.items():
        plain, horizon = figures['offline_s']
        cli_plain, cli_horizon = figures['offline_cli_s']
        encode = figures['encode_ms']
        print(f'  {name:18s} {label:10s} {cli_plain:5.2f} | {cli_horizon:5.2f} s ({cli_horizon / cli_plain:.1f}x); '
              f'{plain:5.2f} | {horizon:5.2f} s ({horizon / plain:.1f}x); '
              f'{np.median(encode):.3f} | {np.percentile(encode, 99):.3f} ms', flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=300, help='predictions timed')
    parser.add_argument('--cpu-window', type=float, default=3.0, help='s per CPU measurement')
    parser.add_argument('--only', choices=('prediction', 'node', 'streams'), help='one section only')
    parser.add_argument('--baseline', help='git revision whose package section 3 also runs, interleaved')
    parser.add_argument('--worker', choices=sorted(STREAMS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(stream_figures(args.worker)))
        return 0
    if args.only in (None, 'prediction'):
        kernel, shell, hold_steps, release_steps, trend_steps = prediction_figures(args.repeats)
        print(f'one prediction ({hold_steps} hold + {release_steps} release steps, to rest or the horizon, + '
              f'{trend_steps} trend steps), compiled: '
              f'median {np.median(kernel):.0f} µs, p99 {np.percentile(kernel, 99):.0f} µs; '
              f'its messages as CDR (2 Path, summary, MarkerArray): median {np.median(shell):.0f} µs, '
              f'p99 {np.percentile(shell, 99):.0f} µs', flush=True)
    if args.only in (None, 'node'):
        import rclpy
        rclpy.init()
        try:
            print(f'model_node CPU, % of one core ({args.cpu_window:g} s each), 200 Hz x2: at rest | pushed at '
                  f'{INPUT_RATE_HZ:g} Hz per handle (look-ahead messages received)', flush=True)
            for period, label in ((0.0, 'horizon off       '), (0.05, 'horizon at 20 Hz  ')):
                idle, pushed, looks = node_cpu(period, args.cpu_window)
                print(f'  {label} {idle:5.1f} % | {pushed:5.1f} % ({looks} in {args.cpu_window:g} s)', flush=True)
        finally:
            rclpy.try_shutdown()
    if args.only in (None, 'streams'):
        print_streams(args.baseline)
    return 0


if __name__ == '__main__':
    sys.exit(main())
