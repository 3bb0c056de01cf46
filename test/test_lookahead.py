"""The look-ahead: the prediction kernel against direct simulation, its warnings against
what the demo run does, and model_node publishing it on a real rclpy graph."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from model_fixtures import CONFIG, compiled_signatures, shipped_params, wrench
from walker_dynamics.engine import ModelRunner, RunnerConfig
from walker_dynamics.engine.lookahead import (
    FIELDS, LIFT_PREDICTED_BIT, MIN_N1, NONE, SLIDE_PREDICTED_BIT, STOP_DISTANCE, STOP_TIME, TIME_TO_LIFT,
    TIME_TO_REAR_SLIDE, HorizonConfig, InvalidHorizonParameterError, Predictor, next_prediction)
from walker_dynamics.model import WalkerModel, WalkerState

HORIZON = HorizonConfig()
MODEL = WalkerModel(shipped_params())
PUSH = wrench(fy=6.0, fz=-20.0)


def rolling_state(seconds: float = 1.0) -> WalkerState:
    """The walker after ``seconds`` of a forward push on both handles (rolling, all contacts sticking)."""
    state = MODEL.initial_state()
    for _ in range(int(round(seconds / HORIZON.step))):
        state = MODEL.step(state, PUSH, PUSH, HORIZON.step)
    return state


def direct(state: WalkerState, left, right, steps: int, until_rest: bool = False) -> list[WalkerState]:
    """``WalkerModel.step`` applied ``steps`` times (or until q̇ is exactly 0)."""
    states = [state]
    for _ in range(steps):
        if until_rest and not np.any(states[-1].qd):
            break
        states.append(MODEL.step(states[-1], left, right, HORIZON.step))
    return states


def test_hold_path_is_the_model_run_forward_with_the_same_wrenches():
    state = rolling_state()
    prediction = Predictor(HORIZON).predict(MODEL.constants, state.packed, PUSH, PUSH)
    states = direct(state, PUSH, PUSH, HORIZON.steps)
    expected = np.array([s.packed for s in states[::HORIZON.every]])
    assert prediction.hold.shape == (HORIZON.steps // HORIZON.every + 1, len(state.packed))
    assert np.max(np.abs(prediction.hold - expected)) <= 1e-9
    assert np.allclose(prediction.hold_times, np.arange(len(expected)) * HORIZON.path_dt, atol=1e-12)
    assert prediction.summary[MIN_N1] == pytest.approx(min(s.normal_forces[0] for s in states), abs=1e-9)
    assert prediction.summary[TIME_TO_LIFT] == NONE and prediction.warning_bits == 0


def test_release_path_ends_at_rest_and_its_stopping_distance_is_a_direct_simulation():
    state = rolling_state(0.4)
    assert state.qd[1] > 0.3                                        # rolling forward
    prediction = Predictor(HORIZON).predict(MODEL.constants, state.packed, PUSH, PUSH)
    zero = wrench()
    states = direct(state, zero, zero, HORIZON.steps, until_rest=True)
    assert not np.any(states[-1].qd), 'the walker rolls out within the horizon'
    distance = sum(math.hypot(b.q[0] - a.q[0], b.q[1] - a.q[1]) for a, b in zip(states, states[1:]))
    stop_time = (len(states) - 1) * HORIZON.step
    summary = prediction.summary
    assert summary[STOP_TIME] == pytest.approx(stop_time, abs=1e-12)
    assert summary[STOP_DISTANCE] == pytest.approx(distance, abs=1e-9)
    assert 0.05 < distance < 2.0
    assert not np.any(prediction.release[-1, 4:8])
    assert np.max(np.abs(prediction.release[-1] - states[-1].packed)) <= 1e-9
    assert prediction.release_times[-1] == pytest.approx(stop_time, abs=1e-12)


def test_a_walker_at_rest_predicts_no_motion():
    state = MODEL.initial_state()
    prediction = Predictor(HORIZON).predict(MODEL.constants, state.packed, wrench(), wrench())
    assert np.all(prediction.hold[:, 0:8] == state.packed[0:8])
    assert len(prediction.release) == 1
    assert prediction.summary[STOP_TIME] == 0.0 and prediction.summary[STOP_DISTANCE] == 0.0
    assert all(prediction.summary[i] == NONE for i in range(STOP_DISTANCE))


def test_a_stale_input_predicts_the_release_path():
    runner = ModelRunner(MODEL, RunnerConfig(rate_hz=100.0, substeps=2, input_timeout=0.2))
    for k in range(31):
        runner.on_wrench('left', k * 0.01, PUSH)
        runner.on_wrench('right', k * 0.01, PUSH)
        result, = runner.tick(k * 0.01)
    for k in range(31, 61):                                      # hands off: stale after 0.2 s
        result, = runner.tick(k * 0.01)
    assert result.stale == (True, True) and result.state.qd[1] > 0.1
    left, right = result.used
    prediction = Predictor(HORIZON).predict(MODEL.constants, result.state.packed, left, right)
    release = prediction.release
    assert np.array_equal(prediction.hold[:len(release) - 1], release[:-1])
    assert not np.any(prediction.hold[-1, 4:8]) and prediction.summary[STOP_TIME] > 0.0


def test_a_predicted_lift_gives_its_time_and_the_warning_bit():
    shove = wrench(fx=-45.0)                         # sideways on both handles: tips onto the left wheel
    state = MODEL.initial_state()
    prediction = Predictor(HORIZON).predict(MODEL.constants, state.packed, shove, shove)
    states = direct(state, shove, shove, HORIZON.steps)
    lifted = [k for k, s in enumerate(states) if s.lifted]
    assert lifted, 'the shove lifts a wheel'
    assert prediction.summary[TIME_TO_LIFT] == pytest.approx(lifted[0] * HORIZON.step, abs=1e-12)
    assert prediction.warning_bits & LIFT_PREDICTED_BIT
    assert SLIDE_PREDICTED_BIT != LIFT_PREDICTED_BIT
    assert prediction.summary[TIME_TO_REAR_SLIDE] in (NONE,) or prediction.summary[TIME_TO_REAR_SLIDE] >= 0.0


@pytest.mark.parametrize('changes, name', [
    (dict(period=-0.1), 'horizon_period'), (dict(horizon=0.0), 'horizon_s'), (dict(path_dt=3.0), 'horizon_dt'),
    (dict(step=0.007), 'horizon_dt'), (dict(horizon=2.01), 'horizon_s'), (dict(step=math.nan), 'horizon_step'),
    (dict(trend=-0.1), 'horizon_trend_s'), (dict(trend=2.5), 'horizon_trend_s'),
    (dict(trend_window=0.0), 'horizon_trend_window')])
def test_invalid_horizon_settings_name_the_parameter(changes, name):
    with pytest.raises(InvalidHorizonParameterError) as error:
        HorizonConfig(**changes)
    assert error.value.name == name


def test_summary_fields_are_labelled_once():
    assert len(FIELDS) == len(set(FIELDS)) == 8 and CONFIG.is_file()


@pytest.mark.ros
def test_model_node_publishes_the_look_ahead_and_keeps_ticking():
    """model_node in-process on a real rclpy graph with the horizon on (shipped YAML): a probe pushes both
    handles, the paths, the summary and the markers arrive, finite, and the ticks go on up to the push's end
    (judged by their stamps, not by how many arrive in a wall-time window: on a loaded machine the probe, on
    the node's own executor, drains its reliable depth-10 topics too slowly and DDS drops the oldest; the
    node's per-period accounting is test_engine's). Nothing compiles on a tick or a prediction: configure did it."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry, Path
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray, UInt8
    from visualization_msgs.msg import MarkerArray

    from ros_fixtures import spin_until
    from walker_dynamics.interface.messages import (
        LOOKAHEAD_TOPIC, MARKERS_TOPIC, ODOMETRY_TOPIC, PREDICTED_PATH_TOPIC, SLIP_MODE_TOPIC, STOP_PATH_TOPIC,
        WRENCH_TOPICS, array_to_wrench, stamp_to_seconds)
    from walker_dynamics.nodes.model_node import ModelNode

    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(CONFIG)], context=context)
    executor = SingleThreadedExecutor(context=context)
    node = probe = None
    try:
        node = ModelNode(context=context)
        compiled = compiled_signatures()    # everything a tick and a prediction call is compiled by now
        probe = rclpy.create_node('lookahead_probe', context=context)
        executor.add_node(node)
        executor.add_node(probe)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        received = {topic: [] for topic in (PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC,
                                            ODOMETRY_TOPIC, SLIP_MODE_TOPIC)}
        for topic, msg_type in ((PREDICTED_PATH_TOPIC, Path), (STOP_PATH_TOPIC, Path),
                                (LOOKAHEAD_TOPIC, Float64MultiArray), (MARKERS_TOPIC, MarkerArray),
                                (ODOMETRY_TOPIC, Odometry), (SLIP_MODE_TOPIC, UInt8)):
            probe.create_subscription(msg_type, topic, received[topic].append, reliable)
        pubs = [probe.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data)
                for h in ('left', 'right')]
        assert spin_until(probe, lambda: len(received[ODOMETRY_TOPIC]) >= 5, 20.0, executor)

        def push_until(done) -> None:
            while not done():
                now = probe.get_clock().now().nanoseconds * 1e-9
                for pub, handle in zip(pubs, ('left', 'right')):
                    pub.publish(array_to_wrench(PUSH, now, f'{handle}_load_cell'))
                spin_until(probe, lambda: False, 0.02, executor)

        began = probe.get_clock().now().nanoseconds * 1e-9
        pushes = iter(range(100))     # ~2 s of pushing (longer on a loaded machine: the figures use the span)
        push_until(lambda: next(pushes, None) is None)
        ended = probe.get_clock().now().nanoseconds * 1e-9
        given_up = time.monotonic() + 60.0
        newest = lambda topic: stamp_to_seconds(received[topic][-1].header.stamp) if received[topic] else 0.0  # noqa
        push_until(lambda: newest(ODOMETRY_TOPIC) >= ended or time.monotonic() > given_up)   # the ticks up to it
        assert newest(ODOMETRY_TOPIC) >= ended, 'stopped ticking'
        assert compiled_signatures() == compiled, 'a kernel compiled on a tick, not at configure'
        within = lambda topic: [m for m in received[topic] if began <= stamp_to_seconds(m.header.stamp) < ended]  # noqa
        ticks, paths = len(within(ODOMETRY_TOPIC)), within(PREDICTED_PATH_TOPIC)
    finally:
        for n in (probe, node):
            if n is not None:
                n.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
    stamps = [stamp_to_seconds(m.header.stamp) for m in within(ODOMETRY_TOPIC)]
    assert ticks >= 2 and np.all(np.diff(stamps) > 0.5 / 200.0)   # ticks on, each period at most once
    assert len(paths) >= 2             # a prediction, then the next: the look-ahead goes on beside the ticks
    assert abs(len(received[STOP_PATH_TOPIC]) - len(received[PREDICTED_PATH_TOPIC])) <= 1    # both per prediction
    for msg in paths:
        assert len(msg.poses) == HORIZON.steps // HORIZON.every + 1
        times = [stamp_to_seconds(p.header.stamp) - stamp_to_seconds(msg.header.stamp) for p in msg.poses]
        assert np.allclose(times, np.arange(len(times)) * HORIZON.path_dt, atol=1e-6)
    numbers = [v for topic in (PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC) for msg in received[topic] for p in msg.poses
               for v in (p.pose.position.x, p.pose.position.y, p.pose.orientation.z, p.pose.orientation.w)]
    assert numbers and all(map(math.isfinite, numbers))
    summary = received[LOOKAHEAD_TOPIC][-1]
    assert [d.label for d in summary.layout.dim] == list(FIELDS) and all(map(math.isfinite, summary.data))
    assert summary.data[STOP_DISTANCE] > 1.0 and summary.data[STOP_TIME] == NONE  # fast: rolls on past 2 s
    last_path = paths[-1].poses
    assert last_path[-1].pose.position.x > last_path[0].pose.position.x + 0.1      # and keeps going forward
    markers = received[MARKERS_TOPIC][-1].markers
    assert {m.ns for m in markers} >= {'footprint', 'wheels', 'handle_forces', 'normal_forces', 'predicted_path',
                                       'stop_path'}
    assert all(math.isfinite(v) for m in markers for p in m.points for v in (p.x, p.y, p.z))


SAMPLE = CONFIG.parents[1] / 'test' / 'data' / 'sample_bag'
SAMPLE_PARAMS = [CONFIG, CONFIG.parent / 'wet_floor.yaml']     # as the sample (the demo run) was recorded


@pytest.fixture(scope='module')
def sample_settings():
    from walker_dynamics.tools.offline.offline_run import load_settings
    return load_settings(SAMPLE_PARAMS)


@pytest.fixture(scope='module')
def sample_lookahead(sample_settings):
    from walker_dynamics.tools.offline.offline_run import run
    return run(SAMPLE, sample_settings, horizon=True).table


def onsets(table, bit: int) -> np.ndarray:
    """Times (s) where ``bit`` of the published slip_mode rises."""
    on = (table['slip_mode'] & bit) != 0
    return table['t'][np.flatnonzero(on & ~np.concatenate(([False], on[:-1])))]


def predicted_at(table, field: str, event_t: float) -> tuple[float, float]:
    """(time it was made, predicted time of the event) of the last prediction made before ``event_t``."""
    rows = np.flatnonzero(table['lookahead_t'] < event_t - 1e-9)
    row = rows[-1]
    return float(table['lookahead_t'][row]), float(table['lookahead_t'][row] + table[field][row])


def assert_warned_ahead(table, event_bit: int, warning_bit: int, field: str) -> float:
    """The one rise of ``event_bit``: ``warning_bit`` is up at least one horizon period before it and
    stays up until it; the last prediction made before it gives its time within 0.1 s. Returns the lead."""
    from walker_dynamics.tools.offline.events import warnings_ahead
    [(onset, first)] = warnings_ahead(table['slip_mode'], event_bit, warning_bit)
    assert first >= 0, 'the warning was not up at the event'
    event = table['t'][onset]
    lead = event - table['t'][first]
    assert HORIZON.period - 0.01 <= lead <= HORIZON.horizon, f'event at {event:.3f} s, warned {lead:.3f} s before'
    made, predicted = predicted_at(table, field, event)
    assert predicted > made and abs(predicted - event) <= 0.1, (made, predicted, event)
    return lead


def test_lift_is_predicted_before_the_lean_lifts_a_wheel(sample_lookahead):
    """Demo lean (13.0–13.4 s ramp): "lift predicted" is up before the lift-off and stays up until
    it; the last prediction before it gives the lift-off time within 0.1 s. With the shipped load
    transfer the held lean alone is 0.11 s late: the trend roll-out makes it (test below)."""
    from walker_dynamics.interface.messages import LIFTED_BIT
    lifts = onsets(sample_lookahead, LIFTED_BIT)
    assert len(lifts) == 1 and 13.0 < lifts[0] < 14.4
    assert_warned_ahead(sample_lookahead, LIFTED_BIT, LIFT_PREDICTED_BIT, 'time_to_lift')


def test_slide_on_the_wet_floor_is_predicted_before_the_shove_breaks_the_rear_wheels_away(sample_lookahead):
    """Demo shove on the wet floor (ramp 10.5–10.8 s): the held shove is below the break-away force
    until the tick that slides, but it is still growing; the trend roll-out runs it on and warns
    ahead, with the slide time within 0.1 s."""
    rear = onsets(sample_lookahead, 1)
    assert len(rear) == 1 and 10.5 < rear[0] < 10.8
    assert_warned_ahead(sample_lookahead, 1, SLIDE_PREDICTED_BIT, 'time_to_rear_slide')


def test_without_the_trend_neither_warning_comes_ahead(sample_settings):
    """What the trend roll-out adds: the same run with ``trend`` 0 warns of the slide only at the
    tick that slides (lead 0) and gives the lift-off time more than 0.1 s late."""
    import dataclasses

    from walker_dynamics.interface.messages import LIFTED_BIT
    from walker_dynamics.tools.offline.events import warnings_ahead
    from walker_dynamics.tools.offline.offline_run import run
    settings = dataclasses.replace(sample_settings, horizon=dataclasses.replace(sample_settings.horizon, trend=0.0))
    table = run(SAMPLE, settings, horizon=True).table
    [(onset, first)] = warnings_ahead(table['slip_mode'], 1, SLIDE_PREDICTED_BIT)
    assert first < 0 or table['t'][onset] - table['t'][first] < HORIZON.period - 0.01
    lift = onsets(table, LIFTED_BIT)[0]
    made, predicted = predicted_at(table, 'time_to_lift', lift)
    assert predicted < made or abs(predicted - lift) > 0.1


def test_warnings_are_followed_by_their_event_on_the_demo_run(sample_lookahead):
    """Never crying wolf for long: of the 3,200 ticks of the demo run, under 1 % carry a slide (lift)
    warning with no slide (lift) within the horizon after it (the trend extrapolates the end of a ramp)."""
    from walker_dynamics.interface.messages import LIFTED_BIT
    t, mode = sample_lookahead['t'], sample_lookahead['slip_mode'].astype(int)
    for warning, event in ((SLIDE_PREDICTED_BIT, 3), (LIFT_PREDICTED_BIT, LIFTED_BIT)):
        happens = (mode & event) != 0
        false = [k for k in np.flatnonzero(mode & warning)
                 if not happens[(t >= t[k] - 1e-9) & (t <= t[k] + HORIZON.horizon)].any()]
        assert len(false) < 0.01 * len(t), (warning, len(false), t[false][:5])


def test_the_trend_roll_out_is_the_model_run_forward_with_the_ramped_wrenches():
    """A sideways push growing at 40 N/s per handle: the predicted lift time equals stepping the model with
    the wrenches ramped at each step's midpoint (``trended``); the held push does not lift at all."""
    from walker_dynamics.engine.lookahead import trended
    start, growth = wrench(fx=-4.0), wrench(fx=-40.0)
    predictor = Predictor(HORIZON)
    state = MODEL.initial_state()
    predictor.predict(MODEL.constants, state.packed, start - growth * HORIZON.period, start - growth * HORIZON.period,
                      stamp=1.0 - HORIZON.period)
    prediction = predictor.predict(MODEL.constants, state.packed, start, start, stamp=1.0)
    wrenches, applied = np.concatenate([start, start]), np.empty(12)
    rate = np.concatenate([growth, growth])
    lifted_at = NONE
    for n in range(HORIZON.trend_steps):
        if state.lifted:
            lifted_at = n * HORIZON.step
            break
        trended(wrenches, rate, (n + 0.5) * HORIZON.step, applied)
        state = MODEL.step(state, applied[0:6], applied[6:12], HORIZON.step)
    assert 0.0 < lifted_at < HORIZON.trend, 'the growing push lifts a wheel within the trend'
    assert prediction.summary[TIME_TO_LIFT] == pytest.approx(lifted_at, abs=1e-12)
    assert prediction.warning_bits & LIFT_PREDICTED_BIT
    held = Predictor(HORIZON).predict(MODEL.constants, MODEL.initial_state().packed, start, start)
    assert held.summary[TIME_TO_LIFT] == NONE


def test_an_easing_push_trends_to_zero_never_to_a_pull():
    from walker_dynamics.engine.lookahead import trended
    wrenches = np.array([10.0, -4.0, -20.0, 0.0, 0.5, 0.0] * 2)
    rate = np.array([-100.0, 100.0, 10.0, 3.0, 0.0, 0.0] * 2)
    out = np.empty(12)
    trended(wrenches, rate, 0.3, out)
    assert list(out[0:6]) == [0.0, 0.0, -17.0, pytest.approx(0.9), 0.5, 0.0]


def test_a_steady_push_has_no_trend_and_predicts_as_held():
    state = rolling_state()
    trending, plain = Predictor(HORIZON), Predictor(HORIZON)
    for k in range(4):
        with_stamps = trending.predict(MODEL.constants, state.packed, PUSH, PUSH, stamp=k * HORIZON.period)
    assert np.array_equal(with_stamps.summary, plain.predict(MODEL.constants, state.packed, PUSH, PUSH).summary)


def test_offline_horizon_adds_the_topics_and_columns_and_keeps_the_rest(sample_settings, tmp_path):
    from walker_dynamics.bags import BagReader
    from walker_dynamics.interface.messages import LOOKAHEAD_TOPIC, MARKERS_TOPIC, PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC
    from walker_dynamics.tools.offline.lookahead_replay import LOOKAHEAD_COLUMNS
    from walker_dynamics.tools.offline.offline_run import process, run
    from walker_dynamics.tools.offline.table_csv import read_csv
    from walker_dynamics.tools.offline.ticks import COLUMNS
    plain = run(SAMPLE, sample_settings).table
    result = process(SAMPLE, tmp_path / 'out', SAMPLE_PARAMS, show_progress=False, horizon=True, csv=True)
    table = read_csv(tmp_path / 'out' / 'model_output.csv')
    assert tuple(table) == COLUMNS + LOOKAHEAD_COLUMNS
    for name in COLUMNS:                                    # the model's outputs are unchanged
        if name != 'slip_mode':
            assert np.array_equal(table[name], plain[name]), name
    assert np.array_equal(table['slip_mode'] & 7, plain['slip_mode'])
    assert all(np.all(np.isfinite(table[name])) for name in LOOKAHEAD_COLUMNS)
    predictions = len(np.unique(table['lookahead_t']))
    duration = table['t'][-1] - table['t'][0]
    assert abs(predictions - duration / HORIZON.period) <= 2
    with BagReader(tmp_path / 'out' / 'model_output') as bag:
        topics = (PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC)
        counts = {topic: bag.topics[topic].count for topic in topics}
    assert set(counts.values()) == {predictions}
    assert np.array_equal(result.table['slip_mode'], table['slip_mode'])


def test_shipped_views_show_the_look_ahead_topics_and_only_published_ones():
    import json
    import re

    import yaml

    from walker_dynamics.interface import messages
    published = {value for name, value in vars(messages).items() if name.endswith('_TOPIC')}
    rviz = yaml.safe_load((CONFIG.parent / 'walker.rviz').read_text())
    rviz_topics = {d['Topic']['Value'] for d in rviz['Visualization Manager']['Displays'] if 'Topic' in d}
    foxglove = (CONFIG.parent / 'walker_foxglove.json').read_text()
    foxglove_topics = set(json.loads(foxglove)['configById']['3D!walker']['topics'])
    foxglove_topics |= set(re.findall(r'"(/walker/[a-z_]+)[.\[]', foxglove))
    shown = {messages.PREDICTED_PATH_TOPIC, messages.STOP_PATH_TOPIC, messages.MARKERS_TOPIC}
    assert shown <= rviz_topics <= published
    assert rviz['Visualization Manager']['Global Options']['Fixed Frame'] == 'odom'
    assert shown | {messages.LOOKAHEAD_TOPIC} <= foxglove_topics <= published
    fields = re.findall(r'/walker/lookahead\.data\[(\d)\]", "enabled": true, "timestampMethod": "receiveTime", '
                        r'"label": "([a-z_]+)"', foxglove)
    assert fields and all(FIELDS[int(i)] == label for i, label in fields)


def test_the_background_predictor_gives_the_predictors_predictions_in_order():
    """model_node's look-ahead thread: the same predictions, trend included, as Predictor called inline;
    ``forget`` drops one under way and the trend's history."""
    from walker_dynamics.engine.lookahead import BackgroundPredictor
    state = rolling_state(0.5)
    inline, background = Predictor(HORIZON), BackgroundPredictor(HORIZON)
    try:
        for k in range(4):
            push = PUSH * (1.0 + 0.2 * k)                       # a growing push: the trend roll-out runs
            expected = inline.predict(MODEL.constants, state.packed, push, push, stamp=k * HORIZON.period)
            background.submit(MODEL.constants, state.packed, push, push, k * HORIZON.period)
            got = background.collect()
            assert np.array_equal(got.summary, expected.summary) and np.array_equal(got.hold, expected.hold)
        assert background.collect() is None
        rest, easy, tipping = MODEL.initial_state().packed, wrench(fx=-2.0), wrench(fx=-4.0)
        background.submit(MODEL.constants, rest, easy, easy, 1.0)
        background.forget()
        assert background.collect() is None
        after = background.predictor.predict(MODEL.constants, rest, tipping, tipping, stamp=1.05)
        assert after.summary[TIME_TO_LIFT] == NONE        # remembered, the -40 N/s trend would lift a wheel
    finally:
        background.close()


def same_bits(a, b) -> bool:
    """Whether two arrays are equal bit for bit (dtype, shape and bytes: −0.0 and NaN too)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_offline_predictions_on_worker_threads_are_the_one_threads_bit_for_bit(sample_settings, monkeypatch):
    """``offline --horizon`` runs its kernels on a few threads (``predict_all``): on the sample with the
    wet floor (slides, a lift, growing pushes) every prediction, in order, its trend rate and the slip
    bits are bit for bit those made one after another on one thread."""
    import dataclasses

    from walker_dynamics.bags import BagReader
    from walker_dynamics.engine.lookahead import Prediction
    from walker_dynamics.engine.loop import run_loop
    from walker_dynamics.tools.offline.lookahead_replay import lookahead_of
    from walker_dynamics.tools.offline.ticks import Ticks
    from walker_dynamics.tools.offline.wrench_input import wrench_samples
    with BagReader(SAMPLE, gap_s=sample_settings.runner.input_timeout) as reader:
        samples = wrench_samples(reader)
    model = WalkerModel(sample_settings.params)
    ticks = Ticks.of(run_loop(model, sample_settings.runner, *samples), 0.0)
    rates, rate_of = [], Predictor._rate

    def recorded(self, stamp, wrenches):
        rates.append(rate_of(self, stamp, wrenches))
        return rates[-1]
    monkeypatch.setattr(Predictor, '_rate', recorded)
    one = lookahead_of(ticks, model, sample_settings.horizon, workers=1)
    one_rates, rates[:] = rates[:], []
    pooled = lookahead_of(ticks, model, sample_settings.horizon, workers=3)
    assert len(one.predictions) > 300 and sum(rate.any() for rate in one_rates) > 50    # the trend ran
    assert len(rates) == len(one_rates) and all(map(same_bits, rates, one_rates))
    assert len(pooled.predictions) == len(one.predictions)
    for a, b in zip(one.predictions, pooled.predictions):
        assert all(same_bits(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(Prediction))
    assert same_bits(one.rows, pooled.rows) and same_bits(one.latest, pooled.latest)
    assert same_bits(one.ticks.values, pooled.ticks.values)
    columns = pooled.columns()
    assert all(same_bits(values, columns[name]) for name, values in one.columns().items())


def test_a_failing_kernel_on_a_worker_thread_raises_as_on_one_thread_and_leaves_no_thread():
    """``predict_all``: an input the kernel cannot take (no state) raises in the caller the error one
    thread gives, and no worker thread outlives the call."""
    import threading

    from walker_dynamics.engine.lookahead import predict_all
    state = rolling_state(0.5).packed
    inputs = [(MODEL.constants, None if k == 5 else state, PUSH, PUSH, k * HORIZON.period) for k in range(12)]
    with pytest.raises(Exception) as inline:
        predict_all(Predictor(HORIZON), inputs, workers=1)
    threads = set(threading.enumerate())
    with pytest.raises(type(inline.value)):
        predict_all(Predictor(HORIZON), inputs, workers=3)
    assert set(threading.enumerate()) == threads


@pytest.mark.parametrize('name, value', [('horizon_trend_s', -0.1), ('horizon_trend_s', 3.0),
                                         ('horizon_trend_window', 0.0), ('horizon_period', -1.0)])
def test_model_node_refuses_a_bad_horizon_parameter_naming_it(name, value):
    """What configure (and ``ros2 param set``) checks: the look-ahead's parameters with model_node's others."""
    import dataclasses

    from walker_dynamics.interface.model_parameters import MODEL_PREFIX, PARAMETERS, settings_from
    from walker_dynamics.model import WalkerParams
    values = {spec.name: spec.default for spec in PARAMETERS.values()}
    values.update({MODEL_PREFIX + key: v for key, v in dataclasses.asdict(WalkerParams.from_yaml(CONFIG)).items()})
    assert settings_from(values).horizon == HORIZON
    with pytest.raises(ValueError) as error:
        settings_from({**values, name: value})
    assert error.value.name == name


def test_the_next_prediction_time_never_overflows():
    """floor(stamp / period) of a wall-clock stamp and a period of 1e-300 s overflowed
    (OverflowError on the first tick); a grid finer than a float at ``stamp`` gives the next float."""
    stamp = 1.8e9
    for period in (1e-300, 1e-9, 0.05):
        due = next_prediction(stamp, period)
        assert math.isfinite(due) and stamp < due <= stamp + max(period, 1e-6) + 1e-6
    assert next_prediction(1.02, 0.05) == pytest.approx(1.05)
