"""replay: a bag into a real rclpy graph with /clock; a live model_node on sim time agrees with offline."""
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock

from ros_fixtures import running, spin_until
from walker_dynamics import processes
from walker_dynamics.bags import BagWriter
from walker_dynamics.interface.messages import WRENCH_TOPICS, array_to_wrench
from walker_dynamics.parameters import HANDLES
from walker_dynamics.scenario import Scenario
from walker_dynamics.tools.demo.demo import DEFAULT_PARAMS
from walker_dynamics.tools.offline.offline_run import load_settings, run

pytestmark = pytest.mark.usefixtures('compiled_kernels')

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
PARAMS = [REPO / 'config' / name for name in DEFAULT_PARAMS]  # as the sample was recorded
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))
MIN_IDENTICAL = 0.999   # share of offline's ticks published live with the same stamp and bit-identical values


@pytest.fixture
def probe():
    rclpy.init()
    node = Node('replay_probe')
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def replay_command(bag, *extra):
    return [sys.executable, '-m', 'walker_dynamics.tools.live.replay', str(bag), '--quiet', *extra]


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
    # then holds the last one (END_HOLD_S, every 50 ms): one lost sample cannot leave a node's clock short
    assert clocks.count(times[-1]) >= 3 and set(clocks[clocks.index(times[-1]):]) == {times[-1]}
    # a message comes before the clock reaches its bag time (DDS keeps the order on this machine)
    in_order = sum(next((v for k, v in events[i:] if k == 'clock'), None) == times[int(value)]
                   for i, (kind, value) in enumerate(events) if kind == 'wrench')
    assert in_order >= 0.9 * len(wrenches)


@pytest.fixture
def cpu_hog():
    """A busy loop on the other core for the test (the verdict must not depend on the machine's load)."""
    hog = processes.start([sys.executable, '-c', 'while True: pass'])
    yield hog
    hog.kill()
    hog.wait()


def compare(bag, tmp_path, *extra, extra_params=()) -> tuple[int, str]:
    """``compare BAG`` (docs/bags.md) with the sample's parameters; (exit code, its report)."""
    command = [sys.executable, '-m', 'walker_dynamics.tools.live.compare', str(bag),
               '--params', *map(str, [*PARAMS, *extra_params]), '--logs', str(tmp_path / 'logs'), *extra]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=REPO, env=ENV)
    print(done.stdout, done.stderr)
    return done.returncode, done.stdout


def identical_share(report: str, what: str = 'ticks') -> float:
    """The share of identical reference ticks (or predictions) in a compare report."""
    match = re.search(rf'^  {what} +(\d+) of (\d+) identical', report, re.MULTILINE)
    assert match, report
    identical, total = map(int, match.groups())
    assert total > 0
    return identical / total


def scenario_bag(path: Path, seconds: float, rate: float = 500.0, seed: int = 20) -> None:
    """A bag of both handles' wrenches at ``rate`` Hz: config/scenarios/demo.yaml played in a loop with
    its noise, header stamps on the sensor clock, receive times 0.5 ms to ~20 ms later (as a recorder
    sees a CAN chain on a busy machine), in order per handle."""
    scenario = Scenario.from_yaml(REPO / 'config' / 'scenarios' / 'demo.yaml')
    rng = np.random.default_rng(seed)
    t0 = 1_800_000_000.0
    rows = []
    for index, handle in enumerate(HANDLES):
        stamps = t0 + np.arange(int(seconds * rate)) / rate + index * 3e-4
        received = np.maximum.accumulate(stamps + 5e-4 + rng.gamma(2.0, 1e-3, len(stamps)))
        for stamp, time_s in zip(stamps.tolist(), received.tolist()):
            wrench = scenario.noisy_wrench_at((stamp - t0) % scenario.duration, rng)[index]
            rows.append((int(round(time_s * 1e9)), WRENCH_TOPICS[handle], stamp, wrench))
    rows.sort(key=lambda row: row[0])
    with BagWriter(path, storage='mcap') as bag:
        for handle in HANDLES:
            bag.add_topic(WRENCH_TOPICS[handle], WrenchStamped, qos_profile_sensor_data)
        for time_ns, topic, stamp, wrench in rows:
            bag.write(topic, array_to_wrench(wrench, stamp, 'cell'), time_ns)


def without_lookahead(tmp_path: Path) -> Path:
    """A parameters overlay that turns the look-ahead off (see the 10 s test for why)."""
    path = tmp_path / 'no_lookahead.yaml'
    path.write_text('model_node:\n  ros__parameters:\n    horizon_period: 0.0\n', encoding='utf-8')
    return path


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1500)   # a replay in real time on a loaded machine
def test_live_model_node_on_the_replayed_sample_gives_offlines_ticks_bit_for_bit(tmp_path, cpu_hog):
    """The sample bag replayed into model_node on sim time with a CPU hog on the other core:
    >= 99.9 % of offline's ticks published live with the same stamp and bit-identical pose, twist, N,
    λ and slip mode (look-ahead off: see the next test)."""
    code, report = compare(SAMPLE, tmp_path, '--min-share', str(MIN_IDENTICAL),
                           extra_params=[without_lookahead(tmp_path)])
    assert identical_share(report) >= MIN_IDENTICAL
    assert code == 0


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1500)   # a replay in real time on a loaded machine
def test_with_the_lookahead_on_live_predictions_and_ticks_equal_offlines(tmp_path, cpu_hog):
    """The same with the look-ahead on (model_node's default), over the whole sample, its slide and
    lift included: the predictions (paths, summaries) and the warning bits in the slip mode equal
    offline --horizon's. (Over its first 10 s only before: at 10.6 s one prediction from a sliding
    state took seconds of CPU, and with input_delay > 0 the node holds its ticks back for it.)"""
    code, report = compare(SAMPLE, tmp_path, '--min-share', str(MIN_IDENTICAL))
    assert identical_share(report) >= MIN_IDENTICAL and identical_share(report, 'predictions') >= MIN_IDENTICAL
    assert code == 0


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1500)   # a replay in real time on a loaded machine
def test_live_model_node_on_a_replayed_60_s_bag_gives_offlines_ticks_bit_for_bit(tmp_path, cpu_hog):
    scenario_bag(tmp_path / 'walk', 60.0)
    code, report = compare(tmp_path / 'walk', tmp_path, '--min-share', str(MIN_IDENTICAL),
                           extra_params=[without_lookahead(tmp_path)])
    assert identical_share(report) >= MIN_IDENTICAL
    assert code == 0
    assert int(re.search(r'of (\d+) identical', report).group(1)) > 11_000    # the whole minute at 200 Hz


@pytest.mark.ros
def test_a_sample_later_than_the_input_delay_is_counted_late_and_the_run_completes(tmp_path):
    """The right handle's sample stamped at 1.0 s reaches the recorder (and so model_node) 0.6 s late,
    beyond input_delay 0.2 s: live and offline both count it late, hold it from then on, and agree."""
    t0 = 1_800_000_000.0
    rows = [(t0 + k / 100.0, 'left', t0 + k / 100.0) for k in range(300)]
    rows += [(t0 + k / 100.0 + 0.002, 'right', t0 + k / 100.0) for k in range(300) if not 100 < k < 160]
    rows = [(t0 + 1.601, handle, stamp) if (handle, stamp) == ('right', t0 + 1.0) else (time_s, handle, stamp)
            for time_s, handle, stamp in rows]
    rows.sort()
    with BagWriter(tmp_path / 'late', storage='mcap') as bag:
        for handle in HANDLES:
            bag.add_topic(WRENCH_TOPICS[handle], WrenchStamped, qos_profile_sensor_data)
        for time_s, handle, stamp in rows:
            bag.write(WRENCH_TOPICS[handle], array_to_wrench([0.0, 12.0, 0.0, 0.0, 0.0, 0.0], stamp, 'cell'),
                      int(round(time_s * 1e9)))
    settings = load_settings(PARAMS)
    overlay = tmp_path / 'delay.yaml'
    overlay.write_text('model_node:\n  ros__parameters:\n    input_delay: 0.2\n', encoding='utf-8')
    offline = run(tmp_path / 'late', load_settings([*PARAMS, overlay]))
    assert offline.counters.handles['right'].late == 1 and offline.counters.handles['left'].late == 0
    assert settings.runner.input_delay == 0.0        # the shipped default: no added latency
    code, report = compare(tmp_path / 'late', tmp_path, '--input-delay', '0.2')
    assert re.search(r'left \d+ received, 0 dropped, 0 late; right \d+ received, 0 dropped, 1 late', report)
    assert code == 0 and identical_share(report) == 1.0


class PacedTime:
    """monotonic() and sleep() of a replay without waiting, and its node, whose publishers record (wall s, bag
    time ns) of each message sent; the first message at or past ``stall_at`` s into the bag is held up by
    ``stall`` s, as a busy machine holds a process up."""

    def __init__(self, stall_at: float, stall: float):
        self.now, self.stall_at, self.stall = 1000.0, stall_at, stall
        self.bag_ns = 0                           # bag time of the message being played
        self.sent: list[tuple[float, int]] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds

    def messages(self, read):
        """``BagReader.messages`` (``read``) as the held-up replay reads them."""
        def held_up(reader, classes=None):
            for message in read(reader, classes):
                self.bag_ns = message.time_ns
                if self.stall and (message.time_ns - reader.start_ns) * 1e-9 >= self.stall_at:
                    self.now, self.stall = self.now + self.stall, 0.0
                yield message
        return held_up

    def create_publisher(self, msg_type, topic: str, qos) -> SimpleNamespace:
        return SimpleNamespace(publish=lambda data: topic == '/clock' or self.sent.append((self.now, self.bag_ns)))


def test_a_held_up_replay_goes_on_at_the_bags_pace_instead_of_catching_up_in_a_burst(monkeypatch):
    """Held up 0.5 s at 0.3 s into the sample bag, replay plays the rest 0.5 s later, at the bag's pace:
    nowhere does it send more than HELD_UP_S of the bag's time ahead of its pace. Before, it sent the
    0.5 s it was late at once, ~500 wrenches a best-effort queue may not hold: the live ticks
    differed from offline's."""
    from walker_dynamics.tools.live import replay

    paced = PacedTime(stall_at=0.3, stall=0.5)
    monkeypatch.setattr(replay, 'time', paced)
    monkeypatch.setattr(replay.BagReader, 'messages', paced.messages(replay.BagReader.messages))
    player = replay.Player(paced, str(SAMPLE), rate=1.0, topics=None, clock=True, progress=False)
    try:
        player.play_once()
    finally:
        player.close()
    wall, bag = np.array(paced.sent).T
    ahead = (bag - bag[0]) * 1e-9 - (wall - wall[0])       # s of bag time sent ahead of the pace so far
    assert len(wall) == 15901
    assert np.max(ahead - np.minimum.accumulate(ahead)) <= replay.HELD_UP_S + 1e-9
    assert len(player.pauses) == 1 and abs(player.pauses[0] - 0.5) < 1e-3


def test_replay_help_needs_no_ros():
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.live.replay', '--help'], capture_output=True,
                          text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 0 and '--rate' in done.stdout and '--loop' in done.stdout


def test_compare_help_needs_no_ros_and_a_missing_parameters_file_exits_2(tmp_path):
    command = [sys.executable, '-m', 'walker_dynamics.tools.live.compare']
    done = subprocess.run([*command, '--help'], capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 0 and '--reference' in done.stdout and '--input-delay' in done.stdout
    done = subprocess.run([*command, str(SAMPLE), '--params', str(tmp_path / 'nope.yaml')], capture_output=True,
                          text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 2 and 'nope.yaml' in done.stderr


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


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(900)    # three replays in real time on a loaded machine
def test_live_predictions_of_the_replayed_sample_come_every_period_under_a_cpu_hog(tmp_path, probe, cpu_hog):
    """The sample bag (a slide at ~10.6 s, a lift at ~13.1 s) replayed at 1x into model_node on sim time
    with the default look-ahead (every 0.05 s), three runs with a CPU hog on the other core: no two
    consecutive /walker/predicted_path stamps (sim time) are more than 0.15 s apart over the whole
    bag, and /diagnostics gives the predictions' time. Failed before: 1.97 s without a prediction in
    the first run, while one from the sample's sliding and lifting states ran; then now and then
    0.15-0.34 s, while a full pass of model_node's garbage collector walked numba's objects."""
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Path as PathMsg

    from walker_dynamics.interface.messages import DIAGNOSTICS_TOPIC, PREDICTED_PATH_TOPIC
    from walker_dynamics.tools.offline.offline_run import params_file_args
    stamps: list[float] = []
    dynamics: dict[str, str] = {}
    probe.create_subscription(PathMsg, PREDICTED_PATH_TOPIC,
                              lambda m: stamps.append(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec),
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    probe.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda m: dynamics.update(
        (v.key, v.value) for s in m.status if s.name.endswith('dynamics') for v in s.values),
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    node = [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', *params_file_args(PARAMS),
            '-p', 'use_sim_time:=true']
    with running(node, ENV, tmp_path / 'model_node.log'):
        assert spin_until(probe, lambda: probe.count_publishers(PREDICTED_PATH_TOPIC) > 0, 300), \
            (tmp_path / 'model_node.log').read_text()
        for attempt in range(3):
            stamps.clear()
            with running(replay_command(SAMPLE, '--wait-for-subscribers', '--delay', '0.5'), ENV,
                         tmp_path / f'replay_{attempt}.log') as replay:
                assert wait(replay, probe, 300) == 0
            spin_until(probe, lambda: False, 0.5)
            gaps = np.diff(stamps)
            assert len(stamps) > 250 and stamps[-1] - stamps[0] > 14.0, (attempt, len(stamps))
            worst = int(np.argmax(gaps))
            assert gaps[worst] <= 0.15, \
                f'run {attempt}: {gaps[worst]:.3f} s without a prediction after {stamps[worst]:.3f} s'
    assert int(dynamics['predictions']) > 750 and float(dynamics['prediction_time_last_ms']) > 0.0
    assert {'prediction_time_max_ms', 'predictions_skipped', 'stale_prediction_ticks'} <= set(dynamics)
