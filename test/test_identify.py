"""identify: bags made with known parameters (±30 % off the shipped placeholders) are fitted back from
their wrenches and a noisy truth odometry; what the bags cannot determine is said; bad input is one line
and exit 2.

The bags are written here: wrenches of config/scenarios/demo.yaml and variants of it (walker_dynamics.scenario,
noisy_wrench_at), or of test/data/sample_bag (recorded from the demo's CAN emulator chain), and the
odometry of the model with the true parameters (run_loop) plus 2 mm / 0.005 rad / 0.01 m/s of noise.
"""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped, WrenchStamped
from nav_msgs.msg import Odometry

from synthetic_bags import TruthNoise, scenario_samples, write_synthetic_bag
from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.interface.messages import WRENCH_TOPICS
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.scenario import Scenario
from walker_dynamics.tools.identify.identify import Evaluator, Parametrisation, default_fit, identify
from walker_dynamics.tools.identify.identify_cli import main
from walker_dynamics.tools.identify.identify_data import load_bag
from walker_dynamics.tools.identify.identify_report import overlay_yaml
from walker_dynamics.tools.identify.identify_residuals import full_errors, rms
from walker_dynamics.tools.offline.backends import default_jobs
from walker_dynamics.tools.offline.offline_run import load_settings
from walker_dynamics.tools.offline.wrench_input import wrench_samples

pytestmark = pytest.mark.usefixtures('compiled_kernels')

REPO = Path(__file__).resolve().parent.parent
START_FILES = [REPO / 'config' / name for name in ('walker.yaml', 'wet_floor.yaml', 'quasi_static.yaml')]
# The walker of these bags and of the fit has no load transfer (z1 = z2 = 0): with it (the shipped 0.45/0.08 m) the
# same fit still recovers m1, mu, I1 within 5 % and mu_n within 10 %, but leaves 21 mm RMS instead of 5 mm (the
# segments' start states carry no swivel rate or slide).
"""What the team starts from: the placeholders, on their slippery floor."""
TRUE = {'m1': 11.5, 'mu': 0.022, 'v1': 0.25, 'I1': 1.05, 'k': 0.013, 'mu_n': 0.12}
"""The walker the bags come from: +28 %, −27 %, +25 %, +28 %, +30 %, −20 % off the start values."""
TRUTH = '/walker/truth_odom'
MOCAP = '/mocap/walker_pose'
SLIDE_LABELS = ('shove right', 'release', 'lean left')


def variant(scale=1.0, mirror=False, seed=7, slides=True, repeat=1, until=None) -> Scenario:
    """demo.yaml with its forward forces scaled, optionally mirrored (left ↔ right), without the shove and
    the lean, repeated, or cut at ``until`` s; both handles at 250 Hz."""
    data = yaml.safe_load((REPO / 'config' / 'scenarios' / 'demo.yaml').read_text())
    kept = [s for s in data['segments'] if slides or s['label'] not in SLIDE_LABELS]
    length, segments = kept[-1]['until'], []
    for turn in range(repeat):
        for segment in kept:
            left, right = list(segment['left']), list(segment['right'])
            if mirror:
                left, right = [-right[0], *right[1:]], [-left[0], *left[1:]]
            left[1], right[1] = left[1] * scale, right[1] * scale
            segments.append({**segment, 'until': segment['until'] + turn * length, 'left': left, 'right': right})
    if until is not None:
        segments = [s for s in segments if s['until'] < until] + [{**segments[0], 'until': until}]
    noise = {**data['noise'], 'seed': seed}
    return Scenario.from_mapping({**data, 'rate_hz': 250, 'segments': segments, 'noise': noise})


@pytest.fixture(scope='module')
def settings():
    return load_settings(START_FILES)


@pytest.fixture(scope='module')
def true_params(settings):
    return dataclasses.replace(settings.params, **TRUE)


@pytest.fixture(scope='module')
def bags(tmp_path_factory, settings, true_params):
    """name → bag: A the demo (slides), B and C walking only, H held out (mirrored, slides), and bad ones."""
    root = tmp_path_factory.mktemp('identify_bags')
    specs = {'A': variant(seed=1), 'B': variant(1.2, True, 2, slides=False), 'C': variant(0.8, False, 3, False, 2),
             'H': variant(1.1, True, 4), 'short': variant(until=0.3),
             'rest': Scenario.from_mapping({'segments': [{'until': 3.0, 'left': [0, 0, -10, 0, 0, 0],
                                                          'right': [0, 0, -10, 0, 0, 0]}], 'rate_hz': 250})}
    paths = {}
    for index, (name, scenario) in enumerate(specs.items()):
        paths[name] = root / name
        write_synthetic_bag(paths[name], scenario_samples(scenario), true_params, settings.runner, seed=10 + index)
    paths['nan'] = root / 'nan'
    write_synthetic_bag(paths['nan'], scenario_samples(variant(seed=1)), true_params, settings.runner,
                        noise=TruthNoise(position=math.nan))
    return paths


def load(bags, settings, *names):
    return [load_bag(bags[name], TRUTH, settings.params, settings.runner, 2.0) for name in names]


@pytest.fixture(scope='module')
def fit(bags, settings):
    """The default fit of three bags of one walker, in two worker processes."""
    loaded = load(bags, settings, 'A', 'B', 'C')
    return identify(loaded, settings.params, default_fit(loaded), jobs=2)


def test_the_default_set_adds_mu_n_only_when_the_bags_slide(bags, settings):
    assert default_fit(load(bags, settings, 'B', 'C')) == ('m1', 'mu', 'I1', 'v1', 'k')
    assert default_fit(load(bags, settings, 'A', 'B')) == ('m1', 'mu', 'I1', 'v1', 'k', 'mu_n')


def test_the_fit_recovers_the_walker_the_bags_come_from(fit):
    fitted = {p.name: p for p in fit.params}
    assert fit.converged
    for name in ('m1', 'mu', 'I1'):
        assert fitted[name].value == pytest.approx(TRUE[name], rel=0.05), name
        assert fitted[name].status == 'determined'
    for name in ('v1', 'k'):       # within 10 %, or the report says the bags do not pin it down
        p = fitted[name]
        assert abs(p.value / TRUE[name] - 1) <= 0.10 or (p.status != 'determined' and math.isfinite(p.se)), name
    assert fitted['mu_n'].value == pytest.approx(TRUE['mu_n'], rel=0.10)
    assert np.all(np.abs(np.diag(fit.correlation)) == pytest.approx(1.0))
    before, after = rms(fit.errors_before), rms(fit.errors_after)
    assert after['position'] < 0.2 * before['position'] and after['position'] < 0.01
    assert after['heading'] < 0.2 * before['heading']


def test_the_fitted_model_beats_the_placeholders_five_times_on_a_held_out_bag(fit, bags, settings):
    held_out, = load(bags, settings, 'H')
    placeholders = rms([full_errors(WalkerModel(settings.params), held_out)])['position']
    fitted = rms([full_errors(WalkerModel(fit.fitted), held_out)])['position']
    assert fitted * 5.0 <= placeholders


def test_mu_n_from_bags_without_slides_is_reported_undetermined(bags, settings):
    result = identify(load(bags, settings, 'B'), settings.params, ['m1', 'mu', 'mu_n'], max_evaluations=15)
    fitted = {p.name: p for p in result.params}
    assert fitted['mu_n'].status == 'undetermined' and fitted['mu_n'].se == math.inf
    assert fitted['mu_n'].value == settings.params.mu_n
    assert any('mu_n has no effect on the residuals' in note for note in result.notes)
    assert fitted['m1'].value == pytest.approx(TRUE['m1'], rel=0.05)
    overlay = yaml.safe_load(overlay_yaml(result))['model_node']['ros__parameters']['model']
    assert set(overlay) == {'m1', 'mu'}


def test_the_command_writes_an_overlay_that_loads_a_report_and_plots(bags, tmp_path, capsys):
    known = tmp_path / 'known.yaml'        # the team measured everything but m1 and mu
    known.write_text(yaml.safe_dump({'model_node': {'ros__parameters': {'model': {
        name: TRUE[name] for name in ('v1', 'I1', 'k', 'mu_n')}}}}))
    out = tmp_path / 'calibration'
    start = [*map(str, START_FILES), str(known)]
    code = main([str(bags['A']), '--truth', TRUTH, '--fit', 'm1,mu', '--params', *start, '--out', str(out)])
    assert code == 0
    overlay = out / 'identified.yaml'
    fitted = WalkerParams.from_yaml(*start, overlay)
    assert fitted.m1 == pytest.approx(TRUE['m1'], rel=0.05) and fitted.mu == pytest.approx(TRUE['mu'], rel=0.05)
    assert load_settings([*start, overlay]).params == fitted      # as model_node and offline read it
    report = (out / 'report.md').read_text()
    for expected in ('| m1 | 9 |', 'Correlation matrix', '| position |', 'converged'):
        assert expected in report
    assert (out / 'fit_00_A.png').stat().st_size > 10_000
    assert 'identified.yaml' in capsys.readouterr().out


def test_a_fit_that_stops_early_says_so_and_still_writes_its_report(bags, tmp_path, capsys):
    out = tmp_path / 'early'
    code = main([str(bags['B']), '--truth', TRUTH, '--fit', 'm1,mu,I1', '--params', *map(str, START_FILES),
                 '--out', str(out), '--max-evaluations', '1', '--no-plots'])
    assert code == 1
    assert 'did NOT converge' in (out / 'report.md').read_text()
    assert 'did not converge' in capsys.readouterr().err


@pytest.mark.parametrize('bag, args, message', [
    ('A', ['--truth', '/nope'], 'no truth topic /nope'),
    ('short', [], 'too few truth samples'),
    ('rest', [], 'never moves'),
    ('nan', [], 'non-finite'),
    ('A', ['--fit', 'm1,wheel_size'], "'wheel_size' cannot be fitted"),
    ('A', ['--fit', 'm1,v1'], 'fit I1 together with v1'),
])
def test_bad_input_is_one_clear_line_and_exit_2(bags, tmp_path, capsys, bag, args, message):
    argv = [str(bags[bag]), '--truth', TRUTH, '--out', str(tmp_path / 'out'), '--params', *map(str, START_FILES)]
    assert main(argv + args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith('identify: ') and '\n' not in err
    assert not (tmp_path / 'out').exists()


def test_a_pose_only_truth_motion_capture_fits_too(bags, settings, tmp_path):
    """geometry_msgs/PoseStamped (motion capture): poses only, velocities from local slopes."""
    target = tmp_path / 'mocap'
    with BagReader(bags['A']) as reader, BagWriter(target, storage='mcap') as writer:
        for topic in WRENCH_TOPICS.values():
            writer.add_topic(topic, WrenchStamped)
        writer.add_topic(MOCAP, PoseStamped)
        for message in reader.messages():
            if message.topic == TRUTH:
                odometry = message.decode()
                writer.write(MOCAP, PoseStamped(header=odometry.header, pose=odometry.pose.pose), message.time_ns)
            else:
                writer.write(message.topic, message.data, message.time_ns)
    bag = load_bag(target, MOCAP, settings.params, settings.runner, 2.0)
    assert not bag.truth.has_twist
    result = identify([bag], settings.params, default_fit([bag]))
    fitted = {p.name: p.value for p in result.params}
    for name in ('m1', 'mu'):
        assert fitted[name] == pytest.approx(TRUE[name], rel=0.05), name


def test_wrenches_from_the_emulator_chain_identify_too(settings, true_params, tmp_path):
    """test/data/sample_bag holds the wrenches of a demo run (emulator → CAN virtual bus → driver)."""
    with BagReader(REPO / 'test' / 'data' / 'sample_bag') as reader:
        samples = wrench_samples(reader)
    write_synthetic_bag(tmp_path / 'chain', samples, true_params, settings.runner, seed=5)
    bag = load_bag(tmp_path / 'chain', TRUTH, settings.params, settings.runner, 2.0)
    assert bag.slides
    result = identify([bag], settings.params, default_fit([bag]))
    fitted = {p.name: p.value for p in result.params}
    for name in ('m1', 'mu'):
        assert fitted[name] == pytest.approx(TRUE[name], rel=0.05), name
    assert fitted['mu_n'] == pytest.approx(TRUE['mu_n'], rel=0.10)


BROKEN_FILES = {'broken.yaml': 'model_node:\n  ros__parameters: {model: [1, 2\n',
                'string.yaml': 'just a string\n',
                'can_driver.yaml': (REPO / 'config' / 'can_driver.yaml').read_text()}


@pytest.mark.parametrize('case, message', [
    ('out under a file', 'cannot be created: '),
    ('out not writable', 'cannot be written'),
    ('broken.yaml', 'not valid YAML (line 3)'),
    ('string.yaml', 'holds str, not a parameters file'),
    ('can_driver.yaml', 'has no model_node section (its sections: can_driver_node, '),
    ('empty fit', '--fit names no parameter'),
])
def test_an_unusable_out_params_file_or_fit_is_one_line_and_exit_2_before_any_fit(
        bags, tmp_path, capsys, monkeypatch, case, message):
    """Bad arguments and ``--fit ''``: found after the whole fit (a traceback, the fit lost), read as
    "use the defaults", an rclpy traceback, or the default set fitted instead."""
    import walker_dynamics.tools.identify.identify as core

    def no_fit(*args, **kwargs):
        raise AssertionError('the fit started')
    monkeypatch.setattr(core, 'identify', no_fit)
    (tmp_path / 'a_file').write_text('')
    out = {'out under a file': tmp_path / 'a_file' / 'out', 'out not writable': Path('/proc/identify_out')}.get(
        case, tmp_path / 'out')
    params = [tmp_path / case] if case in BROKEN_FILES else START_FILES
    for name, text in BROKEN_FILES.items():
        (tmp_path / name).write_text(text)
    fit = ['--fit', ''] if case == 'empty fit' else []
    assert main([str(bags['A']), '--truth', TRUTH, '--out', str(out), '--params', *map(str, params), *fit]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith('identify: ') and '\n' not in err, err
    assert not out.exists()


def test_a_truth_that_never_moves_is_told_by_the_displacement_it_is_tested_on(bags, tmp_path, capsys):
    argv = [str(bags['rest']), '--truth', TRUTH, '--params', *map(str, START_FILES)]
    assert main(argv + ['--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    moved = float(err.split('never moves (')[1].split(' m from its start at most')[0])
    assert moved < 0.05, err       # the test's bound; the noisy path length is longer (0.1 m and more)


def test_truth_stamps_that_go_back_are_warned_about(bags, settings, tmp_path, caplog):
    target = tmp_path / 'shuffled'
    with BagReader(bags['A']) as reader, BagWriter(target, storage='mcap') as writer:
        for topic in WRENCH_TOPICS.values():
            writer.add_topic(topic, WrenchStamped)
        writer.add_topic(TRUTH, Odometry)
        truth = 0
        for message in reader.messages():
            if message.topic == TRUTH:
                truth += 1
                if truth == 50:
                    held = message
                    continue
            writer.write(message.topic, message.data, message.time_ns)
            if message.topic == TRUTH and truth == 51:
                writer.write(TRUTH, held.data, message.time_ns)    # sample 50 after 51
    with caplog.at_level('WARNING', logger='identify'):
        load_bag(target, TRUTH, settings.params, settings.runner, 2.0)
    assert '1 truth stamps on /walker/truth_odom go back in time' in caplog.text


def test_a_dask_cluster_evaluates_the_same_fit_as_local_workers(bags, settings):
    """identify --scheduler: the same units of segments on two Dask worker processes as on two local ones.
    The residuals at the start are bit for bit those of local workers; after a few steps the fit agrees to
    ~1e-13 relative (not bit for bit: seen here, cause not pinned down; offline's batches are byte for byte)."""
    distributed = pytest.importorskip('distributed')
    loaded = load(bags, settings, 'A', 'B')
    local = identify(loaded, settings.params, ['m1', 'mu'], jobs=2, max_evaluations=4)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        remote = identify(loaded, settings.params, ['m1', 'mu'], max_evaluations=4,
                          scheduler=cluster.scheduler_address)
    assert [p.name for p in remote.params] == [p.name for p in local.params]
    for a, b in zip(remote.params, local.params):
        assert (a.value, a.se) == pytest.approx((b.value, b.se), rel=1e-9, abs=0.0), a.name
    assert remote.evaluations == local.evaluations > 1


def test_a_bag_whose_left_load_cell_failed_fits_on_the_right_samples(settings, true_params, tmp_path):
    """The usable samples are both handles' accepted ones (``layout.ACCEPTED_COUNT`` of each): a bag whose
    left samples are all non-finite still fits on the right's. The count once added the left handle's late
    samples (offset 6 + 1) in place of the right's accepted ones, and refused such a bag."""
    times_ns, handles, stamps, wrenches = scenario_samples(variant(seed=5, slides=False))
    wrenches = wrenches.copy()
    wrenches[handles == 0] = math.nan
    write_synthetic_bag(tmp_path / 'right_only', (times_ns, handles, stamps, wrenches), true_params, settings.runner)
    bag = load_bag(tmp_path / 'right_only', TRUTH, settings.params, settings.runner, 2.0)
    assert bag.segments and np.all(bag.used[:, 0:6] == 0.0) and np.any(bag.used[:, 6:12] != 0.0)


def test_jobs_far_beyond_the_segments_and_cores_start_no_more_workers(bags, settings):
    """Fault: ``identify --jobs 1000`` started a worker process per segment (23.6 s against 9 s on Dask)."""
    loaded = load(bags, settings, 'A')
    segments = len(loaded[0].segments)
    evaluator = Evaluator(loaded, Parametrisation(settings.params, ['m1']), jobs=1000)
    try:
        assert evaluator._backend.workers == min(segments, default_jobs())     # noqa: SLF001
    finally:
        evaluator.close()
