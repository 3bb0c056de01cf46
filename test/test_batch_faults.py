"""The batch (``offline DIR --out``) as a hostile but realistic user drives it: concurrent runs into one
--out, SIGINT and SIGTERM at random moments, workers killed, damaged reference reports, unreadable
folders, --out inside the input tree, odd scheduler addresses, a umask, --jobs far above the bags.
Real processes, a real Dask LocalCluster; each property is counted over several tries and must hold
on every one ("never")."""
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from walker_dynamics.exit_codes import EXIT_INTERRUPTED
from walker_dynamics.processes import start, stop
from walker_dynamics.tools.offline import backends, batch, offline, output_dir, report

from batch_processes import alive, children, die_on, die_once, partial_folders, pool_workers, wait_for

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
DRY, WET = REPO / 'config' / 'walker.yaml', REPO / 'config' / 'wet_floor.yaml'
"""The sample slides sideways from 10.6 s on the wet floor, not on the dry one: the runs' outputs differ."""


def archive(root: Path, count: int) -> Path:
    """``count`` copies of the sample bag, bag01 ... in ``root``."""
    for k in range(1, count + 1):
        shutil.copytree(SAMPLE, root / f'bag{k:02d}')
    return root


@pytest.fixture(scope='module')
def fleet(tmp_path_factory):
    """Six copies of the sample and the fleet report of a serial run of them (dry floor)."""
    root = archive(tmp_path_factory.mktemp('faults') / 'fleet', 6)
    serial = root.parent / 'serial'
    assert offline.main([str(root), '--out', str(serial), '--quiet', '--no-plots', '--jobs', '1',
                         '--params', str(DRY)]) == 0
    return root, (serial / report.REPORT_CSV).read_bytes()


def command(inputs, out: Path, *extra, params=(DRY,)) -> list[str]:
    return [sys.executable, '-m', 'walker_dynamics.tools.offline.offline', *map(str, inputs), '--out', str(out),
            '--quiet', '--no-plots', '--params', *map(str, params), *extra]


def consistent(out: Path) -> bool:
    """Whether the fleet report of ``out`` and the bags' summaries there come from the same run."""
    rows = report.read_csv(out / report.REPORT_CSV)
    for row in rows:
        summary = (out / row.bag / 'summary.txt').read_text(encoding='utf-8')
        if f'distance {row.distance:8.3f} m' not in summary.replace('distance        ', 'distance '):
            return False
    return True


def test_concurrent_batches_into_one_out_never_mix_their_outputs(fleet, tmp_path):
    """Fault: two batches into the same --out both ran and both exited 0; the fleet report was one run's,
    the bags' outputs the other's. Now a run holds --out: N runs started at random offsets (dry floor
    serially and wet floor on two workers alternately, so that a later run can overtake an earlier one;
    all --overwrite): each either ran alone or was refused in one line (exit 2), never mixed."""
    root, _ = fleet
    out = tmp_path / 'out'
    rng = random.Random(7)
    runs, mixed, refused = 4, 0, 0
    processes = []
    for k in range(runs):
        params, jobs = ((DRY,), '1') if k % 2 == 0 else ((DRY, WET), '2')
        processes.append(start(command([root], out, '--overwrite', '--jobs', jobs, params=params), cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        wait_for(lambda: False, timeout=rng.uniform(0.0, 1.5))
    finished = []
    for process in processes:
        printed, error = process.communicate(timeout=300)
        assert process.returncode in (0, 2), error
        if process.returncode == 2:
            assert 'in use by another run' in error and len(error.strip().splitlines()) == 1, error
            refused += 1
        else:
            finished.append(printed)
    # the run that held --out last wrote what is there: its printed report, and bags that agree with it
    written = (out / report.REPORT_MD).read_text(encoding='utf-8')
    mixed = (not any(printed.startswith(written) for printed in finished)) + (not consistent(out))
    assert mixed == 0 and refused < runs
    assert not (out / output_dir.LOCK_FILE).exists() and partial_folders(out) == []


HELD_BATCH = """
import sys
from pathlib import Path
from walker_dynamics.tools.offline import batch, offline
run_bag = batch.run_bag
def held(options, job):   # one bag done, then wait for the test
    row = run_bag(options, job)
    print('held', file=sys.stderr, flush=True)
    while not Path(sys.argv[1]).exists():
        pass
    return row
batch.run_bag = held
sys.exit(offline.main(sys.argv[2:]))
"""


def test_a_second_batch_is_refused_while_the_first_holds_the_out(fleet, tmp_path):
    root, expected = fleet
    out, release = tmp_path / 'out', tmp_path / 'release'
    first = start([sys.executable, '-c', HELD_BATCH, str(release), *command([root], out, '--jobs', '1')[3:]],
                  cwd=REPO, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        assert 'held\n' in iter(first.stderr.readline, '')
        second = subprocess.run(command([root], out, '--jobs', '1', '--overwrite', params=(DRY, WET)), cwd=REPO,
                                capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and 'in use by another run' in second.stderr, second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
        release.touch()
        first.wait(timeout=120)
    finally:
        stop(first)
    assert first.returncode == 0
    assert (out / report.REPORT_CSV).read_bytes() == expected and consistent(out)


def signalled_run(args: list[str], out: Path, signum: int, delay: float,
                  group: bool = False) -> tuple[int, str, list[int]]:
    """A batch stopped by ``signum`` ``delay`` s after it made --out, sent to the batch alone or, with
    ``group``, to its whole process group (as a shell's Ctrl-C or ``kill -TERM -PGID``): (exit code,
    stderr, the processes it had started then)."""
    process = start(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                    process_group=0 if group else None)
    try:
        assert wait_for(lambda: out.exists() or process.poll() is not None)
        wait_for(lambda: process.poll() is not None, timeout=delay)
        started = children(process.pid)
        if group:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        _, error = process.communicate(timeout=120)
    finally:
        stop(process)
    return process.returncode, error, started


def ended_cleanly(code: int, error: str, out: Path) -> bool:
    """Whether a signalled batch ended as it must: exit 130 saying 'interrupted' with no fleet report, or
    exit 0 with one (it had finished), and no traceback."""
    finished = (out / report.REPORT_CSV).exists()
    return 'Traceback' not in error and (code == EXIT_INTERRUPTED and 'interrupted' in error and not finished
                                         or code == 0 and finished)


def half_written(out: Path) -> list[str]:
    """The bag folders in ``out`` without a complete run's outputs (its summary and its bag's metadata)."""
    return [p.name for p in out.iterdir() if p.is_dir() and not p.name.startswith('.')
            and not ((p / 'summary.txt').is_file() and (p / 'model_output' / 'metadata.yaml').is_file())]


def test_sigint_and_sigterm_at_random_moments_never_leave_a_worker_or_a_partial_folder(fleet, tmp_path):
    """Fault: SIGTERM killed the batch at once (exit 143); its two workers and the resource tracker went on
    writing into --out, then hung. K signals (SIGINT and SIGTERM, serial and --jobs 2, to the batch or to
    its process group) at random moments of the run: every run exits 130 (or 0 if it had finished), 0
    processes left, 0 staging folders, 0 bag folders half written."""
    root, _ = fleet
    rng = random.Random(11)
    tries = [(signal.SIGTERM, '2', False), (signal.SIGINT, '2', False), (signal.SIGTERM, '1', False),
             (signal.SIGTERM, '2', True), (signal.SIGINT, '2', True)]
    orphans = partial = 0
    bad, torn = [], []
    for k, (signum, jobs, group) in enumerate(tries):
        out = tmp_path / f'out{k}'
        code, error, started = signalled_run(command([root], out, '--jobs', jobs), out, signum,
                                             rng.uniform(0.0, 1.5), group)
        if not ended_cleanly(code, error, out):
            bad.append((signum.name, jobs, group, code, error[-400:]))
        orphans += len(alive(started))
        partial += len(partial_folders(tmp_path))
        torn += half_written(out) if out.is_dir() else []
    assert (bad, orphans, partial, torn) == ([], 0, 0, [])
    assert not any((tmp_path / f'out{k}' / output_dir.LOCK_FILE).exists() for k in range(len(tries)))


def test_a_stop_signal_at_any_moment_is_exit_130_without_a_report_or_0_with_the_whole_one(fleet, tmp_path):
    """Faults: SIGTERM in the last ~0.3 s of a run, after its report was written, killed it (exit -15: the
    interpreter's exit had restored the default handler); one while an import ran exited by SIGINT (-2)
    although the run said 'interrupted'; one while --jobs 2 spawned its workers left a worker's EOFError
    traceback. SIGTERM at 9 moments spread over a whole serial run and a two-worker run (each timed
    first, unsignalled): never a death by a signal, a traceback, or a report from an interrupted run."""
    root, expected = fleet
    bad = []
    for jobs in ('1', '2'):
        out = tmp_path / f'timed{jobs}'
        process = start(command([root], out, '--jobs', jobs), cwd=REPO, stdout=subprocess.DEVNULL)
        assert wait_for(lambda: out.exists() or process.poll() is not None)
        began = time.monotonic()
        assert process.wait(timeout=300) == 0
        length = time.monotonic() - began
        for k in range(9):
            out = tmp_path / f'out{jobs}-{k}'
            code, error, _ = signalled_run(command([root], out, '--jobs', jobs), out, signal.SIGTERM,
                                           length * 1.1 * k / 8)
            if not ended_cleanly(code, error, out):
                bad.append((jobs, k, code, error[-300:]))
            elif code == 0:
                assert (out / report.REPORT_CSV).read_bytes() == expected
    assert bad == []


def test_sigterm_on_a_dask_batch_exits_130_and_its_bags_leave_no_staging_folder(fleet, tmp_path):
    distributed = pytest.importorskip('distributed')
    root, _ = fleet
    out = tmp_path / 'out'
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster, distributed.Client(cluster) as client:
        code, error, _ = signalled_run(command([root], out, '--scheduler', cluster.scheduler_address, '--csv'), out,
                                       signal.SIGTERM, 0.5)
        assert wait_for(lambda: not any(client.processing().values()))   # the bags already running finish
    assert code in (EXIT_INTERRUPTED, 0) and 'Traceback' not in error, error
    assert partial_folders(tmp_path) == [] and not (out / output_dir.LOCK_FILE).exists()


def test_a_killed_local_worker_costs_a_retry_not_the_batch(fleet, tmp_path):
    """Fault: kill -9 on one worker of --jobs 2 ended the batch with a BrokenProcessPool traceback, no
    fleet report and two staging folders. K kills: every batch writes the serial run's report, 0 staging
    folders, 0 workers left."""
    root, expected = fleet
    kills, partial, orphans = 2, 0, 0
    failed = []
    for k in range(kills):
        out = tmp_path / f'out{k}'
        process = start(command([root], out, '--jobs', '2'), cwd=REPO, stdout=subprocess.DEVNULL,
                        stderr=subprocess.PIPE, text=True)
        try:
            workers = set()
            assert wait_for(lambda: len(workers.union(pool_workers(process.pid))) >= 2
                            or process.poll() is not None)
            workers.update(pool_workers(process.pid))
            os.kill(max(workers), signal.SIGKILL)
            _, error = process.communicate(timeout=300)
        finally:
            stop(process)
        if process.returncode != 0 or (out / report.REPORT_CSV).read_bytes() != expected:
            failed.append((process.returncode, error[-400:]))
        partial += len(partial_folders(tmp_path))
        orphans += len(alive(workers))
    assert (failed, partial, orphans) == ([], 0, 0)


def test_a_bag_that_kills_its_worker_twice_is_reported_lost_and_the_others_run():
    with backends.LocalBackend(2) as pool:
        results = dict(pool.map(die_on, ['a', 'die', 'b'], lost=lambda task, reason: f'{task}: {reason}'))
    assert results == {0: 'A', 1: f'die: {backends.LOST}', 2: 'B'}
    with backends.LocalBackend(2) as pool, pytest.raises(backends.WorkerLostError):
        list(pool.map(die_on, ['die']))


def test_a_task_whose_worker_died_once_runs_again_on_a_fresh_worker(tmp_path):
    with backends.LocalBackend(2) as pool:
        results = dict(pool.map(die_once, ['a', 'die', 'b'], shared=str(tmp_path / 'died')))
    assert results == {0: 'A', 1: 'DIE', 2: 'B'} and (tmp_path / 'died').exists()


def test_a_killed_dask_worker_leaves_no_staging_folder(fleet, tmp_path):
    """Fault: the batch completed but a staging folder of up to 9.5 MB stayed hidden in --out."""
    distributed = pytest.importorskip('distributed')
    root, expected = fleet
    out = tmp_path / 'out'
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=50) as cluster, distributed.Client(cluster) as client:
        process = start(command([root], out, '--scheduler', cluster.scheduler_address), cwd=REPO,
                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            assert wait_for(lambda: len(partial_folders(out)) == 2 or process.poll() is not None)  # both mid-bag
            busy = next(worker for worker, tasks in client.processing().items() if tasks)
            os.kill(client.run(os.getpid, workers=[busy])[busy], signal.SIGKILL)
            process.communicate(timeout=300)
        finally:
            stop(process)
    assert process.returncode == 0 and (out / report.REPORT_CSV).read_bytes() == expected
    assert partial_folders(tmp_path) == []


@pytest.mark.parametrize('content', [b'', b'bag,status\n', b'name,size\nwalk,3\n', bytes(range(256)) * 8,
                                     b'bag,distance\nwalk,far\n', b'bag,status,distance\nwalk\n'],
                         ids=['empty', 'no rows', 'other columns', 'binary', 'a bad number', 'a short row'])
def test_a_damaged_reference_report_is_one_line_and_exit_2_before_any_bag(fleet, tmp_path, capsys, content):
    """Fault: the whole batch ran, then a TypeError or UnicodeDecodeError traceback, no report (and a rerun
    needed --overwrite); an empty CSV was taken without a word."""
    root, _ = fleet
    (tmp_path / 'before').mkdir()
    (tmp_path / 'before' / report.REPORT_CSV).write_bytes(content)
    out = tmp_path / 'out'
    assert offline.main([str(root), '--out', str(out), '--quiet', '--no-plots', '--compare',
                         str(tmp_path / 'before')]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and report.REPORT_CSV in error, error
    assert not out.exists()


def without_read_access(args: list[str]) -> list[str]:
    """``args`` run without root's read-anything capabilities (as any user), if this process has them."""
    if os.geteuid() != 0:
        return args
    if shutil.which('capsh') is None:
        pytest.skip('running as root without capsh: a chmod 000 folder stays readable')
    return ['capsh', '--drop=cap_dac_override,cap_dac_read_search', '--', '-c', 'exec "$0" "$@"', *args]


def test_an_unreadable_subfolder_is_skipped_with_a_warning(tmp_path):
    """Fault: a chmod 000 folder in the tree was a PermissionError traceback from batch.is_bag, exit 1."""
    root = archive(tmp_path / 'tree', 2)
    (root / 'locked').mkdir()
    shutil.copytree(SAMPLE, root / 'locked' / 'bag')
    (root / 'locked').chmod(0)
    try:
        done = subprocess.run(without_read_access(command([root], tmp_path / 'out', '--jobs', '1')), cwd=REPO,
                              capture_output=True, text=True, timeout=300)
    finally:
        (root / 'locked').chmod(0o755)
    assert done.returncode == 0 and 'Traceback' not in done.stderr, done.stderr
    assert f'{root / "locked"}: skipped, cannot be read (Permission denied)' in done.stderr
    assert sorted(p.name for p in (tmp_path / 'out').iterdir() if p.is_dir()) == ['bag01', 'bag02']


def test_outputs_never_go_into_an_input_bag(tmp_path, capsys):
    """Fault: ``offline T --out T`` put each bag's outputs inside the bag's own folder."""
    root = archive(tmp_path / 'tree', 2)
    before = sorted(p.relative_to(root) for p in root.rglob('*'))
    for out, says in ((root, 'would go into an input bag'), (root / 'bag01', 'inside the bag'),
                      (root / 'bag01' / 'out', 'inside the bag')):
        assert offline.main([str(root), '--out', str(out), '--quiet', '--no-plots']) == 2
        assert says in capsys.readouterr().err
        if out != root:
            assert offline.main([str(root / 'bag02'), '--out', str(out), '--quiet', '--no-plots']) == 2
            assert 'inside the bag' in capsys.readouterr().err
    assert sorted(p.relative_to(root) for p in root.rglob('*')) == before


def test_the_outputs_of_earlier_runs_in_the_tree_are_never_taken_as_bags(tmp_path):
    """Fault: a second --out inside the tree took the first batch's model_output bags as (failed) inputs;
    a single-bag run's output folder in the tree was an input too."""
    root = archive(tmp_path / 'tree', 2)
    assert offline.main([str(root), '--out', str(root / 'run1'), '--quiet', '--no-plots', '--jobs', '1']) == 0
    assert offline.main([str(root / 'bag01'), '--out', str(root / 'single'), '--quiet', '--no-plots']) == 0
    assert [job.name for job in batch.find_bags([root], exclude=root / 'run2')] == ['bag01', 'bag02']


def test_bag_names_stay_when_folders_are_added_and_compare_matches_them(tmp_path, capsys):
    """Fault: a new top-level folder shifted every output name (the deepest folder common to the bags
    moved), so --compare marked every bag "new" and exited 0."""
    root = tmp_path / 'tree'
    archive(root / 'walker1', 2)
    names = [job.name for job in batch.find_bags([root])]
    assert offline.main([str(root), '--out', str(tmp_path / 'before'), '--quiet', '--no-plots', '--jobs', '1']) == 0
    archive(root / 'walker2', 1)
    assert [job.name for job in batch.find_bags([root])][:2] == names == ['walker1/bag01', 'walker1/bag02']
    capsys.readouterr()
    assert offline.main([str(root), '--out', str(tmp_path / 'after'), '--quiet', '--no-plots', '--jobs', '1',
                         '--compare', str(tmp_path / 'before'), '--params', str(DRY), str(WET)]) == 0
    rows = {row.bag: row.changed for row in report.read_csv(tmp_path / 'after' / report.REPORT_CSV)}
    assert rows['walker2/bag01'] == 'new'
    assert rows['walker1/bag01'].startswith('end moved') and rows['walker1/bag02'].startswith('end moved')


def test_compare_matches_a_bag_given_from_another_folder_by_its_identity():
    old = [report.Row('walker1/monday/walk', start_ns=5, end_x=1.0, end_y=0.0, end_yaw=0.0)]
    new = [report.Row('monday/walk', start_ns=5, end_x=1.0, end_y=0.0, end_yaw=0.0),
           report.Row('monday/other', start_ns=5, end_x=1.0, end_y=0.0, end_yaw=0.0)]
    assert [row.changed for row in report.compare(new, old)] == ['new', '']


@pytest.mark.parametrize('address', ['foo', 'http://127.0.0.1:8787', 'tcp://127.0.0.1', 'tcp://:8786',
                                     'tcp://127.0.0.1:99999', 'tcp://127.0.0.1:8786/path'])
def test_a_malformed_scheduler_address_is_one_line_and_exit_2_in_offline_and_identify(fleet, tmp_path, address):
    """Fault: ``--scheduler foo`` or an http:// address was a traceback, then a 60 s hang in Client.__del__."""
    pytest.importorskip('distributed')
    root, _ = fleet
    for args in (command([root], tmp_path / 'out', '--scheduler', address),
                 [sys.executable, '-m', 'walker_dynamics.tools.identify.identify_cli', str(root / 'bag01'),
                  '--truth', '/odom', '--out', str(tmp_path / 'fit'), '--scheduler', address]):
        done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert address in done.stderr and 'tcp://HOST:PORT' in done.stderr
    assert not (tmp_path / 'out').exists() and not (tmp_path / 'fit').exists()


def test_an_unreachable_scheduler_is_one_line_and_exit_1_in_offline_and_identify(fleet, tmp_path):
    """Fault: identify --scheduler tcp://127.0.0.1:1 took the 30 s connect timeout, then a chained traceback."""
    pytest.importorskip('distributed')
    root, _ = fleet
    for args in (command([root], tmp_path / 'out', '--scheduler', 'tcp://127.0.0.1:1'),
                 [sys.executable, '-m', 'walker_dynamics.tools.identify.identify_cli', str(root / 'bag01'),
                  '--truth', '/odom', '--out', str(tmp_path / 'fit'), '--scheduler', 'tcp://127.0.0.1:1']):
        done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert 'tcp://127.0.0.1:1: cannot reach it' in done.stderr


@pytest.mark.parametrize('umask', [0o022, 0o027])
def test_output_folders_are_made_with_the_users_umask(tmp_path, umask):
    """Fault: each bag's output folder was 0700 (tempfile.mkdtemp's mode) despite umask 022."""
    root = archive(tmp_path / 'tree', 2)
    previous = os.umask(umask)
    try:
        assert offline.main([str(root), '--out', str(tmp_path / 'out'), '--quiet', '--no-plots', '--jobs', '2']) == 0
        assert offline.main([str(root / 'bag01'), '--out', str(tmp_path / 'single'), '--quiet', '--no-plots']) == 0
    finally:
        os.umask(previous)
    for folder in (tmp_path / 'out', tmp_path / 'out' / 'bag01', tmp_path / 'out' / 'bag02', tmp_path / 'single',
                   tmp_path / 'out' / 'bag01' / 'model_output'):
        assert folder.stat().st_mode & 0o777 == 0o777 & ~umask, folder


def test_jobs_beyond_the_bags_and_cores_start_no_more_workers(tmp_path, capsys):
    """Fault: --jobs 1000 started one process per bag (12.9 s against 1.6 s serially for 10 bags)."""
    cores = backends.default_jobs()
    root = archive(tmp_path / 'tree', 2)
    assert offline.main([str(root), '--out', str(tmp_path / 'out'), '--quiet', '--no-plots', '--jobs', '1000']) == 0
    assert f'--jobs 1000: {min(2, cores)} worker processes (2 bags, {cores} cores)' in capsys.readouterr().err
    assert backends.local_workers(1000, 3) == min(3, cores)
    assert backends.local_workers(None, 1) == 1 and backends.local_workers(2, None) == min(2, cores)
    assert backends.backend(1000, tasks=1).workers == 1
