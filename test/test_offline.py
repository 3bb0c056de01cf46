"""offline: the model over the shipped sample bag equals the stored golden output; damaged bags are
reported and the rest is processed; the command writes bag, CSV, plots and summary, or nothing at all
(failure, Ctrl-C)."""
import csv
import dataclasses
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from std_msgs.msg import String

from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.exit_codes import EXIT_INTERRUPTED
from walker_dynamics.interface.messages import ODOMETRY_TOPIC, WRENCH_TOPICS
from walker_dynamics.processes import start, stop
from walker_dynamics.tools.demo.demo import DEFAULT_PARAMS
from walker_dynamics.tools.offline import offline_run
from walker_dynamics.tools.offline.events import summarize
from walker_dynamics.tools.offline.offline import main
from walker_dynamics.tools.offline.offline_run import load_settings, run
from walker_dynamics.tools.offline.table_csv import read_csv
from walker_dynamics.tools.offline.ticks import INTEGER_COLUMNS

pytestmark = pytest.mark.usefixtures('compiled_kernels')

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
GOLDEN = REPO / 'test' / 'data' / 'sample_golden.csv'
PARAMS = [REPO / 'config' / name for name in DEFAULT_PARAMS]  # as the sample was recorded
GOLDEN_PARAMS = [*PARAMS, REPO / 'config' / 'quasi_static.yaml']
"""The golden output is the model without load transfer (z1 = z2 = 0), bit for bit the model before z1, z2."""
LEFT = WRENCH_TOPICS['left']
PARAM_ARGS = ['--params', *map(str, GOLDEN_PARAMS)]
# Same inputs, same code, same machine type: only floating-point summation order could differ.
RTOL, ATOL = 1e-9, 1e-9


@pytest.fixture(scope='module')
def settings():
    return load_settings(GOLDEN_PARAMS)


@pytest.fixture(scope='module')
def sample_run(settings):
    return run(SAMPLE, settings)


def test_sample_bag_is_small_and_has_both_handles():
    size = sum(p.stat().st_size for p in SAMPLE.iterdir())
    assert size <= 2 * 1024 * 1024
    with BagReader(SAMPLE) as bag:
        assert {t: bag.topics[t].msgtype for t in WRENCH_TOPICS.values()} == {
            t: 'geometry_msgs/msg/WrenchStamped' for t in WRENCH_TOPICS.values()}
        assert min(bag.topics[t].count for t in WRENCH_TOPICS.values()) > 5 * bag.duration_ns / 1e9


def test_offline_equals_the_golden_output(sample_run, settings):
    golden = read_csv(GOLDEN)  # every few ticks of the reference run
    rows = np.isin(sample_run.table['stamp_ns'], golden['stamp_ns'])
    table = {name: values[rows] for name, values in sample_run.table.items()}
    assert len(table['t']) == len(golden['t']) > 0.15 * len(sample_run.table['t'])
    # A walker held at rest is statically indeterminate (five contacts, four coordinates): its λ are
    # fixed only through the regularization (1e-10), i.e. by a system of condition ~1/regularization,
    # so a change in the last bits of the linear algebra moves them by up to eps/regularization times
    # the forces involved (the weight): 2e-4 N. The golden run predates storing the factor's diagonal
    # inverted; moving rows agree to 3e-13, held rows' λ1 by 6.6e-7 N.
    p = settings.params
    held = (golden['v_forward'] == 0.0) & (golden['v_left'] == 0.0) & (golden['yaw_rate'] == 0.0)
    held_atol = np.finfo(float).eps / p.regularization * (p.m1 + p.m2) * p.g
    assert 0 < held.sum() < 0.3 * len(held)
    for name, expected in golden.items():
        if name in INTEGER_COLUMNS:
            np.testing.assert_array_equal(table[name], expected, err_msg=name)
        elif name in ('lambda1', 'lambda2'):
            np.testing.assert_allclose(table[name][~held], expected[~held], rtol=RTOL, atol=ATOL, err_msg=name)
            np.testing.assert_allclose(table[name][held], expected[held], rtol=0.0, atol=held_atol, err_msg=name)
        else:
            np.testing.assert_allclose(table[name], expected, rtol=RTOL, atol=ATOL, err_msg=name)


def integer_columns_as_text(path: Path) -> dict[str, list[str]]:
    """The CSV fields of the integer columns in ``path``, as written."""
    with open(path, newline='', encoding='utf-8') as stream:
        rows = list(csv.DictReader(stream))
    return {name: [row[name] for row in rows] for name in INTEGER_COLUMNS if name in rows[0]}


def assert_written_as_integers(path: Path) -> None:
    columns = integer_columns_as_text(path)
    assert 'slip_mode' in columns and 'stamp_ns' in columns
    for name, fields in columns.items():
        assert all(re.fullmatch(r'-?[0-9]+', field) for field in fields), (name, fields[:3])


def test_the_golden_output_holds_integer_columns_as_integers():
    assert_written_as_integers(GOLDEN)


def test_sample_run_pushes_forward_and_turns_both_ways(sample_run):
    table = sample_run.table
    s = summarize(table, sample_run.settings.runner.period)
    assert table['x'][-1] > 1.0 and s.max_speed > 0.3          # the push moved it forward (odom +x)
    assert s.distance >= s.displacement > 1.0
    assert table['yaw_rate'].max() > 0.1 and table['yaw_rate'].min() < -0.1  # turned left and right
    assert sample_run.issues == [] and sample_run.unpublishable == 0
    for handle in ('left', 'right'):
        counters = sample_run.counters.handles[handle]
        assert counters.received == counters.accepted > 0


def test_sample_run_slides_sideways_and_lifts_a_wheel(sample_run):
    """The shove slides the rear axle (friction at its limit), the lean lifts a wheel (N < 0)."""
    table = sample_run.table
    s = summarize(table, sample_run.settings.runner.period)
    assert s.rear_sliding_time + s.caster_sliding_time > 0.2 and s.lift_off_times
    sliding = (table['slip_mode'].astype(int) & 1) != 0
    limit = sample_run.settings.params.mu_n * (np.maximum(table['N2'], 0) + np.maximum(table['N3'], 0))
    np.testing.assert_allclose(np.abs(table['lambda1'][sliding]), limit[sliding], rtol=1e-6, atol=1e-6)
    assert min(s.min_normal) < 0.0


def damaged_copy(path: Path, *, gap=None, back_at=None, foreign=False, storage='mcap', cut_at=None,
                 transform=None):
    """The sample bag rewritten with a gap (start, end s: left-handle messages removed), one header
    stamp set 10 ms back at ``back_at`` s, a foreign topic, the left message at ``cut_at`` s cut to
    30 bytes, and/or every message's bytes passed through ``transform``."""
    with BagReader(SAMPLE) as source, BagWriter(path, storage=storage) as target:
        for topic in WRENCH_TOPICS.values():
            target.add_topic(topic, WrenchStamped, source.topics[topic].qos)
        if foreign:
            target.add_topic('/chatter', String)
        t0, moved, cut = source.start_ns, False, False
        for message in source.messages({t: WrenchStamped for t in WRENCH_TOPICS.values()}):
            rel = (message.time_ns - t0) / 1e9
            data = message.data
            if gap and message.topic == LEFT and gap[0] <= rel < gap[1]:
                continue
            if back_at is not None and not moved and message.topic == LEFT and rel >= back_at:
                msg = message.decode()
                stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec - 10_000_000
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
                data, moved = msg, True
            if cut_at is not None and not cut and message.topic == LEFT and rel >= cut_at:
                data, cut = data[:30], True
            if transform is not None:
                data = transform(data)
            if foreign and message.time_ns == t0:
                target.write('/chatter', String(data='not a wrench'), message.time_ns)
            target.write(message.topic, data, message.time_ns)
    return path


def test_gap_out_of_order_and_foreign_topic_are_reported_and_the_rest_processed(
        tmp_path, settings, sample_run):
    bag = damaged_copy(tmp_path / 'damaged', gap=(5.0, 5.6), back_at=8.0, foreign=True)
    result = run(bag, settings)
    text = '\n'.join(result.issues)
    assert 'gap' in text and LEFT in text and 'no message for 0.6' in text
    assert '[out_of_order]' in text
    assert result.foreign == {'/chatter': 1}
    left = result.counters.handles['left']
    assert left.out_of_order == 1 and left.received == left.accepted + 1
    # the whole bag was still processed: to the same last tick, about as many ticks (the clock of the
    # gap comes from the right handle alone, so a tick or two merge differently)
    assert result.table['stamp_ns'][-1] == sample_run.table['stamp_ns'][-1]
    assert abs(len(result.table['t']) - len(sample_run.table['t'])) <= 5
    stale = result.table['stale_left'] > 0
    assert stale.any() and not sample_run.table['stale_left'].any()  # the gap outlasted input_timeout
    # before the gap both runs are the same
    before = np.count_nonzero(result.table['t'] < 4.99)  # the tick at the gap's start differs
    np.testing.assert_array_equal(result.table['x'][:before], sample_run.table['x'][:before])


def test_an_undecodable_message_is_reported_and_the_rest_processed(tmp_path, settings, sample_run):
    bag = damaged_copy(tmp_path / 'corrupt', cut_at=3.0)
    result = run(bag, settings)
    assert len(result.issues) == 1 and result.issues[0].startswith(f'[undecodable] {LEFT}: ')
    left, clean = result.counters.handles['left'], sample_run.counters.handles['left']
    assert left.received == left.accepted == clean.received - 1
    assert result.table['stamp_ns'][-1] == sample_run.table['stamp_ns'][-1]


def test_a_big_endian_bag_gives_the_same_run(tmp_path, settings, sample_run):
    """Bags from a big-endian machine (CDR big endian encapsulation) decode to the same samples."""
    from test_cdr import big_endian
    result = run(damaged_copy(tmp_path / 'big', transform=big_endian), settings)
    assert result.issues == []
    for name in ('stamp_ns', 'x', 'y', 'yaw', 'N1', 'lambda1'):
        np.testing.assert_array_equal(result.table[name], sample_run.table[name])


def test_truncated_bag_is_processed_up_to_the_damage(tmp_path, settings, sample_run):
    bag = damaged_copy(tmp_path / 'cut', storage='mcap')
    data_file = next(bag.glob('*.mcap'))
    data_file.write_bytes(data_file.read_bytes()[:int(data_file.stat().st_size * 0.6)])
    result = run(bag, settings)
    assert any(line.startswith('[truncated]') and data_file.name in line for line in result.issues)
    n = len(result.table['t'])
    assert 0.4 * len(sample_run.table['t']) < n < 0.7 * len(sample_run.table['t'])
    # what survived gives exactly the clean run's ticks up to shortly before the cut
    for name in ('stamp_ns', 'x', 'y', 'yaw', 'N1'):
        np.testing.assert_array_equal(result.table[name][:n - 1], sample_run.table[name][:n - 1])


def test_offline_command_writes_bag_csv_plots_and_summary(tmp_path, capsys, sample_run):
    out = tmp_path / 'out'
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--csv', '--params', *map(str, GOLDEN_PARAMS)]) == 0
    printed = capsys.readouterr().out
    assert 'model_output/ (bag), model_output.csv, *.png, summary.txt' in printed
    assert 'distance' in printed and 'lift-off events' in printed and 'min N' in printed
    assert (out / 'summary.txt').read_text().strip() == printed.strip()
    for png in ('trajectory.png', 'timeline.png'):
        assert (out / png).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and (out / png).stat().st_size > 20_000
    table = read_csv(out / 'model_output.csv')
    np.testing.assert_array_equal(table['x'], sample_run.table['x'])
    assert_written_as_integers(out / 'model_output.csv')
    written = {name for name in INTEGER_COLUMNS if name in table}    # the observer's counts only with --observer
    assert set(integer_columns_as_text(out / 'model_output.csv')) == written and 'obs_applied' not in written
    for name in written:
        np.testing.assert_array_equal(table[name], sample_run.table[name], err_msg=name)
    assert table['slip_mode'].max() > 0  # the columns carry the run's values, not only zeros
    with BagReader(out / 'model_output') as bag:
        assert bag.topics[ODOMETRY_TOPIC].count == len(sample_run.table['t'])
        assert {'/walker/caster_joint', '/walker/normal_forces', '/walker/constraint_forces',
                '/walker/slip_mode', '/diagnostics'} <= set(bag.topics)
        odometry = [m.decode() for m in bag.messages() if m.topic == ODOMETRY_TOPIC]
    assert odometry[-1].pose.pose.position.x == sample_run.table['x'][-1]
    assert odometry[-1].header.frame_id == 'odom' and odometry[-1].child_frame_id == 'base_link'


def test_without_csv_the_run_writes_the_bag_and_summary_and_says_so(tmp_path, capsys, sample_run):
    out = tmp_path / 'out'
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--no-plots', *PARAM_ARGS]) == 0
    assert sorted(p.name for p in out.iterdir()) == ['model_output', 'summary.txt']
    assert 'outputs in' in capsys.readouterr().out
    assert 'model_output/ (bag), summary.txt' in (out / 'summary.txt').read_text()
    with BagReader(out / 'model_output') as bag:
        assert bag.topics[ODOMETRY_TOPIC].count == len(sample_run.table['t'])


def test_a_missing_bag_is_exit_1_and_leaves_nothing_behind(tmp_path, capsys):
    out = tmp_path / 'o1'
    assert main([str(tmp_path / 'missing'), '--out', str(out), '--quiet', *PARAM_ARGS]) == 1
    assert 'no such bag' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('line, bad, name', [
    ('mu_n: 0.6', 'mu_n: -0.6', 'mu_n'),                                    # the model's parameters
    ('rate_hz: 200.0', 'rate_hz: 0.0', 'rate_hz'),                          # the runner's settings
    ('diagnostics_period: 1.0', 'diagnostics_period: 0.0', 'diagnostics_period'),  # the node's own
])
def test_an_invalid_parameter_is_exit_2_naming_it_and_writes_nothing(tmp_path, capsys, line, bad, name):
    params = tmp_path / 'bad.yaml'
    assert line in PARAMS[0].read_text()
    params.write_text(PARAMS[0].read_text().replace(line, bad))
    out = tmp_path / 'o2'
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--params', str(params)]) == 2
    assert name in capsys.readouterr().err
    assert not out.exists()


def test_a_programming_error_is_not_reported_as_an_invalid_parameter(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError('a bug, not a parameter')

    monkeypatch.setattr(offline_run, 'run', broken)
    with pytest.raises(ValueError, match='a bug'):
        main([str(SAMPLE), '--out', str(tmp_path / 'out'), '--quiet', '--no-plots', *PARAM_ARGS])
    assert list(tmp_path.iterdir()) == []


def test_earlier_outputs_are_kept_unless_overwrite_is_given(tmp_path, capsys, sample_run):
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'model_output.csv').write_text('an earlier run')
    (out / 'notes.txt').write_text('not an output of offline')
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--no-plots', *PARAM_ARGS]) == 2
    error = capsys.readouterr().err
    assert '--overwrite' in error and 'model_output.csv' in error
    assert (out / 'model_output.csv').read_text() == 'an earlier run'
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--no-plots', '--overwrite', '--csv', *PARAM_ARGS]) == 0
    np.testing.assert_array_equal(read_csv(out / 'model_output.csv')['x'], sample_run.table['x'])
    assert (out / 'notes.txt').read_text() == 'not an output of offline'
    assert sorted(p.name for p in out.iterdir()) == [
        'model_output', 'model_output.csv', 'notes.txt', 'summary.txt']  # no staging left behind


def test_a_failure_half_way_leaves_no_partial_output_and_earlier_outputs_as_they_were(
        tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError('disk full')

    monkeypatch.setattr(offline_run, 'write_csv', broken)  # after the output bag, before the summary
    fresh = tmp_path / 'fresh'
    with pytest.raises(OSError, match='disk full'):
        main([str(SAMPLE), '--out', str(fresh), '--quiet', '--no-plots', '--csv', *PARAM_ARGS])
    assert list(tmp_path.iterdir()) == []
    earlier = tmp_path / 'earlier'
    earlier.mkdir()
    (earlier / 'summary.txt').write_text('an earlier run')
    with pytest.raises(OSError, match='disk full'):
        main([str(SAMPLE), '--out', str(earlier), '--quiet', '--no-plots', '--overwrite', '--csv', *PARAM_ARGS])
    assert [p.name for p in earlier.iterdir()] == ['summary.txt']
    assert (earlier / 'summary.txt').read_text() == 'an earlier run'


HELD_OFFLINE = """
import sys, time
from walker_dynamics.tools.offline import offline, offline_run
write = offline_run.write_outputs
def held(*args, **kwargs):   # the output bag half written in the staging directory, then a pause
    write(*args, **kwargs)
    print('held', file=sys.stderr, flush=True)
    time.sleep(60)
offline_run.write_outputs = held
sys.exit(offline.main())
"""
"""``offline`` (its arguments follow) stopping for a minute once the output bag is written: a Ctrl-C then
lands in the middle of the run whatever the machine's speed."""
HELD_PREDICTING = """
import sys, time
from walker_dynamics.engine import lookahead
from walker_dynamics.tools.offline import offline
arguments, taken = lookahead.Predictor.kernel_args, []
def held(self, *args, **kwargs):   # the 20th prediction's rate, kernels in flight on the worker threads
    taken.append(args)
    if len(taken) == 20:
        print('held', file=sys.stderr, flush=True)
        time.sleep(60)
    return arguments(self, *args, **kwargs)
lookahead.Predictor.kernel_args = held
lookahead.prediction_workers = lambda: 3
sys.exit(offline.main())
"""
"""``offline --horizon`` (its arguments follow) stopping for a minute amid its predictions, made on three
worker threads whatever the machine's CPUs."""
HELD = {'bag written': (HELD_OFFLINE, []), 'predicting': (HELD_PREDICTING, ['--horizon'])}
"""Where a run is held for the signal: (script, its options)."""


@pytest.mark.parametrize('held', sorted(HELD))
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_ctrl_c_or_sigterm_exits_130_and_leaves_no_partial_output(tmp_path, signum, held):
    """Fault (SIGTERM): the default action killed the run at once (exit 143) and left its staging folder."""
    out, (script, options) = tmp_path / 'out', HELD[held]
    process = start([sys.executable, '-c', script, str(SAMPLE), '--out', str(out), '--no-plots', '--quiet',
                     *options, *PARAM_ARGS], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = iter(process.stderr.readline, '')               # a cold kernel cache announces its compile first
        assert 'held\n' in lines
        staging, = tmp_path.rglob('.offline-partial-*')               # the outputs so far, hidden
        assert staging.name.startswith('.offline-partial-') and (staging / 'model_output').is_dir()
        process.send_signal(signum)
        process.wait(timeout=30)
    finally:
        code = stop(process)
    printed, error = process.communicate()
    assert code == EXIT_INTERRUPTED, (printed, error)
    assert 'interrupted' in error and 'Traceback' not in error
    assert list(tmp_path.iterdir()) == []
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--no-plots', *PARAM_ARGS]) == 0


def test_help_needs_no_ros():
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.offline.offline', '--help'],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0 and '--out' in done.stdout and '--params' in done.stdout


def test_the_csv_is_what_the_csv_module_writes_and_reads_back_exactly(tmp_path):
    """write_csv joins the fields itself (a quarter faster): the same bytes as csv.writer, every float
    back bit for bit, NaN, ±Inf and −0.0 included."""
    import io

    from walker_dynamics.tools.offline.table_csv import write_csv
    values = np.random.default_rng(3).normal(size=(50, 3)) * 10.0 ** np.arange(-150, 150, 100)
    values[[1, 2, 3, 4], 0] = [np.nan, np.inf, -np.inf, -0.0]
    table = {'t': values[:, 0], 'x': values[:, 1], 'y': values[:, 2], 'slip_mode': np.arange(50) % 8,
             'stamp_ns': np.arange(50, dtype=np.int64) * 5_000_000 + 10**18}
    columns = ('t', 'stamp_ns', 'x', 'y', 'slip_mode')
    write_csv(table, tmp_path / 'out.csv', columns)
    expected = io.StringIO(newline='')
    writer = csv.writer(expected)
    writer.writerow(columns)
    writer.writerows(zip(*(list(map(repr, table[name].tolist())) for name in columns)))
    assert (tmp_path / 'out.csv').read_bytes() == expected.getvalue().encode('utf-8')
    with open(tmp_path / 'out.csv', newline='', encoding='utf-8') as stream:
        rows = list(csv.reader(stream))[1:]
    back = np.array([[float(row[0]), float(row[2]), float(row[3])] for row in rows])
    assert np.array_equal(back.view(np.int64), values.view(np.int64))


@pytest.mark.parametrize('case, message', [
    ('out under a file', 'cannot be created: '),
    ('out not writable', 'cannot be written'),
    ('broken.yaml', 'not valid YAML'),
    ('string.yaml', 'holds str, not a parameters file'),
    ('can_driver.yaml', 'has no model_node section (its sections: can_driver_node, '),
])
def test_an_unusable_out_or_params_file_is_one_line_and_exit_2_before_the_run(tmp_path, capsys, monkeypatch, case,
                                                                              message):
    """A staging-directory traceback, an rclpy RCLError traceback, or a params file
    without a model_node section silently read as "use walker.yaml" (exit 0)."""
    def no_run(*args, **kwargs):
        raise AssertionError('the run started')
    monkeypatch.setattr(offline_run, 'run', no_run)
    files = {'broken.yaml': 'model_node:\n  ros__parameters: {rate_hz: [1, \n', 'string.yaml': '"walker"\n',
             'can_driver.yaml': (REPO / 'config' / 'can_driver.yaml').read_text()}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    (tmp_path / 'a_file').write_text('')
    out = {'out under a file': tmp_path / 'a_file' / 'sub' / 'out', 'out not writable': Path('/proc/offline_out')}.get(
        case, tmp_path / 'out')
    params = [str(tmp_path / case)] if case in files else list(PARAM_ARGS[1:])
    assert main([str(SAMPLE), '--out', str(out), '--quiet', '--no-plots', '--params', *params]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith('offline: ') and '\n' not in err, err
    assert not out.exists()


def test_params_files_are_read_as_rcl_reads_them_without_rclpy(tmp_path, settings):
    """``/**`` and ``/model_node`` sections, in file order, nested names joined with dots."""
    overlay = tmp_path / 'overlay.yaml'
    overlay.write_text('/**:\n  ros__parameters: {max_force: 900.0}\n'
                       '/model_node:\n  ros__parameters:\n    model: {mu_n: 0.3}\n    left_handle:\n'
                       '      mounting_rotation: [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n')
    read = load_settings([*GOLDEN_PARAMS, overlay])
    assert read.runner.max_force == 900.0 and read.params.mu_n == 0.3
    assert read.runner.mounting['left'] == (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert dataclasses.replace(read.params, mu_n=settings.params.mu_n) == settings.params
