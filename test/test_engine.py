"""ModelRunner (pure): mounting rotation, zero-order hold, stale inputs, dropped samples, time jumps,
bounded catch-up, one result per period, wrenches chosen by stamps (input_delay, late samples),
determinism, and the translation of its results into ROS messages."""
from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np
import pytest

from walker_dynamics.engine import layout
from walker_dynamics.engine import (
    IDENTITY_ROTATION, DropReason, InvalidRunnerParameterError, ModelRunner, RunnerConfig,
    UnknownHandleError)
from walker_dynamics.interface.messages import (
    NonFiniteOutputError, OutputConfig, TickEncoder, array_to_wrench, seconds_to_stamp, slip_mode_byte,
    stamp_to_seconds, tick_outputs, wrench_values)
from walker_dynamics.model import Mode, WalkerModel, WalkerParams, WalkerState
from walker_dynamics.model.frames import odometry_from_state
from walker_dynamics.model.layout import NORMAL, Q, QD, STICKING

from ros_fixtures import REPO

PARAMS = WalkerParams.from_yaml(REPO / 'config' / 'walker.yaml')
PUSH = np.array([0.0, 12.0, 0.0, 0.0, 0.0, 0.0])
# Load cell mounted turned by +90° about z: its x axis points forward (frame-1 y), its y axis left.
QUARTER_TURN = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def make_runner(**config) -> ModelRunner:
    return ModelRunner(WalkerModel(PARAMS), RunnerConfig(**config))


class TickMessages(typing.NamedTuple):
    odometry: object
    caster_joint: object
    normal_forces: object
    constraint_forces: object
    slip_mode: object


def tick_messages(result, config: OutputConfig) -> TickMessages:
    """The five messages model_node publishes for a tick: TickEncoder's bytes, read back by rclpy."""
    from geometry_msgs.msg import Vector3Stamped
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import UInt8
    types = (Odometry, JointState, Vector3Stamped, Vector3Stamped, UInt8)
    return TickMessages(*(deserialize_message(data, msg_type)
                          for data, msg_type in zip(TickEncoder(config).encode(tick_outputs(result)), types)))


def run_core(model: WalkerModel, left, right, steps: int, dt: float, state=None):
    """``WalkerModel.step`` applied ``steps`` times from rest at the origin, caster trailing."""
    state = model.initial_state(x_w=0.0, y_w=0.0, theta_w=0.0, theta_c=math.pi) if state is None else state
    for _ in range(steps):
        state = model.step(state, left, right, dt)
    return state


def forward_travel(push_force: float, t: float) -> float:
    """m, y_w after pushing straight forward with ``push_force`` N (sum over both handles) for ``t`` s
    from rest: s = a·t²/2, a = (F − μ·m·g)/m with m = m1 + m2. A horizontal push adds no vertical
    force, so N1 + N2 + N3 = m·g and the rolling resistance μ·ΣN stays constant."""
    mass = PARAMS.m1 + PARAMS.m2
    return 0.5 * (push_force - PARAMS.mu * mass * PARAMS.g) / mass * t * t


def assert_same_state(a, b) -> None:
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.qd, b.qd)
    assert a.mode == b.mode


def test_ticks_equal_the_core_steps_with_the_held_wrench():
    runner = make_runner(rate_hz=200.0, substeps=4)
    runner.tick(0.0)
    runner.on_wrench('left', 0.0, PUSH)
    runner.on_wrench('right', 0.0, 0.5 * PUSH)
    for k in range(1, 31):
        result, = runner.tick(k / 200.0)
    assert result.steps == 4 and result.stamp == pytest.approx(30 / 200.0)
    expected = run_core(runner.model, PUSH, 0.5 * PUSH, 30 * 4, 1.0 / 800.0)
    assert_same_state(result.state, expected)
    assert odometry_from_state(result.state.q, result.state.qd)[0] > 0.0


def test_mounting_rotation_turns_force_and_torque_into_frame_1_axes():
    runner = make_runner(mounting={'left': QUARTER_TURN, 'right': IDENTITY_ROTATION})
    runner.on_wrench('left', 0.0, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    runner.on_wrench('right', 0.0, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_allclose(runner.held_wrench('left'), [-2.0, 1.0, 3.0, -5.0, 4.0, 6.0])
    np.testing.assert_allclose(runner.held_wrench('right'), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])


def test_a_push_along_the_mounted_cell_x_drives_the_walker_forward():
    mounted = make_runner(mounting={'left': QUARTER_TURN, 'right': QUARTER_TURN})
    plain = make_runner()
    cell_push = np.array([12.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for runner, wrench in ((mounted, cell_push), (plain, PUSH)):
        runner.tick(0.0)
        for handle in ('left', 'right'):
            runner.on_wrench(handle, 0.0, wrench)
        for k in range(1, 41):
            runner.tick(k / 200.0)
    np.testing.assert_allclose(mounted.state.q, plain.state.q, atol=1e-12)
    assert odometry_from_state(mounted.state.q, mounted.state.qd)[0] > 0.0


def test_zero_order_hold_keeps_the_last_sample_between_samples():
    sparse, dense = make_runner(), make_runner()
    for runner in (sparse, dense):
        runner.tick(0.0)
    sparse.on_wrench('left', 0.0, PUSH)
    sparse.on_wrench('right', 0.0, PUSH)
    for k in range(1, 21):
        dense.on_wrench('left', k / 200.0, PUSH)
        dense.on_wrench('right', k / 200.0, PUSH)
        (a,), (b,) = sparse.tick(k / 200.0), dense.tick(k / 200.0)
        assert_same_state(a.state, b.state)
    assert a.stale == (False, False)
    # the held push acted on every step: the core's steps with the same wrenches, and F = m·a
    substeps = sparse.config.substeps
    assert_same_state(a.state, run_core(sparse.model, PUSH, PUSH, 20 * substeps, 1.0 / (200.0 * substeps)))
    assert a.state.q[1] == pytest.approx(forward_travel(2 * PUSH[1], 20 / 200.0), rel=1e-6)  # ~1.1 cm
    assert abs(a.state.q[0]) < 1e-12 and abs(a.state.q[2]) < 1e-12  # straight ahead, no turn


def test_a_silent_handle_goes_stale_and_counts_as_zero():
    runner = make_runner(rate_hz=200.0, substeps=2, input_timeout=0.05)
    runner.tick(0.0)
    runner.on_wrench('left', 0.0, PUSH)
    runner.on_wrench('right', 0.0, PUSH)
    states = {}
    for k in range(1, 21):
        runner.on_wrench('right', k / 200.0, PUSH)
        states[k], = runner.tick(k / 200.0)
    assert states[10].stale == (False, False)  # 0.05 s: not yet longer than the timeout
    assert states[11].stale == (True, False)
    held = run_core(runner.model, PUSH, PUSH, 10 * 2, 1.0 / 400.0)
    expected = run_core(runner.model, np.zeros(6), PUSH, 10 * 2, 1.0 / 400.0, state=held)
    assert_same_state(states[20].state, expected)
    runner.on_wrench('left', 0.101, PUSH)
    assert runner.tick(21 / 200.0)[0].stale == (False, False)


def test_handles_never_heard_of_go_stale_after_the_timeout_from_the_first_tick():
    runner = make_runner(input_timeout=0.1)
    assert runner.tick(5.0)[0].stale == (False, False)
    assert [r.stale for r in runner.tick(5.2)] == [(True, True)] * 10


@pytest.mark.parametrize('wrench, reason', [
    ([math.nan, 0, 0, 0, 0, 0], DropReason.NON_FINITE),
    ([0, 0, 0, 0, 0, math.inf], DropReason.NON_FINITE),
    ([0, 1600.0, 0, 0, 0, 0], DropReason.ABSURD),
    ([0, 0, 0, 0, -301.0, 0], DropReason.ABSURD),
])
def test_bad_samples_are_dropped_counted_and_never_held(wrench, reason):
    runner = make_runner(max_force=1500.0, max_torque=300.0)
    assert runner.on_wrench('left', 0.0, PUSH) is None
    assert runner.on_wrench('left', 0.01, wrench) is reason
    counts = runner.counters.handles['left']
    assert getattr(counts, reason.value) == 1 and counts.dropped == 1 and counts.accepted == 1
    assert counts.received == 2
    np.testing.assert_array_equal(runner.held_wrench('left'), PUSH)
    assert runner.counters.handles['right'].received == 0


def test_a_non_finite_stamp_is_dropped():
    assert make_runner().on_wrench('right', math.nan, PUSH) is DropReason.NON_FINITE


def test_out_of_order_samples_are_dropped_and_equal_stamps_kept():
    runner = make_runner()
    assert runner.on_wrench('right', 1.0, PUSH) is None
    assert runner.on_wrench('right', 0.5, 2 * PUSH) is DropReason.OUT_OF_ORDER
    assert runner.on_wrench('left', 0.5, 2 * PUSH) is None  # each handle has its own order
    assert runner.on_wrench('right', 1.0, 3 * PUSH) is None
    np.testing.assert_array_equal(runner.held_wrench('right'), 3 * PUSH)
    assert runner.counters.handles['right'].out_of_order == 1


def test_sums_that_overflow_are_still_told_apart_from_non_finite_values():
    """The fast finiteness check sums the values; a finite sample whose sum overflows is absurd."""
    runner = make_runner()
    assert runner.on_wrench('left', 0.0, [1e308, 1e308, 0.0, 0.0, 0.0, 0.0]) is DropReason.ABSURD
    assert runner.on_wrench('left', 0.0, [1e308, 0.0, 0.0, 0.0, 0.0, -math.inf]) is DropReason.NON_FINITE
    assert runner.on_wrench('left', math.inf, PUSH) is DropReason.NON_FINITE
    counts = runner.counters.handles['left']
    assert (counts.absurd, counts.non_finite, counts.accepted, counts.received) == (1, 2, 0, 3)


@pytest.mark.parametrize('wrench', [[0.0, -0.0, 2.5, -1e-300, 7.0, -3.0],
                                    [-0.0, -0.0, -0.0, -0.0, -0.0, -0.0]])
def test_identity_mounting_holds_exactly_what_the_matrix_product_gives(wrench):
    """The identity shortcut equals R·v bit for bit (the product's sum turns -0.0 into 0.0)."""
    runner = make_runner()
    runner.on_wrench('left', 0.0, wrench)
    identity = [IDENTITY_ROTATION[3 * i:3 * i + 3] for i in range(3)]
    expected = [sum(identity[i][j] * wrench[3 * part + j] for j in range(3)) for part in range(2) for i in range(3)]
    held = runner.held_wrench('left')
    assert [math.copysign(1.0, v) for v in held] == [math.copysign(1.0, v) for v in expected]
    np.testing.assert_array_equal(held, expected)


def test_samples_may_be_lists_tuples_or_arrays_and_give_the_same_state():
    left, right = [0.0, 12.0, 0.0, 0.0, 0.0, 1.0], [1.0, 12.0, 0.0, 0.0, 0.0, 0.0]
    states = []
    for kind in (list, tuple, np.array):
        runner = make_runner()
        runner.tick(0.0)
        runner.on_wrench('left', 0.0, kind(left))
        runner.on_wrench('right', 0.0, kind(right))
        for k in range(1, 11):
            result, = runner.tick(k / 200.0)
        states.append(result.state)
    for state in states[1:]:
        assert_same_state(state, states[0])
    # ... and the state the core gives for these wrenches: forward by F = m·a, turned left by the
    # net yaw moment 1 N·m − 0.1 m·1 N (the right handle's sideways 1 N acts 0.1 m ahead of the axle)
    substeps = runner.config.substeps
    assert_same_state(states[0], run_core(runner.model, np.array(left), np.array(right),
                                          10 * substeps, 1.0 / (200.0 * substeps)))
    assert states[0].q[1] == pytest.approx(forward_travel(24.0, 10 / 200.0), rel=1e-3)
    assert states[0].q[2] > 1e-4
    with pytest.raises(ValueError):
        make_runner().on_wrench('left', 0.0, [1.0, 2.0])


def test_a_result_carries_the_wrenches_its_period_integrated_zero_while_stale():
    runner = make_runner(mounting={'left': QUARTER_TURN, 'right': IDENTITY_ROTATION}, input_timeout=0.05)
    runner.tick(0.0)
    runner.on_wrench('right', 0.0, PUSH)
    for k in range(1, 12):
        runner.on_wrench('left', k / 200.0, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        result, = runner.tick(k / 200.0)
    assert result.stale == (False, True)           # right: its sample is 0.055 s old at the period's end
    assert result.used == ((-2.0, 1.0, 3.0, -5.0, 4.0, 6.0), (0.0,) * 6)
    assert runner.tick(0.0)[0].used == ((0.0,) * 6, (0.0,) * 6)    # the clock jumped back: nothing integrated


def test_counter_snapshots_are_independent_copies():
    runner = make_runner()
    runner.on_wrench('left', 0.0, PUSH)
    first = runner.tick(0.0)[-1].counters
    runner.on_wrench('left', 0.01, [math.nan] * 6)
    second = runner.tick(0.01)[-1].counters
    assert (first.handles['left'].received, first.handles['left'].non_finite, first.ticks) == (1, 0, 1)
    assert (second.handles['left'].received, second.handles['left'].non_finite, second.ticks) == (2, 1, 2)
    assert runner.counters.handles['left'] is not second.handles['left']


def test_unknown_handle_is_an_error():
    with pytest.raises(UnknownHandleError):
        make_runner().on_wrench('middle', 0.0, PUSH)


def test_a_jump_back_in_time_resets_to_the_initial_pose():
    runner = make_runner(initial_pose=(0.1, 0.2, 0.3))
    runner.tick(10.0)
    for k in range(1, 41):
        runner.on_wrench('left', 10.0 + k / 200.0, PUSH)
        runner.on_wrench('right', 10.0 + k / 200.0, PUSH)
        runner.tick(10.0 + k / 200.0)
    moved = runner.state.q.copy()
    result, = runner.tick(2.0)  # the bag looped
    assert result.time_reset and result.steps == 0
    assert result.counters.time_resets == 1
    np.testing.assert_array_equal(result.state.q, [0.1, 0.2, 0.3, math.pi])
    np.testing.assert_array_equal(result.state.qd, np.zeros(4))
    assert not np.array_equal(moved, result.state.q)
    assert runner.on_wrench('left', 2.0, PUSH) is None  # the old stamps are forgotten too
    later, = runner.tick(2.005)
    assert not later.time_reset and later.steps == runner.config.substeps


def test_a_late_tick_catches_up_at_most_max_catchup_ticks_and_drops_the_rest():
    runner = make_runner(rate_hz=100.0, substeps=2, max_catchup_ticks=3, input_timeout=1.0)
    runner.tick(0.0)
    runner.on_wrench('left', 0.0, PUSH)
    runner.on_wrench('right', 0.0, PUSH)
    results = runner.tick(0.5)  # 50 periods late: the last three, each its own result with its own stamp
    assert [r.steps for r in results] == [2, 2, 2]
    assert [r.stamp for r in results] == pytest.approx([0.48, 0.49, 0.5])
    result = results[-1]
    assert result.counters.overruns == 1 and result.counters.skipped_periods == 47
    assert_same_state(result.state, run_core(runner.model, PUSH, PUSH, 6, 1.0 / 200.0))
    following, = runner.tick(0.51)
    assert following.steps == 2 and following.stamp == pytest.approx(0.51)
    assert following.counters.overruns == 1


def test_a_late_tick_gives_each_period_its_own_result_with_the_wrench_stamped_in_it():
    """Four periods at once, 2 ms late, with a sample of the next period already taken: the same
    results, bit for bit, as a runner ticked on time (stamps, states, wrenches used)."""
    rng = np.random.default_rng(5)
    wrenches = [PUSH + rng.normal(0.0, 5.0, 6) for _ in range(42)]
    on_time, late = make_runner(), make_runner()
    for runner in (on_time, late):
        runner.tick(0.0)
    expected, got = [], []
    for k in range(1, 42):
        for handle in ('left', 'right'):
            on_time.on_wrench(handle, (k - 0.5) / 200.0, wrenches[k])
            late.on_wrench(handle, (k - 0.5) / 200.0, wrenches[k])
            if k < 41:
                late.on_wrench(handle, (k + 0.5) / 200.0, wrenches[k + 1])
        expected += on_time.tick(k / 200.0)
        if k % 4 == 0:
            got += late.tick(k / 200.0 + 0.002)
    late.on_wrench('left', 0.0, PUSH)     # stamped in a period integrated long ago: counted late
    expected = [r for r in expected if r.stamp <= got[-1].stamp]
    assert [r.stamp for r in got] == [r.stamp for r in expected] and len(got) == 40
    for a, b in zip(got, expected):
        assert a.used == b.used and a.steps == b.steps == 2
        assert_same_state(a.state, b.state)
    assert late.counters.overruns == 10 and late.counters.handles['left'].late == 0


def test_the_wrench_of_a_period_does_not_depend_on_whether_the_tick_or_the_sample_came_first():
    sample_first, tick_first = make_runner(), make_runner()
    for runner in (sample_first, tick_first):
        runner.tick(0.0)
        runner.on_wrench('left', 0.004, PUSH)
        runner.on_wrench('right', 0.004, PUSH)
    sample_first.on_wrench('left', 0.006, 3 * PUSH)   # stamped in the next period, taken before the tick
    (a,), (b,) = sample_first.tick(0.0055), tick_first.tick(0.005)
    tick_first.on_wrench('left', 0.006, 3 * PUSH)
    assert a.used == b.used == (tuple(PUSH), tuple(PUSH)) and a.stamp == b.stamp
    assert_same_state(a.state, b.state)
    (a,), (b,) = sample_first.tick(0.010), tick_first.tick(0.010)
    assert a.used == b.used == (tuple(3 * PUSH), tuple(PUSH))
    assert_same_state(a.state, b.state)


def test_a_sample_within_input_delay_is_integrated_in_its_period_and_a_later_one_counted_late():
    """input_delay 10 ms at 200 Hz: the period ending at 15 ms is integrated by the tick at 25 ms. A
    sample stamped 12.5 ms that comes after the tick at 20 ms changes nothing; after the one at 25 ms
    it is late: counted, held from the next period on, and the run goes on."""
    runners = {name: make_runner(input_delay=0.01) for name in ('on_time', 'delayed', 'too_late')}
    for runner in runners.values():
        runner.tick(0.0)
        runner.on_wrench('left', 0.0, PUSH)
        runner.on_wrench('right', 0.0, PUSH)
    arrives = {'on_time': 3, 'delayed': 5, 'too_late': 6}   # taken before the tick at this many periods
    results = {name: [] for name in runners}
    for k in range(1, 41):
        for name, runner in runners.items():
            if arrives[name] == k:
                assert runner.on_wrench('left', 0.0125, 2 * PUSH) is None
            results[name] += runner.tick(k / 200.0)
    published = {name: [r for r in rows if r.steps] for name, rows in results.items()}
    assert [r.stamp for r in published['on_time']] == pytest.approx([k / 200.0 for k in range(1, 39)])
    for a, b in zip(published['delayed'], published['on_time']):
        assert a.stamp == b.stamp and a.used == b.used
        assert_same_state(a.state, b.state)
    on_time, too_late = published['on_time'], published['too_late']
    assert on_time[2].used[0] == tuple(2 * PUSH) and too_late[2].used[0] == tuple(PUSH)   # period 3 (15 ms)
    assert too_late[3].used[0] == tuple(2 * PUSH)
    assert [r.counters.handles['left'].late for r in (on_time[-1], published['delayed'][-1], too_late[-1])] \
        == [0, 0, 1]
    assert np.all(np.isfinite(too_late[-1].state.packed)) and too_late[-1].stamp == on_time[-1].stamp


def test_a_stamp_far_ahead_waits_in_the_buffer_and_overflows_into_the_hold_counted():
    runner = make_runner()
    runner.tick(0.0)
    runner.on_wrench('left', 10.0, PUSH)             # 2000 periods ahead: waits for its period
    for k in range(1, 21):
        result, = runner.tick(k / 200.0)
    assert result.used[0] == (0.0,) * 6
    for k in range(1, layout.BUFFER_SLOTS + 100):      # more periods ahead than the buffer holds
        runner.on_wrench('left', 10.0 + k / 200.0, (k % 7) * PUSH)
    assert runner.counters.handles['left'].late > 0
    result, = runner.tick(21 / 200.0)
    assert result.used[0] != (0.0,) * 6 and np.all(np.isfinite(result.state.packed))


def test_timer_jitter_below_half_a_period_neither_skips_nor_doubles_a_tick():
    runner = make_runner(rate_hz=200.0, substeps=1)
    runner.tick(1.0)
    jitter = np.random.default_rng(7).uniform(-0.4, 0.4, 200) / 200.0
    results = [result for k in range(200) for result in runner.tick(1.0 + (k + 1) / 200.0 + jitter[k])]
    assert [r.steps for r in results] == [1] * 200
    assert results[-1].counters.overruns == 0
    np.testing.assert_allclose(np.diff([r.stamp for r in results]), 1.0 / 200.0, atol=1e-9)


def test_same_inputs_give_the_same_outputs():
    rng = np.random.default_rng(3)
    samples = [(handle, k / 500.0, rng.normal(0.0, 8.0, 6) + PUSH) for k in range(200)
               for handle in ('left', 'right')]
    outputs = []
    for _ in range(2):
        runner = make_runner()
        runner.tick(0.0)
        trace = []
        for index, (handle, stamp, wrench) in enumerate(samples):
            runner.on_wrench(handle, stamp, wrench)
            if index % 10 == 9:
                trace += [(r.stamp, r.steps, *r.state.q, *r.state.qd) for r in runner.tick(stamp)]
        outputs.append(np.array(trace))
    np.testing.assert_array_equal(outputs[0], outputs[1])
    assert outputs[0][-1, 3] != 0.0


@pytest.mark.parametrize('config, name', [
    ({'rate_hz': 0.0}, 'rate_hz'), ({'rate_hz': 1001.0}, 'rate_hz'), ({'rate_hz': math.nan}, 'rate_hz'),
    ({'substeps': 0}, 'substeps'), ({'substeps': 2.5}, 'substeps'),
    ({'input_timeout': -1.0}, 'input_timeout'), ({'max_force': 0.0}, 'max_force'),
    ({'max_catchup_ticks': 0}, 'max_catchup_ticks'),
    ({'input_delay': -0.001}, 'input_delay'), ({'input_delay': 41.0}, 'input_delay'),  # > 8188 periods of 5 ms
    ({'mounting': {'left': (2.0, 0, 0, 0, 1, 0, 0, 0, 1), 'right': IDENTITY_ROTATION}},
     'left_handle.mounting_rotation'),
    ({'mounting': {'left': IDENTITY_ROTATION, 'right': (-1.0, 0, 0, 0, 1, 0, 0, 0, 1)}},
     'right_handle.mounting_rotation'),
    ({'mounting': {'left': IDENTITY_ROTATION, 'right': (1.0, 0.0)}}, 'right_handle.mounting_rotation'),
    ({'initial_pose': (0.0, math.inf, 0.0)}, 'initial_pose.y_w'),
])
def test_invalid_settings_name_the_parameter(config, name):
    with pytest.raises(InvalidRunnerParameterError) as raised:
        RunnerConfig(**config)
    assert raised.value.name == name
    assert repr(name) in str(raised.value)


# --- translation of tick results into messages -------------------------------------------------

def moved_result():
    runner = make_runner()
    runner.tick(3.0)
    runner.on_wrench('left', 3.0, PUSH)
    runner.on_wrench('right', 3.0, 1.5 * PUSH)
    for k in range(1, 81):
        result, = runner.tick(3.0 + k / 200.0)
    return result


def test_tick_messages_carry_the_state_with_one_stamp():
    result = moved_result()
    config = OutputConfig(pose_covariance_diagonal=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    messages = tick_messages(result, config)
    odometry = messages.odometry
    x, y, yaw, v_forward, v_left, yaw_rate = odometry_from_state(result.state.q, result.state.qd)
    assert (odometry.header.frame_id, odometry.child_frame_id) == ('odom', 'base_link')
    assert (odometry.pose.pose.position.x, odometry.pose.pose.position.y) == (x, y)
    assert 2.0 * math.atan2(odometry.pose.pose.orientation.z, odometry.pose.pose.orientation.w) \
        == pytest.approx(yaw, abs=1e-12)
    twist = odometry.twist.twist
    assert (twist.linear.x, twist.linear.y, twist.angular.z) == (v_forward, v_left, yaw_rate)
    assert x > 0.0 and yaw > 0.0
    assert [odometry.pose.covariance[7 * i] for i in range(6)] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert sum(odometry.pose.covariance) == 21.0
    assert list(messages.caster_joint.name) == ['caster_swivel']
    assert list(messages.caster_joint.position) == [result.state.q[3]]
    assert list(messages.caster_joint.velocity) == [result.state.qd[3]]
    normal = messages.normal_forces.vector
    assert (normal.x, normal.y, normal.z) == tuple(result.state.normal_forces)
    constraint = messages.constraint_forces.vector
    assert (constraint.x, constraint.y, constraint.z) == (*result.state.lam, 0.0)
    assert messages.slip_mode.data == slip_mode_byte(result.state)
    stamped = (odometry, messages.caster_joint, messages.normal_forces, messages.constraint_forces)
    stamps = {stamp_to_seconds(m.header.stamp) for m in stamped}
    assert len(stamps) == 1 and stamps.pop() == pytest.approx(3.4, abs=1e-9)


def edited(state: WalkerState, **values) -> WalkerState:
    """``state`` with parts of its packed buffer replaced (q, qd, normal_forces, sticking)."""
    packed = state.packed.copy()
    for name, value in values.items():
        packed[PACKED[name]] = value
    return WalkerState(packed)


PACKED = {'q': slice(Q, Q + 4), 'qd': slice(QD, QD + 4), 'normal_forces': slice(NORMAL, NORMAL + 3),
          'sticking': slice(STICKING, STICKING + 5)}
ROLLING, LIFTED = [1.0, 1.0, 1.0, 1.0, 1.0], [40.0, -1.0, 60.0]


def test_slip_mode_byte_bits():
    state = moved_result().state
    assert slip_mode_byte(edited(state, sticking=ROLLING, normal_forces=[40.0, 20.0, 20.0])) == 0
    assert slip_mode_byte(edited(state, sticking=[0.0, 1.0, 1.0, 1.0, 1.0])) == 1
    caster_sliding_lifted = edited(state, sticking=[1.0, 0.0, 1.0, 1.0, 1.0], normal_forces=LIFTED)
    assert caster_sliding_lifted.mode == Mode.CASTER_SLIDING and caster_sliding_lifted.lifted
    assert slip_mode_byte(caster_sliding_lifted) == 6


def test_a_non_finite_state_is_never_turned_into_messages():
    result = moved_result()
    broken = dataclasses.replace(result, state=edited(result.state, qd=[0.0, math.nan, 0.0, 0.0]))
    with pytest.raises(NonFiniteOutputError):
        tick_messages(broken, OutputConfig())


def test_wrench_and_stamp_round_trip():
    msg = array_to_wrench([1.0, -2.0, 3.5, 0.25, -0.5, 7.0], 12.345678901, 'left_load_cell')
    assert msg.header.frame_id == 'left_load_cell'
    assert wrench_values(msg) == (1.0, -2.0, 3.5, 0.25, -0.5, 7.0)
    assert stamp_to_seconds(msg.header.stamp) == pytest.approx(12.345678901, abs=1e-9)
    assert (seconds_to_stamp(1.9999999999).sec, seconds_to_stamp(1.9999999999).nanosec) == (2, 0)
