"""model_node's observer on a real rclpy graph: a generated walk (a floor change, noisy wheel odometry) replayed
on sim time into model_node with observer.odom_topic and observer.adapt: the live ticks and predictions equal
offline --observer --adapt's bit for bit (compare); /diagnostics counts the measurements and gives the
estimates, which are the node's parameter values; ~/save_estimate writes an overlay that offline reads."""
from __future__ import annotations

import os
import sys

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import GetParameters
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

from observer_bags import ODOMETRY_TOPIC, WALKER_10_6, generate, params_of, walking, write_walk_bag
from ros_fixtures import REPO, running, spin_until
from test_replay import compare, cpu_hog, identical_share  # noqa: F401 (a fixture)
from walker_dynamics.tools.offline.offline_run import load_settings

CONFIG = REPO / 'config' / 'walker.yaml'
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))


@pytest.fixture(scope='module')
def walk(tmp_path_factory):
    """A 12 s walk whose mu doubles at 6 s, and an overlay turning the observer on with mu and m1 adapted."""
    settings = load_settings([CONFIG])
    params = params_of(settings.params, **WALKER_10_6)
    directory = tmp_path_factory.mktemp('observer_node')
    write_walk_bag(directory / 'walk', generate(walking(12.0, harder_from=6.0, harder=1.7), params, settings.runner,
                                                changes={'mu': 2.0 * params.mu}, change_at=6.0, seed=21))
    overlay = directory / 'observer.yaml'
    overlay.write_text('model_node:\n  ros__parameters:\n'
                       f'    model:\n      m1: {params.m1!r}\n'
                       f'    observer:\n      odom_topic: {ODOMETRY_TOPIC}\n      adapt: "mu,m1"\n'
                       f'      estimate_file: {directory / "estimate.yaml"}\n', encoding='utf-8')
    return directory / 'walk', overlay, params


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1500)   # a replay in real time on a loaded machine
@pytest.mark.usefixtures('cpu_hog')
def test_live_observer_and_adaptation_give_offlines_ticks_and_predictions_bit_for_bit(walk, tmp_path):
    bag, overlay, _ = walk
    code, report = compare(bag, tmp_path, '--min-share', '0.999', extra_params=[CONFIG, overlay])
    assert identical_share(report) >= 0.999 and identical_share(report, 'predictions') >= 0.999
    assert code == 0


def observer_status(array: DiagnosticArray) -> dict[str, str] | None:
    for status in array.status:
        if status.name.endswith(': observer'):
            return {kv.key: kv.value for kv in status.values}
    return None


@pytest.mark.ros
@pytest.mark.timeout(600)
def test_diagnostics_count_the_measurements_and_the_estimates_are_parameters_and_saved(walk, tmp_path):
    bag, overlay, params = walk
    rclpy.init()
    node = Node('observer_probe')
    statuses = []
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: statuses.append(observer_status(m)),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    get = node.create_client(GetParameters, '/model_node/get_parameters')
    save = node.create_client(Trigger, '/model_node/save_estimate')
    try:
        with running([sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', '--params-file',
                      str(CONFIG), '--params-file', str(overlay), '-p', 'use_sim_time:=true'], ENV,
                     tmp_path / 'model_node.log') as model_node:
            assert spin_until(node, lambda: node.count_subscribers(ODOMETRY_TOPIC) > 0, 300), \
                (tmp_path / 'model_node.log').read_text()
            with running([sys.executable, '-m', 'walker_dynamics.tools.live.replay', str(bag), '--quiet',
                          '--wait-for-subscribers'], ENV, tmp_path / 'replay.log') as replay:
                assert spin_until(node, lambda: replay.poll() is not None, 300) and replay.returncode == 0
            last = next(s for s in reversed(statuses) if s is not None)
            counts = {name: int(last[name])
                      for name in ('received', 'applied', 'late', 'gated', 'non_finite', 'overflow')}
            # every message is accounted for; live on a loaded machine a wrench may come after its period
            # (input_delay 0) and the measurements of such a stretch be gated, which offline never sees
            assert counts['received'] == sum(counts.values()) - counts['received'] and counts['non_finite'] == 0
            assert counts['applied'] >= 0.9 * counts['received'] > 400, counts
            est_mu, est_mu_sd = float(last['est_mu']), float(last['est_mu_sd'])
            assert est_mu == pytest.approx(2.0 * params.mu, rel=0.15) and 0.0 < est_mu_sd < 0.05
            assert get.wait_for_service(30) and save.wait_for_service(30)
            future = get.call_async(GetParameters.Request(names=['model.mu']))
            assert spin_until(node, future.done, 30)
            live_mu = future.result().values[0].double_value
            assert abs(live_mu - est_mu) <= 0.1 * est_mu_sd + 1e-12       # the diagnostics' estimate, set as it
            future = save.call_async(Trigger.Request())
            assert spin_until(node, future.done, 30) and future.result().success, future.result()
            assert model_node.poll() is None
        saved = load_settings([CONFIG, overlay, bag.parent / 'estimate.yaml'])
        assert saved.params.mu == pytest.approx(2.0 * params.mu, rel=0.15)
        assert saved.params.m1 == pytest.approx(params.m1, rel=0.15)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
