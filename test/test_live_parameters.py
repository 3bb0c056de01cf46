"""Parameters changed at run time (``ros2 param set``, here the ~/set_parameters service): a live
one is applied from the next tick or sample on, logged and counted on /diagnostics; an invalid value
is refused with the reason and nothing changes; a read-only one is refused."""
from __future__ import annotations

import random
import string
from dataclasses import replace

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from std_msgs.msg import UInt8
from std_srvs.srv import Trigger

from graph_clients import NodeClient
from ros_fixtures import REPO, colcon_install, ros, running  # noqa: F401 (fixtures)
from walker_dynamics.engine import HANDLES, DropReason, ModelRunner, RunnerConfig
from walker_dynamics.interface.messages import DIAGNOSTICS_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS, array_to_wrench
from walker_dynamics.model import WalkerModel, WalkerParams, slip_mode_byte
from walker_dynamics.nodes.can_driver_node import CanDriverNode
from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
from walker_dynamics.scenario import Scenario

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures('compiled_kernels')]

CONFIG = REPO / 'config' / 'walker.yaml'
DRY_MU_N = WalkerParams.from_yaml(CONFIG).mu_n
WET_MU_N = yaml.safe_load((REPO / 'config' / 'wet_floor.yaml').read_text(encoding='utf-8'))[
    'model_node']['ros__parameters']['model']['mu_n']
SHOVE = np.array([6.0, 0.0, 0.0, 0.0, 0.0, 0.0])
"""N on each handle to the right: below tipping, beyond the wet floor's lateral grip, within the dry one's."""
REAR_SLIDING = 0b001


def test_model_runner_update_keeps_the_state_and_changes_the_outcome():
    params = WalkerParams.from_yaml(CONFIG)
    runner = ModelRunner(WalkerModel(params), RunnerConfig())
    runner.tick(0.0)

    def shove(ticks: range) -> set[int]:
        modes = set()
        for k in ticks:
            for handle in HANDLES:
                runner.on_wrench(handle, k / 200, SHOVE)
            modes.add(slip_mode_byte(runner.tick(k / 200)[-1].state))
        return modes
    assert not any(mode & REAR_SLIDING for mode in shove(range(1, 41)))
    before = runner.state
    runner.update(model=WalkerModel(replace(params, mu_n=WET_MU_N)))
    assert runner.state is before
    assert any(mode & REAR_SLIDING for mode in shove(range(41, 81)))
    runner.update(config=RunnerConfig(max_force=3.0))
    assert runner.on_wrench('left', 1.0, SHOVE) is DropReason.ABSURD


class ModelProbe:
    """Publishes both handle wrenches, records /walker/slip_mode and model_node's /diagnostics."""

    def __init__(self):
        self.node = rclpy.create_node('live_parameters_probe')
        self.client = NodeClient(self.node, '/model_node')
        self.wrenches = [self.node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data)
                         for h in HANDLES]
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.modes: list[int] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.node.create_subscription(UInt8, SLIP_MODE_TOPIC, lambda m: self.modes.append(m.data), reliable)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.diagnostics.append, reliable)
        self.reset = self.node.create_client(Trigger, '/model_node/reset')

    def shove(self, seconds: float) -> set[int]:
        """Reset, hold still, then shove sideways for ``seconds``; the slip modes seen while shoving."""
        assert self.client.spin_until(lambda: self.wrenches[0].get_subscription_count() > 0
                                      and self.reset.service_is_ready())
        done = self.reset.call_async(Trigger.Request())
        assert self.client.spin_until(done.done)
        for _ in range(20):
            self._publish(np.zeros(6))
        self.modes.clear()
        for _ in range(int(seconds * 100)):
            self._publish(SHOVE)
        return set(self.modes)

    def _publish(self, wrench) -> None:
        stamp = self.node.get_clock().now().nanoseconds * 1e-9
        for publisher in self.wrenches:
            publisher.publish(array_to_wrench(wrench, stamp, 'load_cell'))
        self.client.spin_for(0.01)

    def dynamics_value(self, key: str) -> str:
        status = next(s for s in self.diagnostics[-1].status if s.name.endswith('dynamics'))
        return next(kv.value for kv in status.values if kv.key == key)


def test_model_node_applies_mu_n_at_run_time_refuses_invalid_and_read_only_values(
        colcon_install, tmp_path, ros):  # noqa: F811 (fixture)
    log = tmp_path / 'model_node.log'
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG)]
    with running(command, colcon_install.env, log):
        probe = ModelProbe()
        client = probe.client
        try:
            assert client.state() == 'active'
            assert not any(mode & REAR_SLIDING for mode in probe.shove(0.4)), 'the dry floor holds'

            refused = client.set('model.mu_n', -0.2)
            assert not refused.successful and "'model.mu_n'" in refused.reason, refused.reason
            assert not any(mode & REAR_SLIDING for mode in probe.shove(0.4)), 'unchanged after a refusal'

            read_only = client.set('rate_hz', 100.0)
            assert not read_only.successful and 'read-only' in read_only.reason, read_only.reason

            assert client.set('model.mu_n', WET_MU_N).successful
            assert any(mode & REAR_SLIDING for mode in probe.shove(0.4)), 'the wet floor slides'
            assert client.spin_until(lambda: probe.diagnostics and probe.dynamics_value('parameter_changes') == '1')
            assert probe.dynamics_value('last_parameter_change') == f'model.mu_n: {DRY_MU_N!r} → {WET_MU_N!r}'
        finally:
            probe.node.destroy_node()
    output = log.read_text(encoding='utf-8')
    assert output.count(f'parameter model.mu_n: {DRY_MU_N!r} → {WET_MU_N!r}') == 1, output


def test_model_node_refuses_a_live_value_that_breaks_a_model_rule(colcon_install, tmp_path, ros):  # noqa: F811
    """I1 must exceed m1·(u1² + v1²): a cross-parameter rule of WalkerParams, reused, not copied."""
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG)]
    with running(command, colcon_install.env, tmp_path / 'model_node.log'):
        node = rclpy.create_node('live_rule_probe')
        client = NodeClient(node, '/model_node')
        try:
            refused = client.set('model.I1', 0.01)
            assert not refused.successful and "'model.I1'" in refused.reason, refused.reason
            assert client.set('max_force', 800).successful, 'an integer for a float parameter'
            refused = client.set('input_timeout', 'soon')
            assert not refused.successful and "'input_timeout'" in refused.reason
        finally:
            node.destroy_node()


def test_can_driver_bias_and_sign_changes_show_in_the_published_wrench(ros):  # noqa: F811 (fixture)
    left = [10.0, -4.0, 2.0, 0.5, -0.25, 0.125]
    channel = 'live' + ''.join(random.choices(string.ascii_lowercase, k=10))
    bus = [Parameter('channel', value=channel)]
    scene = Scenario.from_mapping({'segments': [{'until': 1000.0, 'left': left, 'right': [0.0] * 6}]})
    emulator = LoadCellEmulatorNode(scenario=scene, parameter_overrides=bus)
    driver = CanDriverNode(parameter_overrides=bus)
    probe = rclpy.create_node('driver_parameters_probe')
    received: list[WrenchStamped] = []
    probe.create_subscription(WrenchStamped, WRENCH_TOPICS['left'], received.append, qos_profile_sensor_data)
    executor = SingleThreadedExecutor()
    for node in (emulator, driver, probe):
        executor.add_node(node)
    client = NodeClient(probe, '/can_driver_node', executor)

    def latest() -> np.ndarray:
        """The wrench published after what was already queued (keep-last 5, the driver's queue)."""
        received.clear()
        assert client.spin_until(lambda: len(received) >= 50)
        f, t = received[-1].wrench.force, received[-1].wrench.torque
        return np.array([f.x, f.y, f.z, t.x, t.y, t.z])

    try:
        np.testing.assert_allclose(latest(), left, rtol=1e-6)
        bias = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        assert client.set('left.bias', bias).successful
        np.testing.assert_allclose(latest(), np.subtract(left, bias), rtol=1e-6)
        sign = [-1.0, 1.0, 1.0, 1.0, 1.0, -1.0]
        assert client.set('left.sign', sign).successful
        np.testing.assert_allclose(latest(), np.multiply(sign, left) - bias, rtol=1e-6)

        refused = client.set('left.axis_map', [0, 0, 1, 2, 3, 4])
        assert not refused.successful and "'left.axis_map'" in refused.reason, refused.reason
        refused = client.set('channel', 'elsewhere')
        assert not refused.successful and 'read-only' in refused.reason
        np.testing.assert_allclose(latest(), np.multiply(sign, left) - bias, rtol=1e-6)
        assert client.set('left.sign', sign).successful, 'the same value again: accepted, no change'
        assert driver.parameter_changes == 2
        assert driver.last_parameter_change.startswith('left.sign: ')
        assert driver.sensors['left'].counters.samples > 0
    finally:
        executor.shutdown()
        for node in (driver, emulator, probe):
            node.destroy_node()
