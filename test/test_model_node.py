"""model_node on a real rclpy graph: the colcon-installed executable (what ``ros2 run`` starts) with
config/walker.yaml, driven by a probe node that publishes handle wrenches and records every output."""
from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8
from std_srvs.srv import Trigger

from ros_fixtures import REPO, colcon_install, running, spin_until  # noqa: F401 (fixture)
from walker_dynamics.engine import HANDLES, ModelRunner, RunnerConfig
from walker_dynamics.interface.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, NORMAL_FORCES_TOPIC,
    ODOMETRY_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS, array_to_wrench, seconds_to_stamp,
    slip_mode_byte, stamp_to_seconds)
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.model.frames import odometry_from_state

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.usefixtures('compiled_kernels')]

CONFIG = REPO / 'config' / 'walker.yaml'
PARAMS = WalkerParams.from_yaml(CONFIG)
RATE_HZ = 200.0
STAMPED_OUTPUTS = {ODOMETRY_TOPIC: Odometry, CASTER_JOINT_TOPIC: JointState,
                   NORMAL_FORCES_TOPIC: Vector3Stamped, CONSTRAINT_FORCES_TOPIC: Vector3Stamped}
PUSH_RATE_HZ = 100.0
FORWARD = np.array([0.0, 12.0, 0.0, 0.0, 0.0, 0.0])


class Probe:
    """A test node: publishes wrenches (and /clock), records the outputs, calls ~/reset."""

    def __init__(self, name: str):
        self.node = rclpy.create_node(name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.wrench_pubs = {h: self.node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data)
                            for h in HANDLES}
        self.clock_pub = self.node.create_publisher(Clock, '/clock', 10)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.received: dict[str, list] = {}
        for topic, msg_type in [*STAMPED_OUTPUTS.items(), (SLIP_MODE_TOPIC, UInt8),
                                (DIAGNOSTICS_TOPIC, DiagnosticArray)]:
            self.received[topic] = []
            self.node.create_subscription(msg_type, topic, self.received[topic].append, reliable)
        self.reset_client = self.node.create_client(Trigger, '/model_node/reset')

    def clear(self) -> None:
        for messages in self.received.values():
            messages.clear()

    @property
    def odometry(self) -> list[Odometry]:
        return self.received[ODOMETRY_TOPIC]

    def spin_until(self, predicate, timeout: float) -> bool:
        return spin_until(self.node, predicate, timeout, self.executor)

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def publish(self, left, right, stamp_s: float | None = None) -> None:
        stamp = self.now() if stamp_s is None else stamp_s
        for handle, wrench in zip(HANDLES, (left, right)):
            self.wrench_pubs[handle].publish(array_to_wrench(wrench, stamp, f'{handle}_load_cell'))

    def push(self, left, right, seconds: float) -> None:
        """Publish the pair at PUSH_RATE_HZ for ``seconds`` while recording outputs."""
        for _ in range(int(seconds * PUSH_RATE_HZ)):
            self.publish(left, right)
            self.spin_for(1.0 / PUSH_RATE_HZ)

    def now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def reset(self) -> Trigger.Response:
        """Call ~/reset, then drop what was still in flight from before it."""
        assert self.reset_client.wait_for_service(timeout_sec=10.0)
        future = self.reset_client.call_async(Trigger.Request())
        assert self.spin_until(future.done, 10.0)
        self.spin_for(0.1)
        self.clear()
        return future.result()

    def wait_for_outputs(self, count: int = 5) -> None:
        assert self.spin_until(lambda: len(self.odometry) >= count, 20.0), 'model_node publishes nothing'

    def destroy(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def pose(msg: Odometry) -> tuple[float, float, float]:
    """(x, y, yaw) of an odometry message."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return p.x, p.y, 2.0 * math.atan2(q.z, q.w)


def all_finite(probe: Probe) -> bool:
    """No NaN/Inf in any number received on the model's outputs."""
    numbers = []
    for msg in probe.received[ODOMETRY_TOPIC]:
        numbers += [*msg.pose.covariance, *msg.twist.covariance, *pose(msg)]
        t = msg.twist.twist
        numbers += [t.linear.x, t.linear.y, t.angular.z]
    for msg in probe.received[CASTER_JOINT_TOPIC]:
        numbers += [*msg.position, *msg.velocity]
    for topic in (NORMAL_FORCES_TOPIC, CONSTRAINT_FORCES_TOPIC):
        numbers += [v for msg in probe.received[topic] for v in (msg.vector.x, msg.vector.y, msg.vector.z)]
    return bool(numbers) and all(math.isfinite(v) for v in numbers)


def diagnostic_value(array: DiagnosticArray, status_suffix: str, key: str) -> str:
    status = next(s for s in array.status if s.name.endswith(status_suffix))
    return next(kv.value for kv in status.values if kv.key == key)


def offline_runner(**config) -> ModelRunner:
    """The same runner the node uses, on the same parameters (the shipped YAML)."""
    return ModelRunner(WalkerModel(PARAMS), RunnerConfig(**config))


@pytest.fixture
def rclpy_context():
    rclpy.init()
    try:
        yield
    finally:
        rclpy.try_shutdown()


@pytest.fixture(scope='class')
def live_node(colcon_install, tmp_path_factory):  # noqa: F811 (fixture)
    """The installed model_node with the shipped YAML, and a probe that sees its first outputs."""
    rclpy.init()
    log = tmp_path_factory.mktemp('model_node') / 'model_node.log'
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG)]
    probe = None
    try:
        with running(command, colcon_install.env, log) as process:
            probe = Probe('model_node_probe')
            probe.wait_for_outputs()
            yield probe, process
    finally:
        if probe is not None:
            probe.destroy()
        rclpy.try_shutdown()


class TestLiveNode:
    """One model_node process, reset between the scenarios."""

    def test_all_topics_share_each_tick_stamp_at_rate_hz(self, live_node):
        probe, _ = live_node
        rates = []
        for _ in range(5):  # up to five 1.5-s windows: other load on the machine may starve some
            probe.clear()
            probe.spin_for(1.5)
            stamps = {topic: [stamp_to_seconds(m.header.stamp) for m in probe.received[topic]]
                      for topic in STAMPED_OUTPUTS}
            odom = stamps[ODOMETRY_TOPIC]
            assert len(odom) > 100
            inner = set(odom[5:-5])
            for topic, topic_stamps in stamps.items():  # keep-last 10 may drop a few if the probe lags
                assert len(inner & set(topic_stamps)) >= 0.95 * len(inner), f'{topic}: other stamps'
            assert abs(len(probe.received[SLIP_MODE_TOPIC]) - len(odom)) <= 5
            nanoseconds = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in probe.odometry]
            periods = np.diff(nanoseconds) * RATE_HZ * 1e-9
            np.testing.assert_allclose(periods, np.round(periods), atol=1e-3)  # on the 1/rate_hz grid
            rates.append((len(odom) - 1) / (odom[-1] - odom[0]))
            if rates[-1] == pytest.approx(RATE_HZ, rel=0.05):
                break
        assert rates[-1] == pytest.approx(RATE_HZ, rel=0.05), rates
        assert probe.odometry[-1].header.frame_id == 'odom'
        assert probe.odometry[-1].child_frame_id == 'base_link'
        assert list(probe.received[CASTER_JOINT_TOPIC][-1].name) == ['caster_swivel']

    def test_forward_push_moves_along_odom_x(self, live_node):
        probe, _ = live_node
        probe.reset()
        probe.push(FORWARD, FORWARD, 0.6)
        last = probe.odometry[-1]
        x, y, yaw = pose(last)
        assert x > 0.02
        assert last.twist.twist.linear.x > 0.05
        assert abs(y) < 0.05 * x and abs(yaw) < 0.05
        assert all_finite(probe)

    def test_more_push_on_the_right_handle_turns_left(self, live_node):
        probe, _ = live_node
        left = np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0])
        right = np.array([0.0, 16.0, 0.0, 0.0, 0.0, 0.0])
        offline = offline_runner()
        offline.tick(0.0)
        offline.on_wrench('left', 0.0, left)
        offline.on_wrench('right', 0.0, right)
        for k in range(1, 121):
            offline.on_wrench('left', k / 200, left)
            offline.on_wrench('right', k / 200, right)
            expected_yaw = odometry_from_state(offline.tick(k / 200)[-1].state.q, offline.state.qd)[2]
        assert expected_yaw > 0.0, 'the model itself should turn left'
        probe.reset()
        probe.push(left, right, 0.6)
        x, _, yaw = pose(probe.odometry[-1])
        assert x > 0.0 and yaw > 0.01
        assert probe.odometry[-1].twist.twist.angular.z > 0.0

    @pytest.mark.parametrize('left, right, bit', [
        # a sideways shove on both handles (+x, to the right) tips the tall walker: the left wheel lifts
        ([40.0, 0.0, 0.0, 0.0, 0.0, 0.0], [40.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0b100),
        # twisting the handles (pull left, push right) spins it faster than the rear tyres can hold
        ([0.0, -60.0, 0.0, 0.0, 0.0, 0.0], [0.0, 60.0, 0.0, 0.0, 0.0, 0.0], 0b001),
    ], ids=['lateral-shove-lifts', 'twist-slides-rear'])
    def test_shoves_set_the_slip_mode_bit_the_model_predicts(self, live_node, left, right, bit):
        offline = offline_runner()
        offline.tick(0.0)
        predicted = set()
        for k in range(1, 61):
            offline.on_wrench('left', k / 200, left)
            offline.on_wrench('right', k / 200, right)
            predicted.add(slip_mode_byte(offline.tick(k / 200)[-1].state))
        assert any(mode & bit for mode in predicted), predicted
        probe, _ = live_node
        probe.reset()
        probe.push(np.zeros(6), np.zeros(6), 0.2)
        assert {m.data for m in probe.received[SLIP_MODE_TOPIC]} == {0}
        probe.clear()
        probe.push(np.array(left), np.array(right), 0.4)
        modes = {m.data for m in probe.received[SLIP_MODE_TOPIC]}
        assert any(mode & bit for mode in modes), modes
        assert all_finite(probe)

    def test_nan_wrench_is_dropped_counted_and_nothing_nan_is_published(self, live_node):
        probe, _ = live_node
        probe.reset()
        nan = np.full(6, math.nan)
        for _ in range(20):
            probe.publish(nan, FORWARD)
            probe.spin_for(0.01)

        def counted() -> bool:
            arrays = probe.received[DIAGNOSTICS_TOPIC]
            return bool(arrays) and int(diagnostic_value(arrays[-1], 'left handle wrench',
                                                         'dropped_non_finite')) >= 15
        assert probe.spin_until(counted, 5.0)
        assert all_finite(probe)
        assert int(diagnostic_value(probe.received[DIAGNOSTICS_TOPIC][-1], 'right handle wrench',
                                    'dropped_non_finite')) == 0

    def test_reset_returns_the_pose_to_zero(self, live_node):
        """Hands off after a push, then ~/reset: the walker is back at rest at the origin (judged by the
        newest ticks by stamp: on a loaded machine ticks from before the reset may still be in flight)."""
        probe, _ = live_node
        probe.push(FORWARD, FORWARD, 0.3)
        assert pose(probe.odometry[-1])[0] > 0.0
        hands_off = np.zeros(6)
        probe.push(hands_off, hands_off, 0.1)
        response = probe.reset()
        assert response.success
        probe.push(hands_off, hands_off, 0.3)
        probe.wait_for_outputs(3)
        newest = sorted(probe.odometry, key=lambda m: stamp_to_seconds(m.header.stamp))[-3:]
        for msg in newest:
            assert pose(msg) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
            assert msg.twist.twist.linear.x == pytest.approx(0.0, abs=1e-9)

    def test_stale_handle_is_an_error_on_diagnostics(self, live_node):
        probe, process = live_node
        probe.clear()
        probe.spin_for(1.5)
        status = next(s for s in probe.received[DIAGNOSTICS_TOPIC][-1].status
                      if s.name.endswith('left handle wrench'))
        assert status.level == status.ERROR
        assert process.poll() is None


def test_outputs_equal_the_core_steps_under_sim_time(colcon_install, tmp_path, rclpy_context):  # noqa: F811
    """/clock drives the node tick by tick: its odometry equals the runner's (the core's steps), and a
    clock jumping back resets the model with a warning."""
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG),
               '-p', 'use_sim_time:=true', '-p', 'input_timeout:=10.0']
    start, period = 100.0, 1.0 / RATE_HZ
    with running(command, colcon_install.env, tmp_path / 'model_node.log'):
        probe = Probe('sim_time_probe')
        try:
            assert probe.spin_until(lambda: (probe.node.count_subscribers('/clock') > 0
                                             and probe.wrench_pubs['left'].get_subscription_count() > 0), 20.0)
            for _ in range(5):  # repeated: the first messages after discovery may be lost (best effort)
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start)))
                probe.publish(FORWARD, FORWARD, start)
                probe.spin_for(0.1)
            ticks = 40
            for k in range(1, ticks + 1):
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start + k * period)))
                assert probe.spin_until(lambda: len(probe.odometry) >= k, 10.0), f'no tick {k}'
            ticked = list(probe.odometry)
            normal = {stamp_to_seconds(m.header.stamp): m.vector for m in probe.received[NORMAL_FORCES_TOPIC]}
            caster = {stamp_to_seconds(m.header.stamp): m for m in probe.received[CASTER_JOINT_TOPIC]}
            probe.clear()
            for _ in range(3):  # the bag loops: back to the start, then on
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start)))
                probe.spin_for(0.1)
            for k in range(1, 4):  # the first tick after the jump resets, the next ones publish
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start + k * period)))
                probe.spin_for(0.1)
            assert probe.spin_until(lambda: len(probe.odometry) >= 1, 10.0), 'no tick after the jump'
        finally:
            probe.destroy()
    assert start < stamp_to_seconds(probe.odometry[0].header.stamp) <= start + 3 * period + 1e-9
    assert pose(probe.odometry[0]) == (0.0, 0.0, 0.0)
    assert 'clock jumped back' in (tmp_path / 'model_node.log').read_text(encoding='utf-8')
    got = {round((stamp_to_seconds(m.header.stamp) - start) / period): m for m in ticked}
    assert sorted(got) == list(range(1, ticks + 1))
    offline = offline_runner(input_timeout=10.0)
    offline.tick(start)
    offline.on_wrench('left', start, FORWARD)
    offline.on_wrench('right', start, FORWARD)
    for k in range(1, ticks + 1):
        result, = offline.tick(start + k * period)
        msg = got[k]
        assert stamp_to_seconds(msg.header.stamp) == pytest.approx(result.stamp, abs=1e-9)
        x, y, yaw, v_forward, v_left, yaw_rate = odometry_from_state(result.state.q, result.state.qd)
        t = msg.twist.twist
        assert (*pose(msg), t.linear.x, t.linear.y, t.angular.z) == pytest.approx(
            (x, y, yaw, v_forward, v_left, yaw_rate), rel=1e-12, abs=1e-12)
        stamp = stamp_to_seconds(msg.header.stamp)
        if stamp in normal:  # keep-last 10: the probe may have missed one under load
            assert (normal[stamp].x, normal[stamp].y, normal[stamp].z) == tuple(result.state.normal_forces)
        if stamp in caster:
            assert (caster[stamp].position[0], caster[stamp].velocity[0]) == (result.state.q[3], result.state.qd[3])
    assert x > 0.0


@pytest.mark.parametrize('line, name', [('m1: 9.0 ', 'm1: -9.0'), ('rate_hz: 200.0', 'rate_hz: 5000.0'),
                                        ('substeps: 2 ', 'substeps: 0 ')])
def test_invalid_yaml_exits_non_zero_naming_the_parameter(colcon_install, tmp_path, line, name):  # noqa: F811
    bad = tmp_path / 'walker.yaml'
    text = CONFIG.read_text(encoding='utf-8')
    assert line in text
    bad.write_text(text.replace(line, name), encoding='utf-8')
    done = subprocess.run([str(colcon_install.executable('model_node')), '--ros-args', '--params-file',
                           str(bad)], env=colcon_install.env, capture_output=True, text=True, timeout=60)
    output = done.stdout + done.stderr
    assert done.returncode != 0
    parameter = name.split(':')[0]
    expected = f"'model.{parameter}'" if parameter == 'm1' else f"'{parameter}'"
    assert expected in output
    assert 'Traceback' not in output
    assert len([ln for ln in output.splitlines() if 'invalid parameter' in ln]) == 1


def test_runs_out_of_the_box_on_the_installed_walker_yaml(colcon_install, tmp_path, rclpy_context):  # noqa: F811
    """``ros2 run walker_dynamics model_node`` with no parameters at all: the installed config/walker.yaml
    gives the defaults (named in the log), and the node publishes odometry that moves under a push."""
    log = tmp_path / 'model_node.log'
    with running([str(colcon_install.executable('model_node'))], colcon_install.env, log) as process:
        probe = Probe('out_of_the_box_probe')
        try:
            probe.wait_for_outputs()
            probe.push(FORWARD, FORWARD, 0.5)
            assert pose(probe.odometry[-1])[0] > 0.01
            assert process.poll() is None
        finally:
            probe.destroy()
    installed = colcon_install.prefix / 'share' / 'walker_dynamics' / 'config' / 'walker.yaml'
    assert f'no model.* parameters given: defaults from {installed}' in log.read_text(encoding='utf-8')


def test_an_invalid_node_parameter_without_a_params_file_is_named(colcon_install):  # noqa: F811
    done = subprocess.run([str(colcon_install.executable('model_node')), '--ros-args', '-p', 'rate_hz:=-5'],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60)
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    fatal = [line for line in output.splitlines() if '[FATAL]' in line]
    assert len(fatal) == 1 and "invalid parameter 'rate_hz'" in fatal[0], output
    assert 'model.m1' not in output and 'Traceback' not in output


@pytest.mark.parametrize('setting', ['input_qos_depth:=2147483648', 'input_qos_depth:=4294967296',
                                     'output_qos_depth:=100000000000'])
def test_a_queue_depth_past_what_rmw_takes_is_named_not_a_bare_activate_failed(colcon_install, setting):  # noqa: F811
    """Fault: these gave "activate failed" (input) or "configure failed" (output) and nothing more."""
    done = subprocess.run([str(colcon_install.executable('model_node')), '--ros-args', '-p', setting],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60)
    output = done.stdout + done.stderr
    name = setting.split(':=')[0]
    assert done.returncode == 2, output
    fatal = [line for line in output.splitlines() if '[FATAL]' in line]
    assert len(fatal) == 1 and f"invalid parameter '{name}'" in fatal[0] and '2147483647' in fatal[0], output
    assert 'Traceback' not in output


def test_help_lists_every_parameter_with_its_default_and_unit(colcon_install):  # noqa: F811
    from walker_dynamics.interface.model_parameters import PARAMETERS
    done = subprocess.run([str(colcon_install.executable('model_node')), '--help'],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    lines = {line.split()[0]: line for line in done.stdout.splitlines() if line.startswith('  ')}
    for param in PARAMETERS.values():
        assert param.name in lines, param.name
        assert '(default: ' in lines[param.name]
    assert lines['rate_hz'].startswith('  rate_hz') and 'Hz' in lines['rate_hz']
    assert lines['rate_hz'].endswith(f'(default: {RunnerConfig().rate_hz!r})')
    assert ' kg, ' in lines['model.m1'] and lines['model.m1'].endswith(f'(default: {PARAMS.m1!r})')
    assert 'N·m·s/rad' in lines['model.k'] and lines['model.k'].endswith(f'(default: {PARAMS.k!r})')


def test_a_prediction_more_than_two_periods_old_is_marked_stale(tmp_path, rclpy_context):  # noqa: F811
    """/clock drives the node tick by tick, each prediction done before the next tick: no slip mode
    carries bit 5. Then the clock jumps 1 s ahead: the ticks of the catch-up carry the last
    prediction's bits, started more than 2 horizon periods before them, with bit 5 (stale) until a
    newer prediction is published; /diagnostics counts those ticks and the look-ahead periods skipped."""
    import os
    import sys
    from walker_dynamics.model.contacts import PREDICTION_STALE_BIT
    command = [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', '--params-file', str(CONFIG),
               '-p', 'use_sim_time:=true', '-p', 'input_timeout:=10.0', '-p', 'diagnostics_period:=0.1']
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))
    start, period = 100.0, 1.0 / RATE_HZ
    with running(command, env, tmp_path / 'model_node.log'):
        probe = Probe('stale_probe')
        try:
            assert probe.spin_until(lambda: (probe.node.count_subscribers('/clock') > 0
                                             and probe.wrench_pubs['left'].get_subscription_count() > 0), 60.0)
            for _ in range(5):
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start)))
                probe.publish(FORWARD, FORWARD, start)
                probe.spin_for(0.1)
            for k in range(1, 61):
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(start + k * period)))
                assert probe.spin_until(lambda: len(probe.odometry) >= k, 10.0), f'no tick {k}'
                probe.spin_for(0.02)                  # the prediction is done before the next tick
            before = [m.data for m in probe.received[SLIP_MODE_TOPIC]]
            probe.clear()
            jumped = start + 60 * period + 1.0
            for k in range(0, 40):
                probe.clock_pub.publish(Clock(clock=seconds_to_stamp(jumped + k * period)))
                probe.spin_for(0.02)
            probe.spin_for(0.2)
        finally:
            probe.destroy()
    after = [m.data for m in probe.received[SLIP_MODE_TOPIC]]
    assert len(before) == 60 and not any(bits & PREDICTION_STALE_BIT for bits in before)
    assert any(bits & PREDICTION_STALE_BIT for bits in after)
    assert not after[-1] & PREDICTION_STALE_BIT              # a fresh prediction since
    dynamics = {v.key: v.value for m in probe.received[DIAGNOSTICS_TOPIC] for s in m.status
                if s.name.endswith('dynamics') for v in s.values}
    assert int(dynamics['stale_prediction_ticks']) >= 1 and int(dynamics['predictions_skipped']) >= 19
