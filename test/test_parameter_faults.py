"""What a ROS user does to model_node's parameters: ``ros2 param
delete`` and ``ros2 param set`` of any name, type or value, live or unconfigured, never kill the node
and never leave it unconfigurable; a refusal gives its reason. A real model_node in this process, driven
through its parameter and lifecycle services (what the ``ros2 param`` / ``ros2 lifecycle`` verbs call).
"""
from __future__ import annotations

import dataclasses

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from hypothesis import HealthCheck, given, settings, strategies as st
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from graph_clients import NodeClient, not_set
from walker_dynamics.engine.lookahead import STEP_BUDGET, HorizonConfig
from walker_dynamics.interface.messages import DIAGNOSTICS_TOPIC, WRENCH_TOPICS
from walker_dynamics.interface.model_parameters import PARAMETERS, settings_from, shipped_parameters
from walker_dynamics.model import WalkerModel
from walker_dynamics.nodes.model_node import ModelNode

pytestmark = pytest.mark.ros

DECLARED = list(PARAMETERS)
DELETED_BY_THE_ISSUE = ('max_force', 'max_torque', 'input_timeout', 'input_rate_hz', 'pose_covariance_diagonal',
                        'left_handle.mounting_rotation', 'model.regularization', 'model.stick_velocity')
"""Deletes that killed an active node (TypeError) or silently undeclared the parameter."""


class Graph:
    """model_node and a client node on one executor in this process."""

    def __init__(self, **parameters):
        overrides = [Parameter(name, value=value) for name, value in parameters.items()]
        self.node = ModelNode(parameter_overrides=overrides)
        self.probe = rclpy.create_node('parameter_faults_probe')
        self.executor = SingleThreadedExecutor()
        for node in (self.node, self.probe):
            self.executor.add_node(node)
        self.client = NodeClient(self.probe, '/model_node', self.executor)

    def declared(self) -> list[str]:
        """The declared parameters missing now (none, unless one was undeclared)."""
        return [name for name in DECLARED + ['use_sim_time'] if not self.node.has_parameter(name)]

    def cycle(self) -> bool:
        """From active or unconfigured back to active through every transition; whether each succeeded."""
        client = self.client
        if client.state() == 'active' and not (client.transition('deactivate') and client.transition('cleanup')):
            return False
        return client.transition('configure') and client.transition('activate') and client.state() == 'active'

    def destroy(self) -> None:
        self.executor.shutdown()
        self.node.stop()
        for node in (self.node, self.probe):
            node.destroy_node()


@pytest.fixture
def graphs(ros):  # noqa: F811 (fixture)
    made = []

    def make(**parameters) -> Graph:
        made.append(Graph(**parameters))
        return made[-1]
    yield make
    for graph in made:
        graph.destroy()


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_deleting_a_parameter_of_an_active_node_is_refused_and_the_node_runs_on(graphs):
    """``ros2 param delete /model_node max_force`` killed the node (TypeError in the callback);
    ``model.regularization`` was undeclared for good."""
    graph = graphs()
    assert graph.client.state() == 'active'
    for name in DELETED_BY_THE_ISSUE:
        result = graph.client.delete(name)
        assert not result.successful and repr(name) in result.reason and 'cannot be deleted' in result.reason, name
    assert graph.declared() == []
    assert graph.client.set('max_force', 1400.0).successful
    assert graph.client.set('model.regularization', 1e-9).successful
    assert graph.client.state() == 'active' and graph.cycle()


def test_deleting_a_parameter_of_an_unconfigured_node_is_refused_and_configure_succeeds(graphs):
    """The same delete while unconfigured was accepted and every configure after it failed, silently."""
    graph = graphs(autostart=False)
    assert graph.client.state() == 'unconfigured'
    result = graph.client.delete('max_force')
    assert not result.successful and "'max_force'" in result.reason, result.reason
    assert graph.node.get_parameter('max_force').value == 1500.0
    assert graph.client.set('max_force', 1400.0).successful
    assert graph.cycle()


def test_an_unconfigured_node_refuses_a_bad_value_but_mends_bad_values_one_at_a_time(graphs):
    graph = graphs(autostart=False, **{**shipped_parameters()[1], 'model.m1': -9.0, 'model.m2': -0.4})
    refused = graph.client.set('max_force', 'strong')
    assert not refused.successful and "'max_force'" in refused.reason, refused.reason
    assert not graph.client.transition('configure')
    assert graph.client.set('model.m1', 9.0).successful, 'm2 is still bad: configure reports it, not this set'
    assert not graph.client.transition('configure')
    assert graph.client.set('model.m2', 0.4).successful
    assert graph.cycle()


@pytest.mark.parametrize('name, value', [('model.z1', 50.0), ('model.z1', 3.0), ('model.mu', 50.0),
                                         ('model.k', 1e9)])
def test_a_live_model_value_the_model_cannot_step_with_is_refused_with_the_reason(graphs, name, value):
    """These were accepted, then every step failed: no odometry at all, nothing logged."""
    graph = graphs()
    result = graph.client.set(name, value)
    assert not result.successful and repr(name) in result.reason, result.reason
    assert graph.node.get_parameter(name).value != value
    assert graph.client.set('model.mu', 0.05).successful, 'a value the model steps with is taken'


def test_a_horizon_period_below_one_tick_is_refused_at_start(graphs):
    """``horizon_period:=1e-300`` was accepted (within [0, 60]); the first tick overflowed."""
    with pytest.raises(ValueError, match="'horizon_period'.*one tick period"):
        graphs(horizon_period=1e-300)
    with pytest.raises(ValueError, match="'horizon_period'"):
        HorizonConfig(period=1e-300)
    with pytest.raises(ValueError, match="'horizon_period'.*one tick period"):
        graphs(rate_hz=100.0, horizon_period=0.005)


def test_a_look_ahead_over_the_budget_is_refused_at_configure_naming_the_budget(graphs):
    """Valid but extreme horizons took 113 % of a core, skipped 40 % of the periods and grew
    the memory without bound; now refused, naming the budget."""
    extreme = dict(rate_hz=1000.0, substeps=1, horizon_s=10.0, horizon_dt=0.001, horizon_step=0.001,
                   horizon_trend_s=10.0)
    with pytest.raises(ValueError, match="'horizon_dt'.*budget of 200"):
        graphs(**extreme)
    over = f"'horizon_step'.*600,000 model steps/s.*budget of {STEP_BUDGET:,.0f} steps/s"
    with pytest.raises(ValueError, match=over):
        graphs(**{**extreme, 'horizon_dt': 0.05})


NAMES = st.one_of(st.sampled_from(DECLARED + ['use_sim_time', 'qos_overrides./x.publisher.depth']),
                  st.text(st.characters(codec='ascii', exclude_characters='\x00'), max_size=20))
FINITE = st.floats(-1e6, 1e6)
VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(allow_nan=True), FINITE,
    st.text(max_size=10), st.lists(st.booleans(), max_size=10), st.lists(st.integers(-10, 10), max_size=10),
    st.lists(st.floats(allow_nan=True), max_size=10), st.lists(FINITE, min_size=6, max_size=9),
    st.lists(st.text(max_size=5), max_size=3), st.binary(max_size=10).map(lambda b: [bytes([c]) for c in b]))


def message(name: str, value) -> ParameterMsg:
    """A parameter message; None: no value (a delete)."""
    return not_set(name) if value is None else Parameter(name, value=value).to_parameter_msg()


REQUESTS = st.lists(st.tuples(st.lists(st.tuples(NAMES, VALUES), min_size=1, max_size=3), st.booleans()),
                    min_size=1, max_size=8)


@pytest.mark.parametrize('autostart', [True, False])
def test_random_parameter_requests_never_kill_the_node_nor_leave_it_unconfigurable(graphs, autostart):
    """The property: any SetParameters / SetParametersAtomically request (any names, types, deletes,
    combinations) is answered; nothing declared disappears; the values the node holds are valid as a
    whole (configure succeeds) and the node cycles through its lifecycle."""
    graph = graphs(autostart=autostart)
    state = 'active' if autostart else 'unconfigured'

    @settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(REQUESTS)
    def requests_are_survived(requests):
        for pairs, atomically in requests:
            results = graph.client.set_messages([message(n, v) for n, v in pairs], atomically)
            assert len(results) == (1 if atomically else len(pairs))
            assert all(r.successful or r.reason for r in results), 'a refusal gives its reason'
        assert graph.declared() == [] and graph.client.state() == state
        settings_from(graph.node._values)   # noqa: SLF001 - what configure validates
    requests_are_survived()
    assert graph.cycle()


def test_steps_that_fail_anyway_are_an_error_once_in_the_log_and_on_diagnostics(graphs, capfd):
    """When every step fails (here a model slipped past the checks), the node said
    nothing (only failed_steps counted); now one ERROR line and an ERROR dynamics status."""
    graph = graphs(diagnostics_period=0.2)
    node = graph.node
    node._runner.update(model=WalkerModel(dataclasses.replace(node._settings.params, k=1e9)))  # noqa: SLF001
    push = graph.probe.create_publisher(WrenchStamped, WRENCH_TOPICS['left'], qos_profile_sensor_data)
    other = graph.probe.create_publisher(WrenchStamped, WRENCH_TOPICS['right'], qos_profile_sensor_data)
    statuses = []
    graph.probe.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda a: statuses.extend(
        s for s in a.status if s.name.endswith('dynamics')), 10)
    message = WrenchStamped()
    message.wrench.force.y, message.wrench.force.z = 4.0, -20.0

    def pushed() -> bool:
        message.header.stamp = node.get_clock().now().to_msg()
        push.publish(message)
        other.publish(message)
        return any(s.level == DiagnosticStatus.ERROR for s in statuses) and node._runner.counters.failed_steps > 40
    assert graph.client.spin_until(pushed, 20.0)
    errors = capfd.readouterr().err.count('model steps fail')
    assert errors == 1, errors
    assert 'failed' in next(s.message for s in statuses if s.level == DiagnosticStatus.ERROR)
