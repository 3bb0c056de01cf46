"""Soak of the look-ahead at its most expensive accepted settings, figures printed, never asserted.

model_node runs as its own process (EventsExecutor) at 1 kHz × 1 substep with the longest and finest
look-ahead the budgets accept: horizon_s 10, horizon_dt 0.05 (200 poses, MAX_PATH_POSES), horizon_step
0.0125 and horizon_trend_s 10 every 0.05 s, i.e. (2·10 + 10)/0.0125 = 2,400 model steps a prediction,
48,000 a second (STEP_BUDGET 50,000). This process pushes both handles at 100 Hz with a force that
changes every second (walk, coast, brake, turn: the stop path and so the message sizes change from one
prediction to the next). Every ``--every`` s: model_node's RSS (MiB, /proc), its CPU (% of one core)
and the ticks and skipped periods from its /diagnostics; at the end RSS at start and end, the slope
(MiB/min, least squares over the run after the first sample), the look-ahead messages received.

Finer settings (horizon_dt 0.001, horizon_step 0.001: 600,000 steps/s) are refused at
start now; before, they grew the RSS by 1.5 MB/s and skipped 40 % of the periods.

Run: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=<yours> python bench/bench_horizon_soak.py --seconds 60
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
EXTREME = {'rate_hz': 1000.0, 'substeps': 1, 'horizon_period': 0.05, 'horizon_s': 10.0, 'horizon_dt': 0.05,
           'horizon_step': 0.0125, 'horizon_trend_s': 10.0}
PUSHES = ([0.0, 4.0, -20.0, 0.0, 0.0, 0.0], [0.0, 0.0, -20.0, 0.0, 0.0, 0.0], [0.0, -6.0, -20.0, 0.0, 0.0, 0.0],
          [2.0, 5.0, -25.0, 0.0, 0.0, 0.3])
"""N, N·m per handle (frame 1): walk, coast, brake, turn; one a second, in turn."""


def rss_mib(pid: int) -> float:
    """Resident set size of process ``pid``, MiB (Linux /proc)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return float('nan')


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux /proc)."""
    import os
    fields = Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0, help='s of soak after start-up')
    parser.add_argument('--every', type=float, default=5.0, help='s between samples')
    args = parser.parse_args(argv)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray

    from walker_dynamics.interface.messages import (
        DIAGNOSTICS_TOPIC, LOOKAHEAD_TOPIC, ODOMETRY_TOPIC, WRENCH_TOPICS, array_to_wrench)
    rclpy.init()
    command = [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', '--params-file', str(CONFIG),
               *(arg for name, value in EXTREME.items() for arg in ('-p', f'{name}:={value}'))]
    process = processes.start(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    node = rclpy.create_node('bench_horizon_soak')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    seen = {'looks': 0, 'ticks': 0, 'skipped': 0}
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Float64MultiArray, LOOKAHEAD_TOPIC, lambda _: seen.__setitem__('looks', seen['looks'] + 1),
                             reliable)

    def on_diagnostics(array: DiagnosticArray) -> None:
        for status in array.status:
            if status.name.endswith('dynamics'):
                values = {kv.key: kv.value for kv in status.values}
                seen['ticks'], seen['skipped'] = int(values['ticks']), int(values['skipped_periods'])
    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics, reliable)
    pubs = [node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data) for h in ('left', 'right')]
    started = time.monotonic()

    def publish() -> None:
        push = PUSHES[int(time.monotonic() - started) % len(PUSHES)]
        stamp = node.get_clock().now().nanoseconds * 1e-9
        for pub in pubs:
            pub.publish(array_to_wrench(push, stamp, 'load_cell'))
    node.create_timer(0.01, publish)

    def spin(seconds: float, predicate=lambda: False) -> bool:
        deadline = time.monotonic() + seconds
        while not predicate() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        return predicate()
    try:
        if not spin(60.0, lambda: node.count_publishers(ODOMETRY_TOPIC) > 0 and pubs[0].get_subscription_count() > 0):
            print('model_node did not come up (settings refused?)', file=sys.stderr)
            return 1
        spin(3.0)
        print(f'model_node {" ".join(f"{k}:={v:g}" for k, v in EXTREME.items())}, pushed at 100 Hz per handle')
        print('   t s   RSS MiB   CPU %   ticks   skipped   look-aheads')
        samples, cpu, at = [], cpu_seconds(process.pid), time.monotonic()
        t0 = at
        while time.monotonic() - t0 < args.seconds + 1e-9:
            spin(args.every)
            now, cpu_now = time.monotonic(), cpu_seconds(process.pid)
            rss = rss_mib(process.pid)
            samples.append((now - t0, rss))
            print(f'{now - t0:6.1f}   {rss:7.1f}   {100.0 * (cpu_now - cpu) / (now - at):5.1f}   {seen["ticks"]:6d}'
                  f'   {seen["skipped"]:7d}   {seen["looks"]:6d}', flush=True)
            cpu, at = cpu_now, now
        t, rss = np.array(samples).T
        slope = np.polyfit(t, rss, 1)[0] * 60.0 if len(t) > 1 else float('nan')
        share = seen['skipped'] / max(seen['ticks'] + seen['skipped'], 1)
        print(f'RSS {rss[0]:.1f} MiB at {t[0]:.0f} s -> {rss[-1]:.1f} MiB at {t[-1]:.0f} s '
              f'({slope:+.2f} MiB/min); skipped periods {100.0 * share:.1f} % of all; '
              f'{seen["looks"]} look-aheads ({seen["looks"] / (t[-1] + args.every):.1f} /s)')
        return 0
    finally:
        executor.shutdown()
        node.destroy_node()
        processes.stop(process)
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
