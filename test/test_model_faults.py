"""Faults found by fuzzing the model, each kept fixed by a test that says "never"
(hypothesis, derandomized so that CI is reproducible; bench/bench_fuzz_model.py runs the same properties longer).

7. violent handling (600–1500 N per handle in odd directions, large torques) at dt = 2.5 ms used to
   return finite but exploded states (caster rate −110 rad/s where 100 sub-steps give −3.5 rad/s);
8. finite wrenches ≥ 1e155 let an OverflowError escape ``step``;
9. a slip that reverses inside a step let friction do positive work (+14.6 mJ in one 5 ms step);
10. ``dt=True`` was taken as 1 s, and ``np.float32(0.005)`` refused with a misleading message.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from walker_dynamics.model import NonFiniteInputError, NonFiniteStateError, WalkerModel

from model_fixtures import shipped_params

DT = 0.0025
MAX_FORCE, MAX_TORQUE = 1500.0, 300.0     # what model_node admits (config/walker.yaml)
REFERENCE_SUBSTEPS = 100
EXAMPLES = 150

unit = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: math.hypot(*v) > 1e-3)


def wrench_of(direction, size, torque_direction, torque_size) -> np.ndarray:
    force = np.array(direction) / math.hypot(*direction) * size
    torque = np.array(torque_direction) / math.hypot(*torque_direction) * torque_size
    return np.concatenate([force, torque])


handle_wrench = st.builds(wrench_of, unit, st.floats(0.0, MAX_FORCE), unit, st.floats(0.0, MAX_TORQUE))
moving_state = st.fixed_dictionaries({
    'theta_c': st.floats(0.0, 2 * math.pi), 'speed': st.floats(-1.0, 1.5), 'yaw_rate': st.floats(-1.0, 1.0)})
PARAMS = shipped_params()
MODEL = WalkerModel(PARAMS)


def reference(model, state, left, right, dt):
    for _ in range(REFERENCE_SUBSTEPS):
        state = model.step(state, left, right, dt / REFERENCE_SUBSTEPS)
    return state


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(start=moving_state, push_steps=st.integers(0, 40), left=handle_wrench, right=handle_wrench)
def test_a_step_is_within_one_percent_of_its_sub_stepped_reference_at_every_admitted_force(
        start, push_steps, left, right):
    """Never more than 1 % off 100 sub-steps, at any wrench model_node admits."""
    state = MODEL.initial_state(**start)
    for _ in range(push_steps):                       # a walker already on its way
        state = MODEL.step(state, [0.0, 20.0, -20.0, 0, 0, 0], [0.0, 20.0, -20.0, 0, 0, 0], DT)
    one = MODEL.step(state, left, right, DT)
    fine = reference(MODEL, state, left, right, DT)
    scale = max(np.max(np.abs(fine.qd)), np.max(np.abs(fine.qd - state.qd)), 1e-3)
    assert np.max(np.abs(one.qd - fine.qd)) <= 0.01 * scale
    assert np.max(np.abs(one.q - fine.q)) <= 0.01 * max(scale * DT, 1e-6)


def test_the_violent_example_of_the_fuzzer_is_accurate_and_said_so():
    """An example: a split step (``substeps`` > 1) instead of an exploded caster."""
    state = MODEL.initial_state(theta_c=2.0, speed=1.2, yaw_rate=0.5)
    left = wrench_of((0.3, -0.8, 0.5), 1400.0, (1.0, 0.2, -0.4), 280.0)
    right = wrench_of((-0.7, 0.1, -0.6), 1200.0, (-0.2, 1.0, 0.9), 250.0)
    one, fine = MODEL.step(state, left, right, DT), reference(MODEL, state, left, right, DT)
    assert one.substeps > 1
    assert np.max(np.abs(one.qd - fine.qd)) <= 0.01 * np.max(np.abs(fine.qd))


@pytest.mark.parametrize('size', [1e155, 1e200, 1e300])
def test_absurd_finite_wrenches_raise_non_finite_state_not_overflow(size):
    """The documented error, with the state left as it was."""
    state = MODEL.initial_state(speed=1.0)
    before = state.packed.copy()
    with pytest.raises(NonFiniteStateError):
        MODEL.step(state, [size, size, -size, size, 0, 0], [0, size, 0, 0, 0, size], 0.005)
    np.testing.assert_array_equal(state.packed, before)


passive = st.fixed_dictionaries({
    'mu_n': st.floats(0.02, 0.4), 'theta_c': st.floats(0.0, 2 * math.pi), 'speed': st.floats(-1.5, 1.5),
    'yaw_rate': st.floats(-2.0, 2.0), 'fx': st.floats(-150.0, 150.0), 'fy': st.floats(-50.0, 50.0),
    'tz': st.floats(-10.0, 10.0), 'shove_steps': st.integers(1, 60)})


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=passive)
def test_friction_never_does_positive_work_on_a_passive_walker(case):
    """With μ = k = 0 and the hands off, no 5 ms step ever gains more than 1e-6 J (slides
    that end, reverse or start again included); the kinetic energy only goes down."""
    model = WalkerModel(dataclasses.replace(PARAMS, mu=0.0, k=0.0, mu_n=case['mu_n']))
    state = model.initial_state(theta_c=case['theta_c'], speed=case['speed'], yaw_rate=case['yaw_rate'])
    shove = [case['fx'], case['fy'], -10.0, 0.0, 0.0, case['tz']]
    for _ in range(case['shove_steps']):
        state = model.step(state, shove, shove, 0.005)
    zero = [0.0] * 6
    energy = model.kinetic_energy(state.q, state.qd)
    for _ in range(100):
        state = model.step(state, zero, zero, 0.005)
        after = model.kinetic_energy(state.q, state.qd)
        assert after - energy <= 1e-6
        energy = after


def test_the_slide_that_gained_energy_now_loses_it():
    """The mechanism: a sideways slide of the rear axle stops inside a step; the step splits
    there, the axle sticks, and the energy does not rise."""
    model = WalkerModel(dataclasses.replace(PARAMS, mu=0.0, k=0.0, mu_n=0.15))
    state = model.initial_state()
    shove = [90.0, 0.0, -10.0, 0.0, 0.0, 0.0]
    for _ in range(40):
        state = model.step(state, shove, shove, 0.005)
    assert state.sticking[0] is False                      # the rear axle slides sideways
    zero = [0.0] * 6
    energies, split = [model.kinetic_energy(state.q, state.qd)], False
    while not state.sticking[0]:
        state = model.step(state, zero, zero, 0.005)
        split = split or state.substeps > 1
        energies.append(model.kinetic_energy(state.q, state.qd))
    assert split and np.all(np.diff(energies) <= 1e-9)


def test_dt_must_be_a_real_number_not_a_bool():
    """True is refused by name; numpy floats are real numbers."""
    state = MODEL.initial_state()
    push = [0.0, 10.0, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(NonFiniteInputError, match='dt'):
        MODEL.step(state, push, push, True)
    for dt in (np.float32(0.005), np.float64(0.005), 0.005):
        assert MODEL.step(state, push, push, dt).qd[1] > 0.0
