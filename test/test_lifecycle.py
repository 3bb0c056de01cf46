"""model_node and can_driver_node as managed (lifecycle) nodes, driven through their ~/change_state
and ~/get_state services: each transition, publishing only while active, a configure that fails
(invalid parameter, a bus that cannot open) leaves the node unconfigured and alive, autostart."""
from __future__ import annotations

import random
import signal
import string

import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from graph_clients import NodeClient
from ros_fixtures import REPO, colcon_install, ros, running  # noqa: F401 (fixtures)
from walker_dynamics.can import InvalidCanParameterError
from walker_dynamics.interface.messages import ODOMETRY_TOPIC, WRENCH_TOPICS
from walker_dynamics.nodes.can_driver_node import CanDriverNode
from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
from walker_dynamics.scenario import Scenario

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures('compiled_kernels')]

CONFIG = REPO / 'config' / 'walker.yaml'
QUIET = 0.5
"""s of spinning in which an inactive node must publish nothing (a behaviour check, not a timing one)."""


def test_model_node_goes_through_every_transition_and_publishes_only_while_active(
        colcon_install, tmp_path, ros):  # noqa: F811 (fixture)
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG),
               '-p', 'autostart:=false']
    with running(command, colcon_install.env, tmp_path / 'model_node.log') as process:
        node = rclpy.create_node('lifecycle_probe')
        odometry = []
        node.create_subscription(Odometry, ODOMETRY_TOPIC, odometry.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        client = NodeClient(node, '/model_node')
        try:
            assert client.state() == 'unconfigured'
            assert client.transition('configure') and client.state() == 'inactive'
            # asked again (a repeated request, `ros2 lifecycle set` twice): refused, and the node lives on
            # (rclpy's handler raised RCLError "Transition is not registered", which ended the process)
            assert not client.transition('configure') and client.state() == 'inactive' and process.poll() is None
            client.spin_for(QUIET)
            assert odometry == []
            assert client.transition('activate') and client.state() == 'active'
            assert not client.transition('activate') and client.state() == 'active'
            assert client.spin_until(lambda: len(odometry) >= 5)
            assert client.transition('deactivate') and client.state() == 'inactive'
            client.spin_for(0.2)  # what was in flight
            odometry.clear()
            client.spin_for(QUIET)
            assert odometry == []
            assert client.transition('activate')
            assert client.spin_until(lambda: len(odometry) >= 5)
            assert client.transition('deactivate') and client.transition('cleanup')
            assert client.state() == 'unconfigured'
            assert client.transition('configure') and client.transition('activate')
            assert client.transition('shutdown') and client.state() == 'finalized'
            odometry.clear()
            client.spin_for(QUIET)
            assert odometry == [] and process.poll() is None
            process.send_signal(signal.SIGINT)
            assert process.wait(15.0) == 0
        finally:
            node.destroy_node()
    assert 'Traceback' not in (tmp_path / 'model_node.log').read_text(encoding='utf-8')


def test_model_node_configure_fails_on_an_invalid_value_then_succeeds_once_it_is_fixed(
        colcon_install, tmp_path, ros):  # noqa: F811 (fixture)
    log = tmp_path / 'model_node.log'
    command = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(CONFIG),
               '-p', 'autostart:=false', '-p', 'model.m1:=-9.0']
    with running(command, colcon_install.env, log) as process:
        node = rclpy.create_node('lifecycle_probe_bad')
        client = NodeClient(node, '/model_node')
        try:
            assert client.state() == 'unconfigured'
            assert not client.transition('configure')
            assert client.state() == 'unconfigured' and process.poll() is None
            assert client.set('model.m1', 9.0).successful
            assert client.transition('configure') and client.state() == 'inactive'
        finally:
            node.destroy_node()
    output = log.read_text(encoding='utf-8')
    assert "configure failed: invalid parameter 'model.m1': must be > 0" in output, output


def constant_scenario(left: list[float]) -> Scenario:
    """The emulated load cells hold ``left`` (and zero on the right), without noise or faults."""
    return Scenario.from_mapping({'segments': [{'until': 1000.0, 'left': left, 'right': [0.0] * 6}]})


class DriverGraph:
    """Emulator, driver and a probe in this process on one executor, on a virtual bus of their own."""

    def __init__(self, left: tuple[float, ...] = (1.0, 2.0, 3.0, 0.1, 0.2, 0.3), **driver: object):
        bus = [Parameter('channel', value='lifecycle' + ''.join(random.choices(string.ascii_lowercase, k=10)))]
        self.emulator = LoadCellEmulatorNode(scenario=constant_scenario(list(left)), parameter_overrides=bus)
        self.driver = CanDriverNode(parameter_overrides=[
            *bus, *(Parameter(name, value=value) for name, value in driver.items())])
        self.probe = rclpy.create_node('driver_probe')
        self.wrenches: list[WrenchStamped] = []
        self.probe.create_subscription(WrenchStamped, WRENCH_TOPICS['left'], self.wrenches.append,
                                       qos_profile_sensor_data)
        self.executor = SingleThreadedExecutor()
        for node in (self.emulator, self.driver, self.probe):
            self.executor.add_node(node)
        self.client = NodeClient(self.probe, '/can_driver_node', self.executor)

    def destroy(self) -> None:
        self.executor.shutdown()
        for node in (self.driver, self.emulator, self.probe):
            node.destroy_node()


def test_can_driver_goes_through_every_transition_and_publishes_only_while_active(ros):  # noqa: F811 (fixture)
    graph = DriverGraph(autostart=False)
    client, wrenches = graph.client, graph.wrenches
    try:
        assert client.state() == 'unconfigured'
        assert client.transition('configure') and client.state() == 'inactive'
        client.spin_for(QUIET)
        assert wrenches == []
        assert client.transition('activate') and client.state() == 'active'
        assert client.spin_until(lambda: len(wrenches) >= 10)
        assert client.transition('deactivate') and client.state() == 'inactive'
        client.spin_for(0.2)  # what was in flight
        wrenches.clear()
        client.spin_for(QUIET)
        assert wrenches == []
        assert client.transition('activate'), 'the bus reopens on a second activation'
        assert client.spin_until(lambda: len(wrenches) >= 10)
        assert client.transition('deactivate') and client.transition('cleanup')
        assert client.state() == 'unconfigured'
        assert client.transition('configure') and client.transition('activate')
        assert client.spin_until(lambda: len(wrenches) >= 20)
        assert client.transition('shutdown') and client.state() == 'finalized'
        assert graph.driver.receiver is None
    finally:
        graph.destroy()


def test_autostart_gives_an_active_driver(ros):  # noqa: F811 (fixture)
    graph = DriverGraph()
    try:
        assert graph.client.state() == 'active'
        assert graph.client.spin_until(lambda: len(graph.wrenches) >= 10)
    finally:
        graph.destroy()


@pytest.mark.parametrize('interface', ['socketcan', 'no_such_interface'])
def test_a_bus_that_cannot_open_fails_configure_and_the_node_stays_unconfigured(ros, interface):  # noqa: F811 (fixture)
    driver = CanDriverNode(parameter_overrides=[Parameter('interface', value=interface),
                                                Parameter('channel', value='nonexistent_can9'),
                                                Parameter('autostart', value=False)])
    executor = SingleThreadedExecutor()
    probe = rclpy.create_node('bad_bus_probe')
    executor.add_node(driver)
    executor.add_node(probe)
    client = NodeClient(probe, '/can_driver_node', executor)
    try:
        assert not client.transition('configure')
        assert client.state() == 'unconfigured'
        assert client.transition('shutdown') and client.state() == 'finalized'
    finally:
        executor.shutdown()
        driver.destroy_node()
        probe.destroy_node()


def test_a_bus_that_cannot_open_with_autostart_raises_naming_the_interface(ros):  # noqa: F811 (fixture)
    with pytest.raises(InvalidCanParameterError, match="'interface': cannot open socketcan:nonexistent_can9"):
        CanDriverNode(parameter_overrides=[Parameter('interface', value='socketcan'),
                                           Parameter('channel', value='nonexistent_can9')])
