"""Integration tests: load-cell emulator -> python-can virtual bus -> can_driver_node -> WrenchStamped.

Everything runs in this process on one executor, SingleThreadedExecutor unless said (python-can's
virtual buses only link buses inside one process); a probe node subscribes to the wrench topics and
/diagnostics.
"""
from __future__ import annotations

import math
import os
import random
import string
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from lifecycle_msgs.srv import GetState
from std_srvs.srv import Trigger

from ros_fixtures import colcon_install, spin_until  # noqa: F401 - colcon_install is a fixture
from walker_dynamics.can import Profile
from walker_dynamics.nodes.can_driver_node import CanDriverNode
from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
from walker_dynamics.nodes.node_main import EXECUTORS
from walker_dynamics.scenario import Scenario

pytestmark = pytest.mark.ros
REPO = Path(__file__).absolute().parent.parent
SRI = 'can_profile_sri_m8123b2.yaml'
ATI = 'can_profile_ati_netft_short.yaml'
BASE_IDS = {SRI: (0x000, 0x010), ATI: (0x020, 0x030)}
LEFT = [12.34, -5.67, -20.5, 0.123, -0.456, 0.789]
RIGHT = [-3.21, 9.87, -35.25, -0.321, 0.654, -0.0987]


def scenario(left=LEFT, right=RIGHT, faults=(), noise=None) -> Scenario:
    """A constant-wrench scenario (one long segment, no ramp)."""
    return Scenario.from_mapping({'segments': [{'until': 1000.0, 'left': list(left), 'right': list(right)}],
                                  'noise': noise or {'force': 0.0, 'torque': 0.0, 'seed': 1},
                                  'faults': list(faults)})


def wrench_of(msg: WrenchStamped) -> np.ndarray:
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def tolerance(profile_file: str, expected) -> np.ndarray:
    """Half a quantisation step for integer profiles, float32 rounding for float profiles."""
    profile = Profile.from_yaml(REPO / 'config' / profile_file)
    steps = np.array(profile.axis_resolution())
    return np.where(steps > 0, steps / 2, np.abs(expected) * 2.0 ** -23) + 1e-9


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def unique_channel() -> str:
    """A virtual-bus name of letters only (the BLF writer reads digits in a channel name as a number)."""
    return 'test_' + ''.join(random.choices(string.ascii_lowercase, k=10))


class Graph:
    """Emulator + driver + probe on one executor, on a virtual bus of their own."""

    def __init__(self, profile=SRI, scene=None, driver=(), emulator=(), with_emulator=True, log_file=None,
                 channel=None, executor='single'):
        self.channel = channel or unique_channel()
        left, right = BASE_IDS[profile]
        common = [Parameter('channel', value=self.channel), Parameter('profile', value=profile),
                  Parameter('left.base_id', value=left), Parameter('right.base_id', value=right)]
        self.nodes = []
        self.emulator = None
        if with_emulator:
            self.emulator = LoadCellEmulatorNode(scenario=scene or scenario(),
                                                 parameter_overrides=common + list(emulator))
            self.nodes.append(self.emulator)
        replay = [] if log_file is None else [Parameter('log_file', value=str(log_file))]
        self.driver = CanDriverNode(parameter_overrides=common + replay + [
            Parameter('diagnostics_period', value=0.1)] + list(driver))
        self.probe = rclpy.create_node(f'can_probe_{self.channel}')
        self.nodes += [self.driver, self.probe]
        self.wrenches = {'left': [], 'right': []}
        self.diagnostics: list[DiagnosticArray] = []
        qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.BEST_EFFORT)
        for handle in self.wrenches:
            self.probe.create_subscription(WrenchStamped, f'/walker/{handle}_handle/wrench',
                                           lambda m, h=handle: self.wrenches[h].append(m), qos)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 100)
        self.executor = EXECUTORS[executor]()   # node_main's: what the installed nodes spin on
        for node in self.nodes:
            self.executor.add_node(node)

    def spin_until(self, predicate, timeout=10.0) -> bool:
        return spin_until(self.probe, predicate, timeout, self.executor)

    def spin_for_samples(self, count, timeout=10.0) -> bool:
        start = {h: len(v) for h, v in self.wrenches.items()}
        return self.spin_until(lambda: all(len(v) - start[h] >= count for h, v in self.wrenches.items()), timeout)

    def status(self, handle: str) -> list[DiagnosticStatus]:
        """Every diagnostics status received for ``handle`` ('left', 'right' or 'CAN bus')."""
        suffix = 'CAN bus' if handle == 'CAN bus' else f'{handle} load cell'
        return [s for a in self.diagnostics for s in a.status if s.name.endswith(suffix)]

    def level(self, handle: str) -> int | None:
        """Level of the latest diagnostics status of ``handle``, None before the first."""
        statuses = self.status(handle)
        return statuses[-1].level if statuses else None

    def call(self, service: str, timeout=10.0) -> Trigger.Response:
        client = self.probe.create_client(Trigger, f'/can_driver_node/{service}')
        assert self.spin_until(client.service_is_ready, timeout)
        future = client.call_async(Trigger.Request())
        assert self.spin_until(future.done, timeout)
        return future.result()

    def close(self):
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


@pytest.fixture
def graphs(ros):
    made = []
    yield lambda *a, **k: made.append(Graph(*a, **k)) or made[-1]
    for graph in made:
        graph.close()


@pytest.mark.parametrize('profile', [SRI, ATI])
def test_wrenches_equal_the_scenario_for_two_sensors_on_one_bus(graphs, profile):
    start = Clock().now().nanoseconds      # system time, like the driver's node clock
    graph = graphs(profile)
    assert graph.spin_for_samples(200), {h: len(v) for h, v in graph.wrenches.items()}
    now = graph.driver.get_clock().now().nanoseconds
    for handle, expected in (('left', LEFT), ('right', RIGHT)):
        msgs = graph.wrenches[handle]
        values = np.array([wrench_of(m) for m in msgs])
        assert np.all(np.abs(values - expected) <= tolerance(profile, expected)), values[:3]
        assert {m.header.frame_id for m in msgs} == {f'{handle}_load_cell'}
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
        assert start <= min(stamps) and max(stamps) <= now
    counters = graph.driver.sensors['left'].counters
    assert counters.errors == 0 and graph.driver.receiver.decoder.counters.unknown_id == 0


def test_sri_emulator_streams_only_after_the_start_command(graphs):
    graph = graphs(SRI, driver=[Parameter('left.enabled', value=False), Parameter('right.enabled', value=True)])
    listener = can.Bus(interface='virtual', channel=graph.channel, receive_own_messages=False)
    try:
        assert graph.spin_until(lambda: len(graph.wrenches["right"]) >= 50)
        graph.spin_until(lambda: False, timeout=0.2)
        seen = set()
        while (msg := listener.recv(0)) is not None:
            seen.add(msg.arbitration_id)
        assert {0x2A1, 0x2A2, 0x2A3} <= seen      # right board, started by the driver
        assert not seen & {0x291, 0x292, 0x293}   # left board was never started: silent
    finally:
        listener.shutdown()
    assert graph.wrenches['left'] == []


@pytest.mark.parametrize('profile, executor', [(SRI, 'single'), (ATI, 'single'), (SRI, 'events'), (ATI, 'events')])
def test_a_long_tare_leaves_the_executor_free_and_answers_once_its_samples_are_in(graphs, profile, executor):
    """~/tare busy-waited in its callback: for tare_samples 20,000 the executor sat
    there 18-19 s (Ctrl-C, parameters, lifecycle, /diagnostics unserved). Now the tare collects while
    the executor serves the rest: the lifecycle state is answered and wrenches and /diagnostics go
    out meanwhile; the tare answers when its samples are in. tare_samples has an upper bound. On both
    executors of node_main (EventsExecutor, the nodes' default, and SingleThreadedExecutor)."""
    # timeout 20 s: the tare's deadline (2·tare_samples/rate + timeout) holds however slowly this process runs
    graph = graphs(profile, driver=[Parameter('tare_samples', value=1500), Parameter('timeout', value=20.0)],
                   executor=executor)
    assert graph.spin_for_samples(20)
    refused = graph.driver.set_parameters([Parameter('tare_samples', value=20000)])[0]
    assert not refused.successful and "'tare_samples'" in refused.reason, refused.reason
    tare = graph.probe.create_client(Trigger, '/can_driver_node/tare')
    get_state = graph.probe.create_client(GetState, '/can_driver_node/get_state')
    assert graph.spin_until(lambda: tare.service_is_ready() and get_state.service_is_ready())
    tared = tare.call_async(Trigger.Request())
    assert graph.spin_until(lambda: graph.driver.sensors['left'].tare_pending or tared.done(), 30.0)
    assert not tared.done(), 'the tare answered only after holding the executor until it was over'
    published, diagnostics = len(graph.wrenches['left']), len(graph.diagnostics)
    state = get_state.call_async(GetState.Request())
    assert graph.spin_until(lambda: state.done() or tared.done(), 30.0)
    assert state.done() and state.result().current_state.label == 'active'
    assert graph.spin_until(tared.done, 60.0)
    assert tared.result().success, tared.result().message
    assert len(graph.wrenches['left']) > published and len(graph.diagnostics) > diagnostics


def test_tare_services_remove_the_bias(graphs):
    graph = graphs(SRI, driver=[Parameter('tare_samples', value=50)])
    assert graph.spin_for_samples(20)

    def tared(handle):
        """Wait for the first tared message (older ones may still be queued), then take 50 more."""
        assert graph.spin_until(lambda: np.allclose(wrench_of(graph.wrenches[handle][-1]), 0.0, atol=1e-5))
        graph.wrenches = {'left': [], 'right': []}
        assert graph.spin_for_samples(50)
        return np.array([wrench_of(m) for m in graph.wrenches[handle]])

    response = graph.call('tare_left')
    assert response.success, response.message
    assert np.allclose(tared('left'), 0.0, atol=1e-5)
    assert np.allclose([wrench_of(m) for m in graph.wrenches['right']], RIGHT, atol=1e-5)
    assert graph.call('tare').success
    assert np.allclose(tared('right'), 0.0, atol=1e-5)
    assert np.allclose([wrench_of(m) for m in graph.wrenches['left']], 0.0, atol=1e-5)
    assert graph.spin_until(lambda: graph.status('right')
                            and np.allclose([float(b) for b in values_of(graph.status('right')[-1])['bias'].split()],
                                            RIGHT, atol=1e-5))


@pytest.mark.parametrize('profile', [SRI, ATI])
def test_garbage_dropout_and_overload_are_survived_and_reported(graphs, profile):
    faults = [{'kind': 'garbage', 'handle': 'left', 'at': 0.2, 'duration': 0.4},
              {'kind': 'overload', 'handle': 'right', 'at': 0.2, 'duration': 0.6},
              {'kind': 'dropout', 'handle': 'left', 'at': 0.8, 'duration': 1.0}]
    graph = graphs(profile, scene=scenario(faults=faults), driver=[Parameter('timeout', value=0.3)])
    assert graph.spin_until(lambda: any(s.level == DiagnosticStatus.ERROR for s in graph.status('left')))
    assert graph.spin_until(lambda: graph.level('left') == DiagnosticStatus.OK)
    left, right = graph.driver.sensors['left'].counters, graph.driver.sensors['right'].counters
    assert left.bad_dlc > 0 and graph.driver.receiver.decoder.counters.unknown_id > 0
    assert left.nonfinite > 0 if profile == SRI else left.missed > 500   # ATI sample numbers ran on
    assert right.overload > 100
    assert any(values_of(s)['overload_active'] == 'True' and s.level == DiagnosticStatus.WARN
               for s in graph.status('right'))
    error = next(s for s in graph.status('left') if s.level == DiagnosticStatus.ERROR)
    assert error.message.startswith('no valid sample for')
    assert graph.spin_until(lambda: float(values_of(graph.status('left')[-1])['rate_hz']) > 500)   # recovered
    assert int(values_of(graph.status('left')[-1])['bad_dlc']) == left.bad_dlc
    for handle, expected in (('left', LEFT), ('right', RIGHT)):
        values = np.array([wrench_of(m) for m in graph.wrenches[handle]])
        assert np.all(np.isfinite(values))
        assert np.all(np.abs(values - expected) <= tolerance(profile, expected))


def test_a_bus_that_vanishes_and_returns_is_reopened(graphs, monkeypatch):
    graph = graphs(SRI, driver=[Parameter('timeout', value=0.3), Parameter('reopen_backoff_min', value=0.05),
                                Parameter('reopen_backoff_max', value=0.2)])
    assert graph.spin_for_samples(50)

    def no_bus(**kwargs):
        raise can.CanInterfaceNotImplementedError('interface gone')

    monkeypatch.setattr(can, 'Bus', no_bus)
    graph.driver.receiver.bus.shutdown()         # pull the bus from under the driver
    assert graph.spin_until(lambda: graph.level('CAN bus') == graph.level('left') == DiagnosticStatus.ERROR)
    assert values_of(graph.status('CAN bus')[-1])['state'] == 'reopening'
    assert 'interface gone' in values_of(graph.status('CAN bus')[-1])['last_error']
    monkeypatch.undo()
    before = len(graph.wrenches['left'])
    assert graph.spin_until(lambda: len(graph.wrenches['left']) > before + 100)
    assert graph.spin_until(lambda: graph.level('left') == DiagnosticStatus.OK)
    bus = values_of(graph.status('CAN bus')[-1])
    assert bus['state'] == 'open' and int(bus['reopens']) >= 1 and int(bus['recv_errors']) >= 1
    assert int(bus['open_failures']) >= 1


def test_a_sensor_that_stops_turns_error(graphs):
    graph = graphs(SRI, driver=[Parameter('timeout', value=0.3)])
    assert graph.spin_for_samples(50)
    graph.emulator.loop.stop()
    assert graph.spin_until(lambda: all(graph.level(h) == DiagnosticStatus.ERROR for h in ('left', 'right')))
    assert graph.level('CAN bus') == DiagnosticStatus.OK


@pytest.fixture(scope='module')
def recorded_run(ros, tmp_path_factory):
    """A live ATI run with noise, recorded by python-can loggers as .asc, .blf and .log at once.

    The recording bus queues every frame during the run; after the emulator has stopped, the queue is
    written to the loggers, so the log holds every frame of the run (a Notifier could lag and lose its
    backlog on stop).
    """
    folder = tmp_path_factory.mktemp('canlogs')
    channel = unique_channel()
    recorder = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    paths = {suffix: folder / f'run{suffix}' for suffix in ('.asc', '.blf', '.log')}
    graph = Graph(ATI, scene=scenario(noise={'force': 0.5, 'torque': 0.02, 'seed': 3}), channel=channel)
    try:
        assert graph.spin_for_samples(600)
    finally:
        graph.emulator.loop.stop()
        live = {h: [tuple(wrench_of(m)) for m in v] for h, v in graph.wrenches.items()}
        graph.close()
        loggers = [can.Logger(str(p)) for p in paths.values()]
        while (msg := recorder.recv(0)) is not None:
            for logger in loggers:
                logger(msg)
        for logger in loggers:
            logger.stop()
        recorder.shutdown()
    return paths, live


@pytest.mark.parametrize('suffix, realtime', [('.asc', True), ('.blf', True), ('.log', True), ('.blf', False)])
def test_log_file_replay_gives_the_live_wrenches(graphs, recorded_run, suffix, realtime):
    """At recorded speed the subscriber gets (nearly) every live wrench again; as fast as possible,
    the driver decodes every recorded sample and what reaches the best-effort subscriber is live data."""
    paths, live = recorded_run
    graph = graphs(ATI, with_emulator=False, log_file=paths[suffix],
                   driver=[Parameter('log_realtime', value=realtime)])
    assert graph.spin_until(lambda: graph.driver.receiver.state == 'finished', timeout=30.0)
    graph.spin_until(lambda: False, timeout=0.3)
    assert graph.driver.receiver.decoder.counters.commands_seen > 0     # the recorded poll requests
    for handle in ('left', 'right'):
        replayed = {tuple(wrench_of(m)) for m in graph.wrenches[handle]}
        recorded = set(live[handle])
        assert len(recorded) > 500                                      # noise: every sample differs
        assert graph.driver.sensors[handle].counters.samples >= len(recorded)
        if realtime:
            assert len(recorded & replayed) >= 0.95 * len(recorded), (len(recorded), len(replayed))
        else:
            assert len(recorded & replayed) > 0.3 * len(recorded)


def run_module(module: str, *args: str, timeout=60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get('PYTHONPATH', '')]))
    return subprocess.run([sys.executable, '-m', module, *args], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.mark.parametrize('node, params, name', [
    ('can_driver_node', {'right.base_id': 1}, 'right.base_id'),
    ('can_driver_node', {'profile': 'no_such_profile.yaml'}, 'profile'),
    ('can_driver_node', {'timeout': -1.0}, 'timeout'),
    ('can_driver_node', {'left.sign': [1.0, 1.0, 1.0, 1.0, 1.0, 0.5]}, 'left.sign'),
    ('can_driver_node', {'left.base_id': 'zero'}, 'left.base_id'),
    ('can_driver_node', {'interface': 'no_such_interface'}, 'interface'),
    ('can_driver_node', {'bitrate': 0}, 'bitrate'),
    ('loadcell_emulator', {'scenario': 'no_such_scenario.yaml'}, 'scenario'),
    ('loadcell_emulator', {'interface': 'no_such_interface'}, 'interface'),
    ('loadcell_emulator', {'rate_hz': float('inf')}, 'rate_hz'),
    ('can_driver_node', {'rate_hz': float('inf')}, 'rate_hz'),
    ('can_driver_node', {'left.baseid': 0}, 'left.baseid'),          # a typo: unknown parameter
    ('loadcell_emulator', {'right.base_idd': 16}, 'right.base_idd'),
])
def test_invalid_parameters_stop_the_node_with_one_line_naming_them(tmp_path, node, params, name):
    import yaml
    nested: dict = {}
    for key, value in params.items():
        *parents, leaf = key.split('.')
        target = nested
        for parent in parents:
            target = target.setdefault(parent, {})
        target[leaf] = value
    params_file = tmp_path / 'bad.yaml'
    params_file.write_text(yaml.safe_dump({node: {'ros__parameters': {
        'channel': unique_channel(), **nested}}}))
    done = run_module(f'walker_dynamics.nodes.{node}', '--ros-args', '--params-file', str(params_file))
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    lines = [line for line in output.splitlines() if name in line]
    assert len(lines) == 1 and '[FATAL]' in lines[0], output
    assert 'Traceback' not in output


def test_executables_have_help_where_ros2_run_finds_them(colcon_install):  # noqa: F811 - fixture
    for name in ('can_driver_node', 'loadcell_emulator'):
        exe = colcon_install.executable(name)
        done = subprocess.run([str(exe), '--help'], env=colcon_install.env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert 'left.base_id' in done.stdout and 'profile' in done.stdout
    share = colcon_install.prefix / 'share' / 'walker_dynamics' / 'config'
    for config in (SRI, ATI, 'can_profile_sri_m8123b2.dbc', 'can_driver.yaml'):
        assert (share / config).is_file(), config


def socketcan_channel() -> str | None:
    """'vcan0' when the kernel has SocketCAN and the interface exists, else None."""
    if not Path('/sys/class/net/vcan0').exists():
        return None
    try:
        can.Bus(interface='socketcan', channel='vcan0').shutdown()
    except (OSError, can.CanError):
        return None
    return 'vcan0'


@pytest.mark.skipif(socketcan_channel() is None,
                    reason='no SocketCAN vcan0 on this kernel (needs modprobe vcan; ip link add vcan0 type vcan)')
def test_socketcan_vcan_end_to_end(ros):
    common = [Parameter('interface', value='socketcan'), Parameter('channel', value='vcan0')]
    emulator = LoadCellEmulatorNode(scenario=scenario(), parameter_overrides=common)
    driver = CanDriverNode(parameter_overrides=common)
    probe = rclpy.create_node('vcan_probe')
    got = []
    probe.create_subscription(WrenchStamped, '/walker/left_handle/wrench', got.append,
                              QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
    executor = SingleThreadedExecutor()
    for node in (emulator, driver, probe):
        executor.add_node(node)
    try:
        assert spin_until(probe, lambda: len(got) >= 50, 10.0, executor)
        assert np.allclose(wrench_of(got[-1]), LEFT, rtol=1e-6)
    finally:
        for node in (emulator, driver, probe):
            node.destroy_node()
        executor.shutdown()


def test_published_wrenches_are_never_nan_even_for_nan_on_the_wire(graphs):
    graph = graphs(SRI, scene=scenario(faults=[{'kind': 'garbage', 'handle': 'right', 'at': 0.0, 'duration': 100}]))
    assert graph.spin_for_samples(100)
    assert graph.driver.sensors['right'].counters.nonfinite > 50
    assert all(math.isfinite(v) for m in graph.wrenches['right'] for v in wrench_of(m))


@pytest.mark.parametrize('realtime', [False, True])
def test_a_log_with_nan_and_inf_receive_times_is_replayed_without_a_crash(graphs, tmp_path, realtime):
    """Before, every later stamp became NaN and publish_samples raised (and at
    recorded speed can.MessageSync slept forever on the Inf time)."""
    log = tmp_path / 'bad_stamps.log'
    lines = []
    for k in range(300):
        t = 1000.0 + 0.001 * k
        first = 'inf' if k == 150 else f'{t:.6f}'
        last = {100: 'nan', 151: '-inf'}.get(k, f'{t + 0.0001:.6f}')       # the frame that closes a sample
        lines.append(f'({first}) vcan0 025#{bytes(8).hex().upper()}')
        lines.append(f'({last}) vcan0 026#{(bytes(6) + k.to_bytes(2, "little")).hex().upper()}')
    log.write_text('\n'.join(lines) + '\n')
    graph = graphs(ATI, with_emulator=False, log_file=log,
                   driver=[Parameter('log_realtime', value=realtime), Parameter('right.enabled', value=False)])
    assert graph.spin_until(lambda: graph.driver.receiver.state == 'finished', timeout=20.0)
    graph.spin_until(lambda: False, timeout=0.3)
    counters = graph.driver.sensors['left'].counters
    assert counters.bad_stamp == 3 and counters.samples == 297
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in graph.wrenches['left']]
    assert stamps and all(math.isfinite(s) and s > 0 for s in stamps)
    assert graph.spin_until(lambda: graph.status('left') and values_of(graph.status('left')[-1])['bad_stamp'] == '3')


def test_a_power_cycled_streaming_sensor_is_started_again(graphs):
    """A rebooted SRI board is silent until started; the driver re-sends start."""
    graph = graphs(SRI, driver=[Parameter('timeout', value=0.3)])
    assert graph.spin_for_samples(50)
    device = graph.emulator.device
    device.power('left', False)
    assert graph.spin_until(lambda: graph.level('left') == DiagnosticStatus.ERROR)
    graph.spin_until(lambda: False, timeout=0.5)                     # off for a while: the backoff grows
    count = len(graph.wrenches['left'])
    device.power('left', True)
    powered = time.monotonic()
    assert graph.spin_until(lambda: len(graph.wrenches['left']) > count, timeout=5.0)
    recovery = time.monotonic() - powered
    assert recovery < 1.0, recovery
    assert graph.spin_until(lambda: graph.level('left') == DiagnosticStatus.OK)
    restarts = int(values_of(graph.status('left')[-1])['restarts'])
    assert restarts >= 2 and graph.driver.commander.restarts['right'] == 0


@pytest.mark.parametrize('path, value, key', [
    ('frames[0].signals[0].divisor', 0, 'frames[0].signals[0].divisor'),
    ('frames[0].signals[0].scale', True, 'frames[0].signals[0].scale'),
    ('axes', ['Fx', 'Fy', 'Fz', 'Tx', 'Ty', 'status'], 'axes[5]'),
    ('calibration', [[0.0] * 6] * 6, 'calibration'),
])
def test_a_malformed_profile_stops_the_node_with_one_line_naming_the_key(tmp_path, path, value, key):
    """One FATAL line naming the profile key, exit code 2, no traceback."""
    import yaml
    from test_can_faults import _with
    profile = tmp_path / 'bad_profile.yaml'
    profile.write_text(yaml.safe_dump(_with(path, value)))
    params_file = tmp_path / 'params.yaml'
    params_file.write_text(yaml.safe_dump({'can_driver_node': {'ros__parameters': {
        'channel': unique_channel(), 'profile': str(profile), 'left': {'base_id': 32}, 'right': {'base_id': 48}}}}))
    done = run_module('walker_dynamics.nodes.can_driver_node', '--ros-args', '--params-file', str(params_file))
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    lines = [line for line in output.splitlines() if key in line]
    assert len(lines) == 1 and '[FATAL]' in lines[0] and "'profile'" in lines[0], output
    assert 'Traceback' not in output
