"""replay: a bag into a real rclpy graph with /clock; a live model_node on sim time agrees with offline."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock

from ros_fixtures import running, spin_until
from walker_dynamics import processes
from walker_dynamics.bags import BagWriter
from walker_dynamics.tools.demo import DEFAULT_PARAMS
from walker_dynamics.nodes.messages import ODOMETRY_TOPIC, WRENCH_TOPICS, array_to_wrench
from walker_dynamics.tools.offline import load_settings, params_file_args, run

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
PARAMS = [REPO / 'config' / name for name in DEFAULT_PARAMS]  # as the sample was recorded
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))
# Live vs offline (docs/bags.md): the node's timer runs late now and then on a loaded machine and
# then integrates the missed periods with the newest wrench, where offline uses the wrench of each
# period. Measured over the 16 s sample (9.8 m path): |Δx|, |Δy| ≤ 0.055 m, |Δyaw| ≤ 0.046 rad.
POSITION_TOLERANCE = 0.25   # m
YAW_TOLERANCE = 0.10        # rad
MIN_MATCHED = 0.85          # share of offline ticks also published live with the same stamp


@pytest.fixture
def probe():
    rclpy.init()
    node = Node('replay_probe')
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def replay_command(bag, *extra):
    return [sys.executable, '-m', 'walker_dynamics.tools.replay', str(bag), '--quiet', *extra]


def wait(process: subprocess.Popen, node, timeout: float) -> int:
    assert spin_until(node, lambda: process.poll() is not None, timeout), 'replay did not finish'
    return process.returncode


@pytest.mark.ros
def test_replay_publishes_every_message_then_clock_at_its_bag_time(tmp_path, probe):
    t0 = 1_800_000_000_000_000_000
    times = [t0 + i * 10_000_000 for i in range(60)]  # 0.6 s at 100 Hz
    with BagWriter(tmp_path / 'bag', storage='sqlite3') as bag:
        bag.add_topic(WRENCH_TOPICS['left'], WrenchStamped, qos_profile_sensor_data)
        for i, t in enumerate(times):
            bag.write(WRENCH_TOPICS['left'], array_to_wrench([i, 0, 0, 0, 0, 0], t * 1e-9, 'cell'), t)
    events = []
    probe.create_subscription(WrenchStamped, WRENCH_TOPICS['left'],
                              lambda m: events.append(('wrench', m.wrench.force.x)), qos_profile_sensor_data)
    probe.create_subscription(Clock, '/clock', lambda m: events.append(
        ('clock', m.clock.sec * 1_000_000_000 + m.clock.nanosec)),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    with running(replay_command(tmp_path / 'bag', '--rate', '3', '--delay', '0.5',
                                '--wait-for-subscribers'), ENV, tmp_path / 'replay.log') as replay:
        assert wait(replay, probe, 60) == 0
    spin_until(probe, lambda: False, 0.3)
    wrenches = [v for kind, v in events if kind == 'wrench']
    clocks = [v for kind, v in events if kind == 'clock']
    assert len(wrenches) >= 0.9 * len(times) and wrenches == sorted(wrenches)
    # /clock is best effort (ClockQoS): a loaded machine may lose a few, the last one included
    assert clocks[0] == t0 and clocks[-1] >= times[-5] and clocks == sorted(clocks)
    assert len(set(times) & set(clocks)) >= 0.9 * len(times)  # /clock steps through every bag time
    # a message comes before the clock reaches its bag time (DDS keeps the order on this machine)
    in_order = sum(next((v for k, v in events[i:] if k == 'clock'), None) == times[int(value)]
                   for i, (kind, value) in enumerate(events) if kind == 'wrench')
    assert in_order >= 0.9 * len(wrenches)


@pytest.mark.ros
@pytest.mark.slow
def test_live_model_node_on_replayed_sample_matches_offline(tmp_path, probe):
    offline = run(SAMPLE, load_settings(PARAMS)).table
    live = {}

    def on_odometry(msg: Odometry) -> None:
        q = msg.pose.pose.orientation
        live[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = (
            msg.pose.pose.position.x, msg.pose.pose.position.y, 2.0 * np.arctan2(q.z, q.w))

    dynamics = {}

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith('dynamics'):
                dynamics.update({kv.key: kv.value for kv in status.values})

    probe.create_subscription(Odometry, ODOMETRY_TOPIC, on_odometry, QoSProfile(depth=1000))
    probe.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, QoSProfile(depth=10))
    # max_catchup_ticks: a tick delayed by the machine integrates every period it missed instead of
    # dropping them (the default 10 drops lag beyond 50 ms, which a busy CI machine can cause)
    model_node = [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args',
                  *params_file_args(PARAMS), '-p', 'use_sim_time:=true', '-p', 'max_catchup_ticks:=10000']
    with running(model_node, ENV, tmp_path / 'model_node.log') as model:
        assert spin_until(probe, lambda: probe.count_publishers(ODOMETRY_TOPIC) > 0, 60), \
            (tmp_path / 'model_node.log').read_text()
        with running(replay_command(SAMPLE, '--wait-for-subscribers', '--topics',
                                    *WRENCH_TOPICS.values()), ENV, tmp_path / 'replay.log') as replay:
            assert wait(replay, probe, 120) == 0
        spin_until(probe, lambda: False, 0.5)
        assert model.poll() is None
    stamps = np.array(sorted(live), dtype=np.int64)
    poses = np.array([live[s] for s in stamps])
    index = np.clip(np.searchsorted(stamps, offline['stamp_ns']), 0, len(stamps) - 1)
    matched = np.abs(stamps[index] - offline['stamp_ns']) < 100_000  # same tick (float stamps)
    expected = np.column_stack((offline['x'], offline['y'], offline['yaw']))
    error = np.abs(poses[index[matched]] - expected[matched])
    print(f'live vs offline: {matched.mean():.1%} of {len(matched)} ticks matched, max |dx| '
          f'{error[:, 0].max():.4f} m, |dy| {error[:, 1].max():.4f} m, |dyaw| {error[:, 2].max():.4f} rad; '
          f'live overruns {dynamics.get("overruns")}, skipped periods {dynamics.get("skipped_periods")}')
    assert matched.mean() >= MIN_MATCHED
    assert error[:, 0].max() <= POSITION_TOLERANCE and error[:, 1].max() <= POSITION_TOLERANCE
    assert error[:, 2].max() <= YAW_TOLERANCE
    assert offline['x'][-1] > 1.0  # the comparison is over a real trajectory, not a walker at rest


def test_replay_help_needs_no_ros():
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.replay', '--help'], capture_output=True,
                          text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 0 and '--rate' in done.stdout and '--loop' in done.stdout


@pytest.mark.ros
def test_ctrl_c_exits_130_like_the_other_tools(tmp_path, probe):
    """Ctrl-C (SIGINT) while playing: exit code 130, as offline, demo and simulate; no traceback."""
    clocks = []
    probe.create_subscription(Clock, '/clock', clocks.append,
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    log = tmp_path / 'replay.log'
    with open(log, 'w', encoding='utf-8') as out:
        replay = processes.start(replay_command(SAMPLE, '--loop', '--delay', '0.2'), env=ENV, stdout=out,
                                 stderr=subprocess.STDOUT)
    try:
        assert spin_until(probe, lambda: len(clocks) > 10 or replay.poll() is not None, 60), log.read_text()
        assert processes.stop(replay) == 130, log.read_text()
    finally:
        if replay.poll() is None:
            replay.kill()
            replay.wait()
    assert 'Traceback' not in log.read_text(encoding='utf-8')
