"""Benchmark of the look-ahead, figures printed, never asserted (≤ ~30 s).

1. One prediction (``engine.lookahead.Predictor.predict``: hold and release roll-outs, 2 s at 5 ms,
   i.e. 400 steps each, plus the trend roll-out of the wrenches' recent rate, 60 steps) from a walker
   rolling at walking pace under a forward push that varies, compiled; then its four messages as CDR
   bytes (two nav_msgs/Path, the summary, the MarkerArray: nodes/lookahead_messages.py), as model_node
   publishes them. Target ≤ 1 ms a prediction.
2. model_node CPU (% of one core, from /proc, as bench/bench_node.py measures it) at 200 Hz × 2
   substeps with the look-ahead at 20 Hz (horizon_period 0.05) and with it off (0), in the same run:
   without input (at rest) and with both handles pushing forward at 100 Hz (rolling: full roll-outs).
   Target ≤ 10 % of a core in total.

Run: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=<yours> python bench/bench_lookahead.py
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from walker_dynamics import processes

REPO = Path(__file__).absolute().parent.parent
CONFIG = REPO / 'config' / 'walker.yaml'
WALK = [0.0, 4.0, -20.0, 0.0, 0.0, 0.0]
"""N: a forward push per handle (frame 1), the walker rolls at about 1 m/s after 2 s."""
INPUT_RATE_HZ = 100.0


def prediction_figures(repeats: int) -> tuple[list[float], list[float], int, int]:
    """(µs per prediction, µs per translation into messages, hold steps, release steps, trend steps)."""
    from walker_dynamics.engine.lookahead import HorizonConfig, Predictor
    from walker_dynamics.model import WalkerModel, WalkerParams
    from walker_dynamics.nodes.lookahead_messages import LookaheadEncoder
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

    from walker_dynamics.nodes.messages import LOOKAHEAD_TOPIC, ODOMETRY_TOPIC, WRENCH_TOPICS, array_to_wrench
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=300, help='predictions timed')
    parser.add_argument('--cpu-window', type=float, default=3.0, help='s per CPU measurement')
    args = parser.parse_args(argv)
    kernel, shell, hold_steps, release_steps, trend_steps = prediction_figures(args.repeats)
    print(f'one prediction ({hold_steps} hold + {release_steps} release steps, to rest or the horizon, + '
          f'{trend_steps} trend steps), compiled: '
          f'median {np.median(kernel):.0f} µs, p99 {np.percentile(kernel, 99):.0f} µs; '
          f'its messages as CDR (2 Path, summary, MarkerArray): median {np.median(shell):.0f} µs, '
          f'p99 {np.percentile(shell, 99):.0f} µs', flush=True)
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
    return 0


if __name__ == '__main__':
    sys.exit(main())
