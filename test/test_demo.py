"""demo: the README's main command end to end (emulator → CAN → driver → model_node → bag → offline)."""
import csv
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.qos import qos_profile_sensor_data

from ros_fixtures import processes_mentioning
from walker_dynamics import processes
from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.bags.bulk import header_stamp_ns
from walker_dynamics.can.device import SKIPPED_LINE
from walker_dynamics.interface.messages import ODOMETRY_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS
from walker_dynamics.tools.demo.demo import DEFAULT_PARAMS, analysis_settings, sample_shares, skipped_samples
from walker_dynamics.tools.offline.offline_run import load_settings, run

pytestmark = pytest.mark.usefixtures('compiled_kernels')

LIVE_PROGRESS = 'demo ['
"""The start of the demo's progress line, printed from the first recorded sample of the live part on."""

REPO = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))


def own_params(tmp_path: Path) -> list[str]:
    """Copies of the demo's parameters files under tmp_path: every process started with them has
    tmp_path in its command line, so leftovers can be found."""
    copies = []
    for name in DEFAULT_PARAMS:
        shutil.copy(REPO / 'config' / name, tmp_path / name)
        copies.append(str(tmp_path / name))
    return copies


def recorded_late(bag: Path, out: Path, lag_s: float) -> Path:
    """The wrenches of ``bag`` as a recorder took them that fell behind the samples steadily, to ``lag_s``
    after their stamps at the end (bag time = stamp + 1 ms + lag_s · the share of the bag done)."""
    with BagReader(bag) as reader:
        messages = [(m.topic, m.data, header_stamp_ns(m.data)) for m in reader.messages({
            topic: WrenchStamped for topic in WRENCH_TOPICS.values()})]
    first, last = min(s for *_, s in messages), max(s for *_, s in messages)
    with BagWriter(out, storage='mcap') as writer:
        for topic in WRENCH_TOPICS.values():
            writer.add_topic(topic, WrenchStamped, qos_profile_sensor_data)
        late = sorted((stamp + 1_000_000 + int(lag_s * 1e9 * (stamp - first) / (last - first)), topic, data)
                      for topic, data, stamp in messages)
        writer.write_many([t for _, t, _ in late], [when for when, _, _ in late], [d for *_, d in late])
    return out


def test_the_demos_analysis_gives_the_walk_of_the_samples_however_late_the_recorder_took_them(tmp_path):
    """Fault: on a loaded machine the demo's recorder fell seconds behind the load cells; offline on its
    bag (input_delay 0) took each sample in the period it was received in, the handles went stale and the
    walk was 0.00-3.3 m instead of 8 m. ``analysis_settings`` waits as long as the bag lagged: the ticks
    of a recorder 4 s behind equal, bit for bit, those of one 1 ms behind (each sample in its period)."""
    params = [REPO / 'config' / name for name in DEFAULT_PARAMS]
    sample = REPO / 'test' / 'data' / 'sample_bag'
    prompt, late = recorded_late(sample, tmp_path / 'prompt', 0.0), recorded_late(sample, tmp_path / 'late', 4.0)
    reference = run(prompt, analysis_settings(prompt, params)).table    # every sample in its period
    behind = run(late, load_settings(params)).table                     # what the demo did before
    waited = run(late, analysis_settings(late, params)).table
    n = len(waited['t'])     # the bag's last input_delay holds no period end + delay: a few ticks fewer
    assert reference['x'].max() > 5.0 and behind['x'].max() < 0.5 * reference['x'].max()
    assert len(reference['t']) - 4 <= n <= len(reference['t'])
    for column in ('t', 'x', 'y', 'yaw', 'v_forward', 'N1', 'N2', 'N3', 'slip_mode'):
        np.testing.assert_array_equal(waited[column], reference[column][:n], err_msg=column)


def forward_lines(stream, into: queue.Queue) -> None:
    """Put every line of ``stream`` into ``into`` until the stream ends."""
    for line in stream:
        into.put(line)


def demo_command(tmp_path: Path, *extra: str) -> list[str]:
    return [sys.executable, '-m', 'walker_dynamics.tools.demo.demo', '--out', str(tmp_path / 'out'), '--quiet',
            '--params', *own_params(tmp_path), *extra]


def empty_home(tmp_path: Path) -> dict[str, str]:
    """ENV with an empty HOME: no kernel cache (nor any other cache) from earlier runs."""
    (tmp_path / 'home').mkdir()
    env = {key: value for key, value in ENV.items() if key not in ('WALKER_DYNAMICS_CACHE', 'XDG_CACHE_HOME')}
    return {**env, 'HOME': str(tmp_path / 'home')}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1200)   # a cold compile: ~1 min on an idle 2-core machine, far more on a shared one
def test_the_first_demo_on_an_empty_home_runs_the_whole_chain_at_the_load_cells_rate(tmp_path):
    """./run-demo.sh, the README's command, with an empty HOME (no compiled kernels): it waits while
    model_node compiles, records ≥ 98 % of the samples the load cells (500 Hz each) sent over the
    whole run, writes the plots and leaves nothing running."""
    done = subprocess.run([str(REPO / 'run-demo.sh'), '--out', str(tmp_path / 'out'), '--quiet', '--params',
                           *own_params(tmp_path)], cwd=tmp_path, env=empty_home(tmp_path), capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'demo: compiling the kernels of model_node: about' in done.stdout    # it said why it waits
    assert str(tmp_path / 'home' / '.cache' / 'walker_dynamics') in done.stdout
    out = tmp_path / 'out'
    for png in ('trajectory.png', 'timeline.png'):
        assert (out / 'offline' / png).stat().st_size > 20_000
        assert str(out / 'offline' / png) in done.stdout  # it says where the plots are
    assert 'distance' in done.stdout and 'time sliding' in done.stdout
    assert processes_mentioning(str(tmp_path)) == []
    with BagReader(out / 'demo_bag') as bag:
        counts = {name: info.count for name, info in bag.topics.items()}
        duration = bag.duration_ns / 1e9
        reporting = {status.name.split(':')[0] for message in bag.messages({'/diagnostics': DiagnosticArray})
                     for status in message.decode().status}
    shares = sample_shares(out / 'demo_bag', out / 'can_driver_with_emulator.log')
    for handle, (got, sent, span) in shares.items():  # the emulator → CAN → driver → bag chain kept up
        assert got >= 0.98 * sent and span > 15.0, (handle, got, sent, span)
        assert f'{handle} {got:,} of the {sent:,} samples sent' in done.stdout
    assert counts[ODOMETRY_TOPIC] > 100 * duration and counts[SLIP_MODE_TOPIC] > 100 * duration
    assert reporting == {'can_driver_node', 'model_node'}  # both report on /diagnostics (1 Hz: not counted,
    # a loaded machine delays their timers)
    summary = (out / 'offline' / 'summary.txt').read_text()
    assert summary in done.stdout.replace('\r', '')
    # the physics of the demo scenario on the wet floor: walks off, the shove slides the rear axle,
    # the lean lifts a wheel, the released walker ends at rest (test_simulate checks the same in the core)
    with open(out / 'offline' / 'model_output.csv', newline='', encoding='utf-8') as stream:
        rows = list(csv.DictReader(stream))
    x = np.array([float(r['x']) for r in rows])
    mode = np.array([int(float(r['slip_mode'])) for r in rows])
    chain_log = out / 'can_driver_with_emulator.log'
    skipped = skipped_samples(chain_log)   # sample times a starved emulator skipped: the scenario lacks them
    assert SKIPPED_LINE in chain_log.read_text() and (f'skipped {skipped} sample times' in done.stdout) == (skipped > 0)
    why = f'the emulated load cells skipped {skipped} sample times'
    assert x.max() > 5.0, why                              # m forward along odom +x
    assert np.any(mode & 1) and np.any(mode & 4), why      # rear axle slid; a wheel lifted
    assert abs(float(rows[-1]['v_forward'])) < 0.05 and mode[-1] == 0   # released: at rest, rolling


@pytest.mark.ros
@pytest.mark.slow
def test_ctrl_c_stops_the_demo_and_its_model_node(tmp_path):
    """Ctrl-C once the live part runs: its first progress line says the load cells' samples are recorded."""
    command = [part for part in demo_command(tmp_path) if part != '--quiet']
    demo = processes.start(command, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    lines = queue.Queue()
    reader = threading.Thread(target=forward_lines, args=(demo.stdout, lines), daemon=True)
    reader.start()
    output = []
    try:
        deadline = time.monotonic() + 120
        while not (output and output[-1].startswith(LIVE_PROGRESS)):
            assert demo.poll() is None, ''.join(output)
            try:
                output.append(lines.get(timeout=max(deadline - time.monotonic(), 0.0)))
            except queue.Empty:
                raise AssertionError('the live part never started:\n' + ''.join(output)) from None
        assert any('model_node' in p for p in processes_mentioning(str(tmp_path)))
        demo.send_signal(signal.SIGINT)
        demo.wait(timeout=30)
        reader.join(timeout=10)
    finally:
        if demo.poll() is None:
            demo.kill()
    while not lines.empty():
        output.append(lines.get())
    output = ''.join(output)
    assert demo.returncode == 130, output
    assert 'interrupted' in output
    assert processes_mentioning(str(tmp_path)) == []


def test_a_ctrl_c_lost_inside_a_finalizer_still_stops_the_demo(monkeypatch):
    """A CI failure: SIGINT landed in rclpy's ``Future.__del__``, Python dropped the
    KeyboardInterrupt, and the demo ran to the end with exit 0. The flag the loops check survives."""
    from walker_dynamics.tools.demo import demo_chain

    class Finalized:
        def __del__(self):
            demo_chain._on_ctrl_c(signal.SIGINT, None)

    lost = []
    monkeypatch.setattr(sys, 'unraisablehook', lambda unraisable: lost.append(unraisable.exc_type))
    monkeypatch.setattr(demo_chain.CtrlC, 'seen', False)
    demo_chain.CtrlC.check()  # no Ctrl-C yet: nothing happens
    Finalized()          # Ctrl-C inside a finalizer: Python drops its KeyboardInterrupt
    assert lost == [KeyboardInterrupt]
    with pytest.raises(KeyboardInterrupt):
        demo_chain.CtrlC.check()


@pytest.mark.parametrize('option, value', [('--profile', 'no_such_profile.yaml'),
                                           ('--scenario', 'no_such_scenario.yaml'),
                                           ('--sensor-rate', '0')])
def test_a_bad_option_is_one_line_naming_it_and_exit_2(tmp_path, option, value):
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.demo', '--out', str(tmp_path / 'out'),
                           option, value], capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 2, done.stdout + done.stderr
    assert 'Traceback' not in done.stderr
    assert [line for line in done.stderr.splitlines() if option in line and value in line]


def test_demo_help_needs_no_ros():
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.demo', '--help'], capture_output=True,
                          text=True, timeout=60, cwd=REPO, env=ENV)
    assert done.returncode == 0 and '--out' in done.stdout and '--scenario' in done.stdout
