"""Benchmark of model_node against the floor of rclpy on this machine, in one run (≤ ~30 s).

1. Latency: a probe publishes both handle wrenches at 1 kHz; at a random moment it switches to a
   forward push and times, on one monotonic clock, the first publish of the push to the arrival of
   the first odometry that moved (the tick that used it); then zero wrench, ``~/reset``, next trial.
   The floor is a plain rclpy echo node (wrench in, Odometry out at once, same QoS) in the same run.
2. Rate: model_node at several ``rate_hz`` with 1 kHz input; a tick that overran shows as a gap of
   two or more periods between consecutive odometry stamps. The floor is a plain rclpy timer at the
   same rate publishing one Odometry per tick.
3. CPU: model_node's CPU time (% of one core, from /proc) at 200 Hz × 2 substeps without input and
   with both handles at 1 kHz, and its late ticks at 1000 Hz × 2, for each executor
   (``--executor events`` and ``single``), with the real model and with a no-op model step (the
   shell's own cost: rclpy, messages, runner bookkeeping).
4. Observer: model_node's CPU at 200 Hz × 2 with both handles at 1 kHz and wheel odometry at 50 Hz
   (``observer.odom_topic``, ``observer.adapt`` mu,m1) against the same without the observer (the odometry
   published all the same), alternately, ``--rounds`` times: the observer's share of today's node.

Run: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=<yours> python bench/bench_node.py
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from walker_dynamics import processes
from walker_dynamics.interface.messages import ODOMETRY_TOPIC

REPO = Path(__file__).absolute().parent.parent
CONFIG = REPO / 'config' / 'walker.yaml'
ECHO_TOPIC = '/bench/echo'
INPUT_RATE_HZ = 1000.0
PUSH = [0.0, 20.0, 0.0, 0.0, 0.0, 0.0]
ZERO = [0.0] * 6
WHEEL_ODOM_TOPIC = '/bench/wheel_odom'
WHEEL_ODOM_RATE_HZ = 50.0
OBSERVER_TARGET = 0.10


def run_floor_node(mode: str, rate_hz: float) -> None:
    """The plain rclpy floor, as its own process: 'echo' (wrench → Odometry) or 'timer' (Odometry at rate_hz)."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data

    rclpy.init()
    node = rclpy.create_node(f'bench_floor_{mode}')
    publisher = node.create_publisher(Odometry, ECHO_TOPIC, 10)

    def echo(msg: WrenchStamped) -> None:
        out = Odometry()
        out.header = msg.header
        out.twist.twist.linear.x = msg.wrench.force.y
        publisher.publish(out)

    def tick() -> None:
        out = Odometry()
        out.header.stamp = node.get_clock().now().to_msg()
        publisher.publish(out)

    if mode == 'echo':
        node.create_subscription(WrenchStamped, '/walker/left_handle/wrench', echo, qos_profile_sensor_data)
    else:
        node.create_timer(1.0 / rate_hz, tick)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


class Probe:
    """Publishes both wrenches at 1 kHz and watches an Odometry topic."""

    def __init__(self, odometry_topic: str, wheel_odometry: bool = False):
        import rclpy
        from geometry_msgs.msg import WrenchStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from std_srvs.srv import Trigger

        from walker_dynamics.interface.messages import WRENCH_TOPICS, array_to_wrench
        self._array_to_wrench, self._trigger = array_to_wrench, Trigger
        self.node = rclpy.create_node('bench_probe')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.pubs = [self.node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data)
                     for h in ('left', 'right')]
        self.node.create_subscription(Odometry, odometry_topic, self._on_odometry,
                                      QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self.node.create_timer(1.0 / INPUT_RATE_HZ, self._publish)
        if wheel_odometry:    # the walker at rest at the origin, as its wheel odometry says
            self.wheel = self.node.create_publisher(Odometry, WHEEL_ODOM_TOPIC, qos_profile_sensor_data)
            self.node.create_timer(1.0 / WHEEL_ODOM_RATE_HZ, self._publish_wheel_odometry)
        self.reset_client = self.node.create_client(Trigger, '/model_node/reset')
        self.wrench = ZERO
        self.publishing = True
        self.push_published_ns: int | None = None
        self.moved_ns: int | None = None
        self.stamps: list[int] = []

    def _publish(self) -> None:
        if not self.publishing:
            return
        if self.wrench is PUSH and self.push_published_ns is None:
            self.push_published_ns = time.perf_counter_ns()
        stamp = self.node.get_clock().now().nanoseconds * 1e-9
        for pub in self.pubs:
            pub.publish(self._array_to_wrench(self.wrench, stamp, 'load_cell'))

    def _publish_wheel_odometry(self) -> None:
        from nav_msgs.msg import Odometry
        msg = Odometry()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
        msg.pose.pose.orientation.w = 1.0
        for i in (0, 7, 35):
            msg.pose.covariance[i] = msg.twist.covariance[i] = 1e-4
        self.wheel.publish(msg)

    def _on_odometry(self, msg) -> None:
        self.stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        if self.push_published_ns is not None and self.moved_ns is None and msg.twist.twist.linear.x > 0.0:
            self.moved_ns = time.perf_counter_ns()

    def spin_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.001)
        return predicate()

    def reset_model(self) -> None:
        if not self.reset_client.wait_for_service(timeout_sec=10.0):
            raise RuntimeError('no ~/reset service')
        future = self.reset_client.call_async(self._trigger.Request())
        self.spin_until(future.done, 5.0)

    def latencies(self, trials: int, reset: bool) -> list[float]:
        """ms from the first push sample published to the first odometry that moved, per trial."""
        rng = random.Random(1)
        results = []
        for _ in range(trials):
            self.wrench, self.push_published_ns, self.moved_ns = ZERO, None, None
            if reset:
                self.reset_model()
            self.spin_until(lambda: False, rng.uniform(0.01, 0.02))
            self.wrench = PUSH
            if self.spin_until(lambda: self.moved_ns is not None, 2.0):
                results.append((self.moved_ns - self.push_published_ns) * 1e-6)
        self.wrench = ZERO
        return results

    def overrun_ticks(self, rate_hz: float, seconds: float) -> tuple[int, int]:
        """(ticks seen, ticks whose stamp followed the previous by ≥ 1.5 periods) over ``seconds``."""
        self.spin_until(lambda: len(self.stamps) > 10, 10.0)
        self.stamps.clear()
        self.spin_until(lambda: False, seconds)
        gaps = np.diff(self.stamps) * 1e-9 * rate_hz
        return len(self.stamps), int(np.count_nonzero(gaps >= 1.5))

    def destroy(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def launch(args: list[str]) -> subprocess.Popen:
    """``python args...`` as a child that dies with this benchmark, output discarded."""
    return processes.start([sys.executable, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def launch_model_node(rate_hz: float, substeps: int, executor: str = 'events', noop: bool = False,
                      horizon_period: float | None = None, extra: tuple[str, ...] = ()) -> subprocess.Popen:
    """model_node as a child on ``executor``; ``noop``: its model step returns the state unchanged;
    ``horizon_period``: the look-ahead's (None: the YAML's, 20 Hz; 0: off); ``extra``: more ``-p`` arguments."""
    program = [__file__, '--noop-model-node'] if noop else ['-m', 'walker_dynamics.nodes.model_node']
    horizon = [] if horizon_period is None else ['-p', f'horizon_period:={horizon_period}']
    return launch([*program, '--executor', executor, '--ros-args', '--params-file', str(CONFIG),
                   '-p', f'rate_hz:={rate_hz}', '-p', f'substeps:={substeps}', '-p', 'input_timeout:=1.0', *horizon,
                   *extra])


def run_noop_model_node(argv: list[str]) -> int:
    """model_node whose ticks make no model step (the rules' period with 0 substeps, counted as its
    steps so that every period publishes): what the node costs around the model."""
    import types

    from walker_dynamics.engine import layout, rules, runner
    from walker_dynamics.nodes import model_node

    def period_without_steps(p, settings, memory, counts, state, used):
        idle = settings.copy()
        idle[layout.SUBSTEPS] = 0.0
        stamp, _, stale_left, stale_right = rules.period(p, idle, memory, counts, state, used)
        return stamp, int(settings[layout.SUBSTEPS]), stale_left, stale_right

    runner.rules = types.SimpleNamespace(**{**vars(rules), 'period': period_without_steps})
    return model_node.main(argv)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux /proc)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def cpu_percent(probe: 'Probe', pid: int, seconds: float, with_input: bool) -> float:
    """% of one core that ``pid`` used over ``seconds`` while the probe (not) publishes at 1 kHz."""
    probe.publishing = with_input
    probe.spin_until(lambda: False, 1.0)  # settle: discovery, first ticks, stale handles
    start_cpu, start = cpu_seconds(pid), time.monotonic()
    probe.spin_until(lambda: False, seconds)
    return 100.0 * (cpu_seconds(pid) - start_cpu) / (time.monotonic() - start)


def cpu_figures(executor: str, noop: bool, window: float, horizon_period: float | None) -> tuple[float, float, float]:
    """(CPU % at 200 Hz × 2 without input, CPU % with 2 × 1 kHz input, late-tick % at 1000 Hz × 2)."""
    process = launch_model_node(200.0, 2, executor, noop, horizon_period)
    idle, loaded = with_probe(process, ODOMETRY_TOPIC, lambda p: (
        cpu_percent(p, process.pid, window, with_input=False),
        cpu_percent(p, process.pid, window, with_input=True)))
    seen, late = with_probe(launch_model_node(1000.0, 2, executor, noop, horizon_period), ODOMETRY_TOPIC,
                            lambda p: p.overrun_ticks(1000.0, window))
    return idle, loaded, 100.0 * late / max(seen, 1)


def with_probe(process: subprocess.Popen, topic: str, work, needs_input: bool = True, wheel_odometry: bool = False):
    probe = Probe(topic, wheel_odometry)
    try:
        up = (lambda: probe.node.count_publishers(topic) > 0
              and (not needs_input or probe.pubs[0].get_subscription_count() > 0))
        if not probe.spin_until(up, 10.0):
            raise RuntimeError('the node under test did not come up')
        return work(probe)
    finally:
        probe.destroy()
        processes.stop(process)


def observer_section(args: argparse.Namespace) -> None:
    """model_node's CPU with both handles at 1 kHz and wheel odometry at 50 Hz, observer off / on, alternately."""
    observing = ('-p', f'observer.odom_topic:={WHEEL_ODOM_TOPIC}', '-p', 'observer.adapt:=mu,m1')
    figures: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for on in (False, True):
            process = launch_model_node(200.0, 2, 'events', horizon_period=args.horizon_period,
                                        extra=observing if on else ())
            figures[on].append(with_probe(process, ODOMETRY_TOPIC, lambda p: cpu_percent(
                p, process.pid, args.cpu_window, with_input=True), wheel_odometry=True))
    without, with_ = (float(np.median(figures[on])) for on in (False, True))
    share = (with_ - without) / without
    print(f'model_node CPU at 200 Hz x2, both handles at 1 kHz, wheel odometry at {WHEEL_ODOM_RATE_HZ:g} Hz '
          f'(median of {args.rounds}, alternately): without the observer {without:.1f} % '
          f'({", ".join(f"{v:.1f}" for v in figures[False])}), with it adapting mu, m1 {with_:.1f} % '
          f'({", ".join(f"{v:.1f}" for v in figures[True])}): +{share:.1%} (target <= {OBSERVER_TARGET:.0%}: '
          f'{"met" if share <= OBSERVER_TARGET else "NOT met"})')


def percentiles(values: list[float]) -> str:
    if not values:
        return 'no samples'
    p50, p99 = np.percentile(values, [50, 99])
    return f'p50 {p50:6.2f} ms  p99 {p99:6.2f} ms  (n={len(values)})'


def latency_section(args: argparse.Namespace) -> None:
    print(f'latency, wrench published -> odometry of the tick that used it, input {INPUT_RATE_HZ:g} Hz '
          'on both handles')
    floor = with_probe(launch([__file__, '--floor', 'echo']), ECHO_TOPIC,
                       lambda p: p.latencies(args.trials, reset=False))
    print(f'  floor: plain rclpy echo            {percentiles(floor)}')
    for rate_hz, substeps in ((200.0, 2), (1000.0, 1)):
        values = with_probe(launch_model_node(rate_hz, substeps), ODOMETRY_TOPIC,
                            lambda p: p.latencies(args.trials, reset=True))
        extra = np.percentile(values, 99) - np.percentile(floor, 99) if values and floor else float('nan')
        print(f'  model_node {rate_hz:6g} Hz x{substeps} substeps {percentiles(values)}  '
              f'p99 - floor p99 = {extra:+.2f} ms')


def rate_section(args: argparse.Namespace) -> None:
    print(f'rate held (1 kHz input, {args.window:g} s each): ticks seen, ticks after a gap of >= 1.5 periods')
    for rate_hz in args.rates:
        seen, late = with_probe(launch([__file__, '--floor', 'timer', '--floor-rate', str(rate_hz)]),
                                ECHO_TOPIC, lambda p, r=rate_hz: p.overrun_ticks(r, args.window),
                                needs_input=False)
        m_seen, m_late = with_probe(launch_model_node(rate_hz, args.substeps), ODOMETRY_TOPIC,
                                    lambda p, r=rate_hz: p.overrun_ticks(r, args.window))
        print(f'  {rate_hz:6g} Hz: floor timer {seen:5d} ticks {late:4d} late | model_node x{args.substeps} '
              f'{m_seen:5d} ticks {m_late:4d} late ({100.0 * m_late / max(m_seen, 1):.1f} %)')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--trials', type=int, default=100, help='latency trials per configuration')
    parser.add_argument('--window', type=float, default=1.0, help='s per rate measurement')
    parser.add_argument('--rates', type=float, nargs='+', default=[200.0, 500.0, 1000.0])
    parser.add_argument('--substeps', type=int, default=2, help='substeps in the rate sweep (YAML: 2)')
    parser.add_argument('--sections', nargs='+', choices=['latency', 'rate', 'cpu', 'observer'],
                        default=['latency', 'rate', 'cpu', 'observer'], help='what to measure (default: all)')
    parser.add_argument('--rounds', type=int, default=3, help='alternate rounds of the observer section')
    parser.add_argument('--cpu-window', type=float, default=3.0, help='s per CPU measurement')
    parser.add_argument('--horizon-period', type=float,
                        help="s, the look-ahead's period in the CPU section (default: the YAML's 0.05; 0: off)")
    parser.add_argument('--floor', choices=['echo', 'timer'], help=argparse.SUPPRESS)
    parser.add_argument('--floor-rate', type=float, default=1000.0, help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['--noop-model-node']:
        return run_noop_model_node(argv[1:])
    args = parser.parse_args(argv)
    if args.floor:
        run_floor_node(args.floor, args.floor_rate)
        return 0

    import rclpy
    rclpy.init()
    started = time.monotonic()
    try:
        if 'latency' in args.sections:
            latency_section(args)
        if 'rate' in args.sections:
            rate_section(args)
        if 'cpu' in args.sections:
            horizon = 'the YAML\'s' if args.horizon_period is None else f'{args.horizon_period:g} s'
            print(f'model_node CPU, % of one core ({args.cpu_window:g} s each), horizon_period {horizon}: 200 Hz x2 '
                  'without input | with both handles at 1 kHz | late ticks at 1000 Hz x2 (1 kHz input)')
            for noop in (False, True):
                for executor in ('events', 'single'):
                    idle, loaded, late = cpu_figures(executor, noop, args.cpu_window, args.horizon_period)
                    model = 'no-op model step' if noop else 'real model      '
                    print(f'  {model} {executor:6s}: {idle:5.1f} % | {loaded:5.1f} % | {late:5.1f} % late')
        if 'observer' in args.sections:
            observer_section(args)
    finally:
        rclpy.try_shutdown()
    print(f'total {time.monotonic() - started:.1f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
