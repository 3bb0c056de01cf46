"""offline over many bags (tools.offline.batch, tools.offline.report, tools.offline.backends): a folder tree
of real bags with a damaged one and two of the same name; the fleet report's figures are the single-bag
runs'; --compare finds exactly the bags a parameter change moved; serial, --jobs 2 and a Dask LocalCluster
write the same outputs."""
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from std_msgs.msg import String

from walker_dynamics import optional
from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.interface.messages import DIAGNOSTICS_TOPIC, WRENCH_TOPICS
from walker_dynamics.tools.offline import events, offline, offline_run, output_dir, report
from walker_dynamics.tools.offline.batch import find_bags

pytestmark = pytest.mark.usefixtures('compiled_kernels')

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
PARAMS = [REPO / 'config' / 'walker.yaml']
WET = REPO / 'config' / 'wet_floor.yaml'
"""mu_n 0.15: the sample's walk slides sideways from 10.6 s on (not on the dry floor of walker.yaml)."""


def sliced_copy(path: Path, seconds: float) -> Path:
    """The sample bag's first ``seconds`` s, as a new mcap bag at ``path``."""
    with BagReader(SAMPLE) as source, BagWriter(path, storage='mcap') as target:
        for topic in WRENCH_TOPICS.values():
            target.add_topic(topic, WrenchStamped, source.topics[topic].qos)
        for message in source.messages():
            if message.time_ns - source.start_ns < seconds * 1e9:
                target.write(message.topic, message.data, message.time_ns)
    return path


def tree(root: Path) -> Path:
    """walker1/monday/walk (the sample), walker2/monday/walk (same name: its first 8 s), walker2/short.mcap
    (a bare file: the first 4 s), walker2/broken.mcap (not a bag), walker3/chatter (no wrenches)."""
    (root / 'walker1' / 'monday').mkdir(parents=True)
    shutil.copytree(SAMPLE, root / 'walker1' / 'monday' / 'walk')
    sliced_copy(root / 'walker2' / 'monday' / 'walk', 8.0)
    short = sliced_copy(root / 'short', 4.0)
    shutil.move(next(short.glob('*.mcap')), root / 'walker2' / 'short.mcap')
    shutil.rmtree(short)
    (root / 'walker2' / 'broken.mcap').write_bytes(b'not a bag at all' * 64)
    with BagWriter(root / 'walker3' / 'chatter', storage='mcap') as bag:
        bag.add_topic('/chatter', String)
        bag.write('/chatter', String(data='hello'), 1_000_000_000)
    return root


GOOD = ['walker1/monday/walk', 'walker2/monday/walk', 'walker2/short.mcap']
BAD = ['walker2/broken.mcap', 'walker3/chatter']


def batch(bags, out: Path, *extra, params=PARAMS) -> int:
    return offline.main([*map(str, bags), '--out', str(out), '--quiet', '--no-plots', '--csv',
                         '--params', *map(str, params), *extra])


@pytest.fixture(scope='module')
def fleet(tmp_path_factory):
    """The tree and a serial batch of it."""
    root = tree(tmp_path_factory.mktemp('fleet') / 'archive')
    out = root.parent / 'run'
    code = batch([root], out, '--jobs', '1')
    return root, out, code


def test_a_batch_runs_every_bag_of_a_tree_and_reports_the_broken_ones(fleet, capsys):
    root, out, code = fleet
    assert code == 1                                   # something failed
    rows = {row.bag: row for row in report.read_csv(out / report.REPORT_CSV)}
    assert sorted(rows) == sorted(GOOD + BAD)
    assert [name for name in GOOD if rows[name].failed] == []
    assert 'BagOpenError' in rows['walker2/broken.mcap'].error
    assert rows['walker3/chatter'].error.startswith('no handle wrenches')
    for name in GOOD:                                   # each in its own subfolder, as a single-bag run
        assert output_dir.existing_outputs(out / name) == ['model_output', 'model_output.csv', 'summary.txt']
    for name in BAD:
        assert not (out / name).exists()
    durations = {name: rows[name].duration for name in GOOD}
    assert durations['walker2/short.mcap'] < 4.0 < durations['walker2/monday/walk'] < 8.0 \
        < durations['walker1/monday/walk']            # the two 'walk' bags did not overwrite each other
    markdown = (out / report.REPORT_MD).read_text()
    assert '**failed**' in markdown and markdown.count('\n| walker') == 5


def test_the_report_figures_equal_the_single_bag_summaries(fleet):
    root, out, _ = fleet
    settings = offline_run.load_settings(PARAMS)
    rows = {row.bag: row for row in report.read_csv(out / report.REPORT_CSV)}
    for name in GOOD:
        single = offline_run.run(root / name, settings)
        s = events.summarize(single.table, settings.runner.period)
        row = rows[name]
        assert (row.duration, row.distance, row.max_speed, row.rear_sliding_time, row.caster_sliding_time,
                row.lift_offs, (row.min_n1, row.min_n2, row.min_n3)) == (
            s.duration, s.distance, s.max_speed, s.rear_sliding_time, s.caster_sliding_time,
            len(s.lift_off_times), s.min_normal)
        assert (row.end_x, row.end_y) == (single.table['x'][-1], single.table['y'][-1])
        with BagReader(root / name) as bag:
            assert row.start_ns == bag.start_ns
        assert row.dropped_samples == sum(c.dropped for c in single.counters.handles.values())
    assert rows['walker1/monday/walk'].lift_offs >= 1 and rows['walker1/monday/walk'].distance > 5.0


def test_compare_lists_exactly_the_bags_a_parameter_change_moved(fleet, tmp_path, capsys):
    """A wet floor (lower mu_n) makes the whole walk slide sideways from 10.6 s; the 8 s and 4 s slices end
    before that, so they move exactly as on the dry floor."""
    root, reference, _ = fleet
    out = tmp_path / 'wet'
    assert batch([root], out, '--jobs', '1', '--compare', str(reference), params=[*PARAMS, WET]) == 1
    rows = report.read_csv(out / report.REPORT_CSV)
    changed = [row.bag for row in rows if row.changed]
    assert changed == ['walker1/monday/walk'] and rows[0].bag == 'walker1/monday/walk'   # changed first
    assert 'rear slides 0 -> 1' in rows[0].changed and 'end moved' in rows[0].changed
    assert 'what changed' in capsys.readouterr().out


def outputs(out: Path) -> dict[str, object]:
    """Every file of a batch, bags as their messages; the wall-time figures (diagnostics' step times, the
    summary's run time) left out: they are the only things a run may not repeat; --out named OUT."""
    found = {}
    for path in sorted(out.rglob('*')):
        name = path.relative_to(out).as_posix()
        if path.is_file() and path.parent.name != 'model_output':
            text = path.read_bytes()
            if path.name == 'summary.txt':
                text = b'\n'.join(line for line in text.splitlines() if b'run in' not in line)
                text = text.replace(str(out).encode(), b'OUT')
            found[name] = text
        elif path.name == 'model_output':
            with BagReader(path) as bag:
                found[name] = [(m.topic, m.time_ns, _without_step_times(m) if m.topic == DIAGNOSTICS_TOPIC
                                else m.data) for m in bag.messages()]
    return found


def _without_step_times(message) -> list:
    array = message.decode()
    return [(s.name, s.level, s.message, [(v.key, v.value) for v in s.values if not v.key.startswith('step_time')])
            for s in array.status]


def test_serial_jobs_2_and_dask_write_the_same_outputs(fleet, tmp_path):
    distributed = pytest.importorskip('distributed')
    root, serial, _ = fleet
    assert batch([root], tmp_path / 'jobs2', '--jobs', '2') == 1
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert batch([root], tmp_path / 'dask', '--scheduler', cluster.scheduler_address) == 1
    expected = outputs(serial)
    assert len(expected) > 10
    assert outputs(tmp_path / 'jobs2') == expected
    assert outputs(tmp_path / 'dask') == expected
    assert (tmp_path / 'dask' / report.REPORT_CSV).read_bytes() == (serial / report.REPORT_CSV).read_bytes()


def test_scheduler_without_dask_is_one_line_exit_2(fleet, tmp_path, capsys, monkeypatch):
    root, _, _ = fleet
    find_spec = optional.importlib.util.find_spec
    monkeypatch.setattr(optional.importlib.util, 'find_spec',
                        lambda name, *a: None if name == 'distributed' else find_spec(name, *a))
    assert batch([root], tmp_path / 'x', '--scheduler', 'tcp://127.0.0.1:1') == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "pip install '.[fleet]'" in error
    assert not (tmp_path / 'x').exists()


def test_a_second_batch_into_the_same_out_needs_overwrite(fleet, capsys):
    root, out, _ = fleet
    before = (out / report.REPORT_CSV).read_bytes()
    assert batch([root], out, '--jobs', '1') == 2
    assert 'pass --overwrite' in capsys.readouterr().err
    assert (out / report.REPORT_CSV).read_bytes() == before


def test_bags_are_named_by_their_path_below_the_common_folder(tmp_path):
    root = tree(tmp_path / 'a')
    names = [job.name for job in find_bags([root / 'walker1', root / 'walker2', root / 'walker1' / 'monday' / 'walk'])]
    assert names == ['walker1/monday/walk', 'walker2/broken.mcap', 'walker2/monday/walk', 'walker2/short.mcap']
    assert np.all([Path(job.path).is_absolute() for job in find_bags([root])])


FAULTS_OF_RUNS = """
import resource, sys
from walker_dynamics.tools.offline import batch, offline_run
options = batch.BatchOptions(offline_run.load_settings(sys.argv[2:]), sys.argv[1], plots=False, overwrite=True)
job = batch.BagJob(%r, 'walk')
for run in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    assert not batch.run_bag(options, job).failed
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_a_process_running_bag_after_bag_reuses_its_memory_instead_of_faulting_it_in_again(tmp_path):
    """Fault: each bag's MB-sized buffers were mapped afresh and handed back to the kernel when freed,
    so a worker faulted ~1400 pages in again per 10 s bag (~5 ms of system time, the kernel's page
    zeroing shared by both workers of --jobs 2). After its first bags a worker touches no new page."""
    done = subprocess.run([sys.executable, '-c', FAULTS_OF_RUNS % str(SAMPLE), str(tmp_path), *map(str, PARAMS)],
                          capture_output=True, text=True, check=True, cwd=REPO)
    faults = [int(line) for line in done.stdout.split()]
    assert faults[0] > 200 and max(faults[2:]) < faults[0] / 20, faults


def test_a_parallel_batch_runs_each_bags_look_ahead_on_one_thread(tmp_path, monkeypatch):
    """A batch on several workers keeps one bag a core busy: each bag's look-ahead takes no threads of its own, so
    ``--jobs 2 --horizon`` does not run four kernels on two cores. A batch of one worker (this process) and a
    single bag's run take one thread per CPU (``lookahead.prediction_workers``)."""
    from walker_dynamics.tools.offline import backends, lookahead_replay
    threads, predict_all = [], lookahead_replay.predict_all
    monkeypatch.setattr(lookahead_replay, 'predict_all',
                        lambda predictor, inputs, workers=None: threads.append(workers) or predict_all(
                            predictor, inputs, workers))

    class Here(backends.SerialBackend):
        """Workers that run their bags in this process, where predict_all is watched."""

        def __init__(self, jobs: int):
            self.workers = jobs
    monkeypatch.setattr(backends, 'LocalBackend', Here)
    shutil.copytree(SAMPLE, tmp_path / 'bags' / 'walk')
    shutil.copytree(SAMPLE, tmp_path / 'bags' / 'again')
    assert batch([tmp_path / 'bags'], tmp_path / 'parallel', '--jobs', '2', '--horizon') == 0
    assert threads == [1, 1]
    threads.clear()
    assert batch([tmp_path / 'bags'], tmp_path / 'serial', '--jobs', '1', '--horizon') == 0
    assert threads == [None, None]
    threads.clear()
    offline_run.run(SAMPLE, offline_run.load_settings(PARAMS), horizon=True)
    assert threads == [None]
