"""The observer (engine.observer) on walks the estimator did not see, made here with the model itself and noisy
odometry (observer_bags): a floor whose rolling resistance doubles mid-walk is learnt and held; without
excitation the estimates do not drift; dropped, late and glitched odometry is counted and harms nothing; the
live runner and the whole-bag loop are one implementation; offline --observer/--adapt on a bag."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from observer_bags import (
    ODOMETRY_TOPIC, START_S, WALKER_10_6, generate, held, params_of, sliding, walking, write_walk_bag)
from walker_dynamics.engine import HANDLES, ModelRunner
from walker_dynamics.engine.layout import (
    INFO_STAMP, OBS_APPLIED, OBS_GATED, OBS_LATE, OBS_RECEIVED, OBSERVED_COUNTS, OBSERVED_ESTIMATES)
from walker_dynamics.engine.loop import run_loop, tick_values_of
from walker_dynamics.engine.observer import ObserverConfig, physical_range
from walker_dynamics.model import WalkerModel, WalkerState
from walker_dynamics.model.contacts import REAR_LATERAL
from walker_dynamics.model.frames import odometry_from_state
from walker_dynamics.model.integrator import lateral_friction_rate
from walker_dynamics.model.layout import STICKING, THETA_W
from walker_dynamics.model.terms import constants
from walker_dynamics.tools.offline.offline import main as offline_main
from walker_dynamics.tools.offline.offline_run import load_settings
from walker_dynamics.tools.offline.table_csv import read_csv

from ros_fixtures import REPO

CONFIG = REPO / 'config' / 'walker.yaml'
ADAPTING = ObserverConfig(enabled=True, adapt=('mu', 'm1'))
GRIP = ObserverConfig(enabled=True, adapt=('mu_n',))
SLIDE_SPEED = 0.05
"""m/s: a true sideways speed of the rear axle above this is a slide (the odometry's noise is 0.02)."""


@pytest.fixture(scope='module')
def settings():
    return load_settings([CONFIG])


@pytest.fixture(scope='module')
def params(settings):
    return params_of(settings.params, **WALKER_10_6)


@pytest.fixture(scope='module')
def floor_change(settings, params):
    """60 s of walking; the floor's mu doubles at 30 s (the user pushes harder from then on)."""
    return generate(walking(60.0, harder_from=30.0, harder=1.7), params, settings.runner,
                    changes={'mu': 2.0 * params.mu}, change_at=30.0, seed=11)


def observe(walk, params, settings, config=ADAPTING, odometry=None):
    loop = run_loop(WalkerModel(params), settings.runner, *walk.samples, config,
                    walk.odometry if odometry is None else odometry)
    return loop, loop.info[:, INFO_STAMP] - START_S


def estimate(loop, j=0):
    return loop.observed[:, OBSERVED_ESTIMATES + 2 * j], loop.observed[:, OBSERVED_ESTIMATES + 2 * j + 1]


def position_error(loop, walk) -> np.ndarray:
    """m, the corrected base_link position against the true one at each tick's stamp."""
    values = tick_values_of(loop.states)
    rows = np.searchsorted(walk.truth_t, loop.info[:, INFO_STAMP] - 1e-9)
    keep = rows < len(walk.truth_t)
    return np.hypot(values[keep, 0] - walk.truth[rows[keep], 0], values[keep, 1] - walk.truth[rows[keep], 1])


def test_the_estimate_follows_a_floor_whose_mu_doubles_within_10_s_and_holds_it(floor_change, params, settings):
    loop, t = observe(floor_change, params, settings)
    mu, sd = estimate(loop)
    before = (t > 20.0) & (t < 30.0)
    after = t > 40.0
    assert np.all(np.abs(mu[before] - params.mu) < 0.15 * params.mu), mu[before].min()
    assert np.all(np.abs(mu[after] - 2.0 * params.mu) < 0.15 * 2.0 * params.mu), (mu[after].min(), mu[after].max())
    assert np.all(sd > 0.0)
    # the state stays on the walker the whole walk (open loop it ends metres away)
    assert np.max(position_error(loop, floor_change)) < 0.03
    counts = loop.observed[-1, OBSERVED_COUNTS:]
    assert counts[OBS_APPLIED] == counts[OBS_RECEIVED] == len(floor_change.odometry[0])
    open_loop = run_loop(WalkerModel(params), settings.runner, *floor_change.samples)
    assert np.max(position_error(open_loop, floor_change)) > 1.0


@pytest.mark.parametrize('scenario, moving', [
    (held(20.0, [0, 0, -10, 0, 0, 0], [0, 0, -10, 0, 0, 0]), False),            # standing, hands resting
    (held(20.0, [0, 2.3, -20, 0, 0, 0], [0, 2.3, -20, 0, 0, 0]), True)])       # pushing straight, nearly steady
def test_without_excitation_the_estimates_do_not_drift_beyond_their_sd(scenario, moving, params, settings):
    """Standing, nothing is adapted: both estimates are held exactly. Pushing straight (speed creeping up,
    no acceleration to speak of), mu is observed: once the filter has settled (5 s) it moves less than its
    own sd and stays within 2 sd of the truth; m1 stays within its sd."""
    walk = generate(scenario, params, settings.runner, seed=4)
    loop, t = observe(walk, params, settings)
    speed = np.abs(walk.truth[:, 3])
    assert (speed.max() > 0.1) == moving
    settled = t >= 5.0
    at = int(np.argmax(settled))
    for j, true in enumerate((params.mu, params.m1)):
        value, sd = estimate(loop, j)
        if not moving:
            assert np.all(value == true) and np.all(sd == sd[0])
        drift = np.abs(value[settled] - value[at])
        assert np.all(drift <= sd[at]), (j, drift.max(), sd[at])
        assert np.all(np.abs(value[settled] - true) <= 2.0 * sd[settled]), j


@pytest.fixture(scope='module', params=[0.5, 0.75], ids=['less-grip', 'more-grip'])
def slides(request, settings, params):
    """(truth mu_n, walk): 16 s of walking with twists that slide the rear axle of a walker whose floor grips
    with mu_n = 0.5 or 0.75 (the model's is the shipped 0.6), then 20 s of walking without twists."""
    truth = request.param
    twist = 30.0 if truth < params.mu_n else 45.0     # enough to slide the truth's rear axle, and the model's
    return truth, generate(sliding(36.0, twist, calm_from=16.0), params_of(params, mu_n=truth), settings.runner,
                           seed=11)


def test_mu_n_is_learnt_within_10_s_of_sliding_and_held_while_nothing_slides(slides, params, settings):
    truth, walk = slides
    assert truth != params.mu_n
    loop, t = observe(walk, params, settings, GRIP)
    value, sd = estimate(loop, 2)
    slid = np.abs(walk.truth[:, 4]) > SLIDE_SPEED
    first, last = walk.truth_t[slid][[0, -1]] - START_S
    model_slid = np.any(loop.states[:, STICKING:STICKING + 2] == 0.0, axis=1)
    first = min(first, t[model_slid][0])                        # the walker's first slide, or the model's
    assert first < 5.0 and last < 17.0
    assert np.all(value[t < first] == params.mu_n)              # nothing slid yet: the prior, held
    learnt = t >= first + 10.0
    assert np.all(np.abs(value[learnt] - truth) < 0.15 * truth), np.abs(value[learnt] - truth).max()
    # no slide (the model's rear axle and caster both stick): the estimate and its sd are held exactly
    calm = t > last + 0.5
    assert not np.any(loop.states[calm][:, STICKING:STICKING + 2] == 0.0)
    at = int(np.argmax(calm))
    assert np.all(value[calm] == value[at]) and np.all(sd[calm] == sd[at])
    assert np.all(np.abs(value[calm] - truth) <= 2.0 * sd[at] + 0.05 * truth)
    # the estimate moves only in a period that the model ends sliding
    moved = np.flatnonzero(np.diff(value) != 0.0) + 1
    assert len(moved) > 0 and np.all(model_slid[moved])
    assert np.any(loop.states[:, STICKING + REAR_LATERAL] == 0.0)


def test_the_mu_n_jacobian_is_the_models_own_derivative_while_the_rear_axle_slides(params):
    """``lateral_friction_rate`` (the observer's ∂q̈/∂mu_n) against a 1 ms step of the model with mu_n and
    mu_n + 1e-4, from states of a twist that slides the rear axle (quasi-static loads: z1 = z2 = 0)."""
    quasi_static = params_of(params, z1=0.0, z2=0.0)
    model, nudged = WalkerModel(quasi_static), WalkerModel(params_of(quasi_static, mu_n=quasi_static.mu_n + 1e-4))
    state = model.initial_state()
    push, left, right = [0, 5, -20, 0, 0, 0], [0, -40, -20, 0, 0, 0], [0, 40, -20, 0, 0, 0]
    for _ in range(400):
        state = model.step(state, push, push, 0.0025)
    checked = 0
    for k in range(1, 201):
        state = model.step(state, left, right, 0.0025)
        slip, rate = lateral_friction_rate(constants(model.constants), state.packed)
        assert (slip > 0.0) == (state.packed[STICKING + REAR_LATERAL] == 0.0)     # the caster sticks here
        if k % 20 or slip == 0.0:
            continue
        ends = []
        for walker in (model, nudged):
            stepped = walker.step(WalkerState(state.packed), left, right, 1e-3)
            ends.append(np.array(odometry_from_state(stepped.q, stepped.qd)))
        derivative = (ends[1] - ends[0]) / 1e-4 / 1e-3
        yaw = state.packed[THETA_W]
        assert rate[2] == pytest.approx(derivative[5], rel=1e-3)
        assert -np.sin(yaw) * rate[0] + np.cos(yaw) * rate[1] == pytest.approx(derivative[3], abs=0.05)
        assert abs(rate[2]) > 10.0              # a slide of the rear axle spins the walker about the caster
        checked += 1
    assert checked >= 5


def test_a_walk_without_slides_leaves_mu_n_where_it_was(params, settings):
    """Walking, pushing harder, turning and braking on the shipped floor: no lateral contact slides, so mu_n is
    never adapted (estimate and sd exactly held) even with mu and m1 adapted beside it."""
    walk = generate(walking(30.0), params, settings.runner, seed=4)
    assert np.max(np.abs(walk.truth[:, 4])) < SLIDE_SPEED
    loop, _ = observe(walk, params, settings, ObserverConfig(enabled=True, adapt=('mu', 'm1', 'mu_n')))
    value, sd = estimate(loop, 2)
    assert np.all(value == params.mu_n) and np.all(sd == sd[0]) and sd[0] > 0.0
    mu, _ = estimate(loop, 0)
    assert np.ptp(mu) > 0.0                                      # the others are adapted meanwhile


def test_the_mu_n_estimate_stays_within_its_bounds(slides, params, settings):
    """mu_n's range (WalkerParams: >= 0, kept off 0 so it can be learnt again); with bounds that exclude the
    truth the estimate ends on the bound nearest to it and never passes it."""
    truth, walk = slides
    low, high = physical_range(params, 'mu_n')
    assert low == 1e-3 and high == np.inf
    bounds = (0.55, 0.7)
    loop, t = observe(walk, params, settings, ObserverConfig(enabled=True, adapt=('mu_n',), bounds={'mu_n': bounds}))
    value, _ = estimate(loop, 2)
    assert np.all((value >= bounds[0]) & (value <= bounds[1]))
    assert value[-1] == (bounds[0] if truth < bounds[0] else bounds[1])


def test_dropped_and_late_odometry_is_counted_and_the_estimate_still_converges(floor_change, params, settings):
    receive_ns, stamps, values = floor_change.odometry
    rng = np.random.default_rng(2)
    kept = rng.random(len(stamps)) > 0.3                       # 30 % dropped
    late = kept & (rng.random(len(stamps)) < 0.05)             # 5 % arrive 0.3 s late (beyond max_age 0.1 s)
    receive_ns = receive_ns + np.where(late, 300_000_000, 0)
    order = np.argsort(receive_ns[kept], kind='stable')
    odometry = (receive_ns[kept][order], stamps[kept][order], values[kept][order])
    loop, t = observe(floor_change, params, settings, odometry=odometry)
    counts = loop.observed[-1, OBSERVED_COUNTS:]
    assert counts[OBS_RECEIVED] == np.count_nonzero(kept)
    assert counts[OBS_LATE] == np.count_nonzero(late)            # each of them older than the newest applied
    assert counts[OBS_APPLIED] == np.count_nonzero(kept & ~late)
    mu, _ = estimate(loop)
    assert np.all(np.abs(mu[t > 40.0] - 2.0 * params.mu) < 0.15 * 2.0 * params.mu)
    assert np.max(position_error(loop, floor_change)) < 0.05


def test_a_one_metre_glitch_is_gated_counted_and_leaves_the_state_unharmed(floor_change, params, settings):
    receive_ns, stamps, values = floor_change.odometry
    glitch = int(np.searchsorted(stamps, START_S + 20.0))
    glitched = values.copy()
    glitched[glitch, 0] += 1.0                                  # mocap: 1 m off in x, once
    loop, _ = observe(floor_change, params, settings, odometry=(receive_ns, stamps, glitched))
    counts = loop.observed[-1, OBSERVED_COUNTS:]
    assert counts[OBS_GATED] == 1 and counts[OBS_APPLIED] == len(stamps) - 1
    # a gated measurement changes nothing: the run is the run without that message, bit for bit
    keep = np.arange(len(stamps)) != glitch
    without, _ = observe(floor_change, params, settings, odometry=(receive_ns[keep], stamps[keep], values[keep]))
    assert np.array_equal(loop.states, without.states)
    assert np.array_equal(loop.observed[:, :OBSERVED_COUNTS], without.observed[:, :OBSERVED_COUNTS])


def test_the_live_runner_gives_the_loops_ticks_bit_for_bit(settings, params):
    """model_node's path (ModelRunner: a sample, a measurement, a tick per call) and offline's (run_loop: the
    whole walk in one compiled call) are one implementation of the observer's rules."""
    walk = generate(walking(12.0, harder_from=6.0, harder=1.7), params, settings.runner,
                    changes={'mu': 2.0 * params.mu}, change_at=6.0, seed=8)
    loop, _ = observe(walk, params, settings)
    runner = ModelRunner(WalkerModel(params), settings.runner, ADAPTING)
    times_ns, handles, stamps, wrenches = walk.samples
    odom_ns, odom_stamps, odom_values = walk.odometry
    period_ns = int(round(1e9 / settings.runner.rate_hz))
    events = sorted([(int(t), 0, k) for k, t in enumerate(times_ns)] + [(int(t), 1, k) for k, t in enumerate(odom_ns)])
    states, observed, clock = [], [], events[0][0]
    results = runner.tick(clock * 1e-9)
    fire = (clock // period_ns + 1) * period_ns
    for time_ns, kind, k in events:
        if kind == 0:
            runner.on_wrench(HANDLES[handles[k]], stamps[k], wrenches[k])
        else:
            runner.on_odometry(odom_stamps[k], odom_values[k])
        clock = max(clock, time_ns)
        if clock >= fire:
            results = runner.tick(clock * 1e-9)
            fire = (clock // period_ns + 1) * period_ns
            for result in results:
                if result.steps:
                    states.append(result.state.packed.copy())
                    observed.append([value for pair in result.estimates.values() for value in pair])
    stepped = loop.info[:, 1] > 0
    assert np.array_equal(np.array(states), loop.states[stepped])
    assert np.array_equal(np.array(observed), loop.observed[stepped, :4])
    assert runner.observer_counters.applied == len(odom_ns)


@pytest.fixture(scope='module')
def walk_bag(tmp_path_factory, settings, params):
    walk = generate(walking(12.0, harder_from=6.0, harder=1.7), params, settings.runner,
                    changes={'mu': 2.0 * params.mu}, change_at=6.0, seed=9)
    path = tmp_path_factory.mktemp('observer') / 'walk'
    write_walk_bag(path, walk)
    overlay = path.parent / 'walker_10_6.yaml'
    overlay.write_text(f'model_node:\n  ros__parameters:\n    model:\n      m1: {params.m1!r}\n', encoding='utf-8')
    return path, overlay


def test_offline_observer_writes_the_corrected_state_and_the_estimates(walk_bag, tmp_path, capsys, settings, params):
    bag, overlay = walk_bag
    code = offline_main([str(bag), '--out', str(tmp_path / 'run'), '--params', str(CONFIG), str(overlay),
                         '--observer', ODOMETRY_TOPIC, '--adapt', 'mu,m1', '--csv', '--no-plots', '--quiet'])
    assert code == 0
    table = read_csv(tmp_path / 'run' / 'model_output.csv')
    assert table['est_mu'][-1] == pytest.approx(2.0 * params.mu, rel=0.15)
    assert np.all(table['est_mu_sd'] > 0.0) and np.all(table['est_m1'] > 0.0)
    assert table['obs_applied'][-1] > 500 and table['obs_gated'][-1] == 0
    summary = capsys.readouterr().out
    assert 'estimate        mu = ' in summary and f'{ODOMETRY_TOPIC}: ' in summary
    shipped = offline_main([str(bag), '--out', str(tmp_path / 'overlay'), '--params', str(CONFIG), str(overlay),
                            str(REPO / 'config' / 'observer.yaml'), '--csv', '--no-plots', '--quiet'])
    assert shipped == 0        # config/observer.yaml is the same observer as --observer --adapt mu,m1
    overlaid = read_csv(tmp_path / 'overlay' / 'model_output.csv')
    assert all(np.array_equal(overlaid[name], table[name]) for name in table)
    plain = offline_main([str(bag), '--out', str(tmp_path / 'plain'), '--params', str(CONFIG), str(overlay),
                          '--csv', '--no-plots', '--quiet'])
    assert plain == 0
    open_loop = read_csv(tmp_path / 'plain' / 'model_output.csv')
    assert 'est_mu' not in open_loop
    assert not np.array_equal(open_loop['x'], table['x'])


@pytest.mark.parametrize('args, message', [
    (['--observer', '/no/such/topic'], 'no odometry topic /no/such/topic'),
    (['--observer', '/walker/left_handle/wrench'], 'not nav_msgs/msg/Odometry'),
    (['--adapt', 'mu'], '--adapt needs --observer'),
    (['--observer', ODOMETRY_TOPIC, '--adapt', 'mu,k'], "'k' cannot be adapted")])
def test_bad_observer_input_is_one_line_and_exit_2_before_any_output(walk_bag, tmp_path, capsys, args, message):
    bag, _ = walk_bag
    code = offline_main([str(bag), '--out', str(tmp_path / 'run'), '--no-plots', '--quiet', *args])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / 'run').exists() or not any((tmp_path / 'run').iterdir())


def test_a_batch_reports_each_bags_final_estimates_as_its_single_run_gives_them(walk_bag, tmp_path, capsys, params):
    """The fleet report of ``offline DIR --observer --adapt`` carries the final estimates of each bag."""
    from walker_dynamics.tools.offline import report
    bag, overlay = walk_bag
    fleet = tmp_path / 'fleet'
    shutil.copytree(bag, fleet / 'floor' / 'walk')
    common = ['--params', str(CONFIG), str(overlay), '--observer', ODOMETRY_TOPIC, '--adapt', 'mu,m1', '--no-plots',
              '--quiet']
    assert offline_main([str(fleet), '--out', str(tmp_path / 'batch'), '--jobs', '1', *common]) == 0
    assert offline_main([str(bag), '--out', str(tmp_path / 'single'), '--csv', *common]) == 0
    single = read_csv(tmp_path / 'single' / 'model_output.csv')
    (row,) = report.read_csv(tmp_path / 'batch' / report.REPORT_CSV)
    for name in report.ESTIMATE_FIELDS:
        if name in single:
            assert getattr(row, name) == pytest.approx(single[name][-1], rel=1e-12), name
        else:
            assert np.isnan(getattr(row, name)), name                 # mu_n is not adapted here
    assert row.est_mu == pytest.approx(2.0 * params.mu, rel=0.15)
    markdown = (tmp_path / 'batch' / report.REPORT_MD).read_text(encoding='utf-8')
    assert 'est mu ' in markdown and 'est mu_n' not in markdown
