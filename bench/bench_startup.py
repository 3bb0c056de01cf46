"""Start-up of the executables with the compiled kernels: ``--help``, model_node to its first published tick,
``offline`` on a short bag, each with the kernel cache warm and with an empty one (a fresh
WALKER_DYNAMICS_CACHE, so the kernels compile), whole processes, best of ``--repeat``.

    python bench/bench_startup.py [--repeat 3]

Needs ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of its own (the probe and the node
meet on the graph). The issue's target: warm start to the first published tick ≤ 2 s.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from nav_msgs.msg import Odometry

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from walker_dynamics.nodes.messages import ODOMETRY_TOPIC  # noqa: E402

TARGET = 2.0


def first_tick(node, env: dict[str, str], timeout: float = 120.0) -> float:
    """s from starting model_node (a new process) until the probe receives its first odometry."""
    received = []
    subscription = node.create_subscription(Odometry, ODOMETRY_TOPIC, received.append, 10)
    started = time.perf_counter()
    process = subprocess.Popen([sys.executable, '-m', 'walker_dynamics.nodes.model_node'], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while not received and time.perf_counter() - started < timeout:
            rclpy.spin_once(node, timeout_sec=0.01)
        return time.perf_counter() - started if received else float('nan')
    finally:
        process.terminate()
        process.wait(10)
        node.destroy_subscription(subscription)


def whole(command: list[str], env: dict[str, str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, env=env, check=True, capture_output=True)
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=3, help='runs of each, best kept (default 3)')
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node('startup_probe')
    bag = REPO / 'test' / 'data' / 'sample_bag'
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        warm = dict(os.environ)
        whole([sys.executable, '-m', 'walker_dynamics.tools.offline', str(bag), '--out', f'{tmp}/o', '--no-plots',
               '--quiet', '--overwrite'], warm)                 # the cache is warm from here on

        def cold(k: int) -> dict[str, str]:
            return {**os.environ, 'WALKER_DYNAMICS_CACHE': f'{tmp}/cache{k}'}

        for label, run in (
                ('model_node --help', lambda env: whole([sys.executable, '-m', 'walker_dynamics.nodes.model_node',
                                                         '--help'], env)),
                ('model_node to its first tick', lambda env: first_tick(node, env)),
                ('offline, sample bag (16 s), no plots', lambda env: whole(
                    [sys.executable, '-m', 'walker_dynamics.tools.offline', str(bag), '--out', f'{tmp}/o', '--no-plots',
                     '--quiet', '--overwrite'], env))):
            warm_times = [run(warm) for _ in range(args.repeat)]
            cold_times = [run(cold(len(rows) * 100 + k)) for k in range(min(args.repeat, 2))]
            rows.append((label, min(warm_times), min(cold_times)))
    node.destroy_node()
    rclpy.shutdown()
    print('start-up, whole processes (best of runs): warm kernel cache / empty cache')
    for label, warm_s, cold_s in rows:
        print(f'  {label:38s} {warm_s:6.2f} s warm  {cold_s:6.1f} s cold')
    tick = rows[1][1]
    print(f'warm start to the first published tick {tick:.2f} s (target <= {TARGET:g} s: '
          f'{"met" if tick <= TARGET else "not met"})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
