"""Behaviour the walker must show: straight pushes, turns, slides, lift-off, stiction, mirror symmetry."""
import math

import numpy as np
import pytest

from walker_dynamics.kernels import jit
from walker_dynamics.model import Contact, Mode, NonFiniteInputError, WalkerModel, WalkerState, walker

from model_fixtures import asymmetric_params, run, shipped_params, wrench

DT = 0.005


def constant(left, right):
    return lambda t: (left, right)


def test_equal_forward_pushes_go_straight_along_frame1_y():
    model = WalkerModel(shipped_params())
    push = wrench(fy=12.0, fz=-20.0)
    final = run(model, model.initial_state(), constant(push, push), 3.0, DT)[-1]
    assert final.q[1] > 1.0                                  # forward
    assert abs(final.q[0]) < 1e-12 and abs(final.q[2]) < 1e-12
    assert final.q[3] == pytest.approx(math.pi, abs=1e-12)
    assert final.mode == Mode(0) and not final.lifted


@pytest.mark.parametrize('start', [math.pi - 0.6, math.pi + 1.2, 0.5 * math.pi + 0.1])
def test_caster_swings_to_trailing_position(start):
    model = WalkerModel(shipped_params())
    push = wrench(fy=12.0, fz=-20.0)
    states = run(model, model.initial_state(theta_c=start), constant(push, push), 4.0, DT)
    caster = math.remainder(states[-1].q[3] - math.pi, 2 * math.pi)
    assert abs(caster) < 1e-3
    assert states[-1].qd[1] * math.cos(states[-1].q[2]) > 0.5     # still heading forward


def test_differential_push_turns_toward_the_weaker_hand():
    model = WalkerModel(shipped_params())
    final = run(model, model.initial_state(),
                constant(wrench(fy=5.0, fz=-20.0), wrench(fy=15.0, fz=-20.0)), 2.0, DT)[-1]
    assert final.qd[2] > 0.05 and final.q[2] > 0.02          # right hand harder → turns left (CCW)
    mirrored = run(model, model.initial_state(),
                   constant(wrench(fy=15.0, fz=-20.0), wrench(fy=5.0, fz=-20.0)), 2.0, DT)[-1]
    assert mirrored.q[2] == pytest.approx(-final.q[2], abs=1e-9)


def test_lateral_shove_below_the_limit_does_not_slide():
    model = WalkerModel(shipped_params())
    shove = wrench(fx=5.0, fz=-10.0)
    states = run(model, model.initial_state(), constant(shove, shove), 1.0, DT)
    assert all(s.mode == Mode(0) for s in states)
    assert max(model.constraint_residual(s) for s in states) < 1e-9   # no sideways slip anywhere


SLIPPERY = dict(mu_n=0.15)    # a polished floor: μ_n < L/(2h), so a shove can slide before it tips


def test_lateral_shove_beyond_the_limit_slides_and_friction_opposes_slip():
    model = WalkerModel(shipped_params(**SLIPPERY))
    state = model.initial_state()
    shove = wrench(fx=13.0, fz=-40.0)
    states = run(model, state, constant(shove, shove), 1.0, DT)[1:]
    rear = [s for s in states if Mode.REAR_SLIDING in s.mode]
    assert len(rear) > 0.9 * len(states) and not any(s.lifted for s in states)
    assert states[-1].q[0] > 0.05                           # pushed to the right, it moved right
    pairs = [(before, s) for before, s in zip(states, states[1:]) if Mode.REAR_SLIDING in before.mode]
    slip = np.array([model.constraint_jacobian(before.q)[0] @ before.qd for before, _ in pairs])
    lam1 = np.array([s.lam[0] for _, s in pairs])
    later = [s for _, s in pairs]
    assert np.all(slip > 0) and np.all(lam1 < 0)            # ground pushes left against a rightward slide
    n_rear = np.array([s.normal_forces[1] + s.normal_forces[2] for s in later])
    np.testing.assert_allclose(np.abs(lam1), model.params.mu_n * n_rear, rtol=1e-12)


def test_on_a_grippy_floor_a_handle_height_shove_lifts_a_wheel_before_it_slides():
    """Physics: sliding needs F > μ_n·N, tipping only F·h > N·L/2; with μ_n = 0.6 > L/(2h) it tips."""
    model = WalkerModel(shipped_params())
    shove = wrench(fx=20.0, fz=-10.0)
    state = run(model, model.initial_state(), constant(shove, shove), 0.2, DT)[-1]
    assert state.lifted and state.normal_forces[1] <= 0.0 and state.mode == Mode(0)


def test_caster_slides_when_its_swivel_needs_more_than_mu_n_n1():
    """Reversing fast flips the caster; its swivel torque comes from λ2, so it skids sideways."""
    model = WalkerModel(shipped_params(**SLIPPERY))
    pull = wrench(fy=-8.0, fz=-20.0)
    states = run(model, model.initial_state(speed=1.5, theta_c=math.pi - 0.05), constant(pull, pull), 1.8, 0.001)
    sliding = [(before, s) for before, s in zip(states, states[1:]) if Mode.CASTER_SLIDING in s.mode
               and Mode.CASTER_SLIDING in before.mode]
    assert len(sliding) > 20, 'the caster never slid'
    for before, s in sliding:     # a state's λ acted during the step that began at ``before``
        slip = model.constraint_jacobian(before.q)[1] @ before.qd
        assert slip * s.lam[1] < 0.0                        # friction opposes the caster's slip
        assert abs(s.lam[1]) == pytest.approx(model.params.mu_n * s.normal_forces[0], rel=1e-12)


def test_slide_ends_in_rolling_when_the_shove_stops():
    model = WalkerModel(shipped_params(**SLIPPERY))
    shove = wrench(fx=13.0, fz=-40.0)
    states = run(model, model.initial_state(),
                 lambda t: (shove, shove) if t < 0.3 else (wrench(), wrench()), 1.5, DT)
    assert Mode.REAR_SLIDING in states[int(0.2 / DT)].mode
    assert states[-1].mode == Mode(0)
    assert model.constraint_residual(states[-1]) < 1e-9


def test_force_ramp_through_the_limit_switches_once_without_chattering():
    model = WalkerModel(shipped_params(**SLIPPERY))

    def ramp(t):                                              # up through the limit and back down
        fx = 14.0 * min(t, 2.0 - t) if t < 2.0 else 0.0
        return wrench(fx=fx, fz=-40.0), wrench(fx=fx, fz=-40.0)
    states = run(model, model.initial_state(), ramp, 2.5, DT)
    modes = [int(s.mode) for s in states]
    switches = sum(a != b for a, b in zip(modes, modes[1:]))
    assert 2 <= switches <= 4                                # into sliding (per axle) and back, once
    assert modes[-1] == 0


def test_lean_on_one_handle_lifts_the_opposite_rear_wheel():
    model = WalkerModel(shipped_params())
    state = model.initial_state()
    lean = model.step(state, wrench(fx=-40.0, fz=-300.0), wrench(), DT)
    assert lean.lifted and lean.normal_forces[2] <= 0.0 < lean.normal_forces[1]
    lift = model.step(state, wrench(fz=60.0), wrench(fz=60.0), DT)
    assert lift.lifted
    calm = model.step(state, wrench(fz=-20.0), wrench(fz=-20.0), DT)
    assert not calm.lifted and min(calm.normal_forces) > 0


def test_a_lifted_wheel_takes_no_friction():
    model = WalkerModel(shipped_params())
    state = model.step(model.initial_state(), wrench(fx=-40.0, fz=-300.0), wrench(), DT)
    assert state.contact_forces[Contact.RIGHT_ROLL] == 0.0


def test_small_push_at_rest_does_not_creep_or_chatter():
    model = WalkerModel(shipped_params())
    state = model.initial_state()
    rolling_limit = model.params.mu * (model.params.m * model.params.g + 40.0)
    push = wrench(fy=0.4 * rolling_limit / 2, fz=-20.0, tz=0.05)
    states = run(model, state, constant(push, push), 5.0, DT)
    assert all(np.array_equal(s.q, state.q) and not s.qd.any() for s in states)
    assert all(s.sticking == states[1].sticking for s in states[1:])
    stronger = wrench(fy=0.6 * rolling_limit, fz=-20.0)
    assert run(model, state, constant(stronger, stronger), 1.0, DT)[-1].q[1] > 0.01


def test_walker_coasts_to_rest_and_stays():
    model = WalkerModel(shipped_params())
    states = run(model, model.initial_state(speed=0.6), constant(wrench(), wrench()), 4.0, DT)
    assert states[-1].qd.any() == False                       # noqa: E712 (exactly at rest)
    stops = [n for n, s in enumerate(states) if not s.qd.any()]
    assert stops and all(not s.qd.any() for s in states[stops[0]:])


def test_mirror_symmetry_x_to_minus_x():
    params = asymmetric_params()
    mirror = asymmetric_params(u1=-params.u1, x_c=-params.x_c, v2=-params.v2)
    flip = np.array([-1, 1, 1, 1, -1, -1])

    def pushes(t):
        return wrench(fx=3.0, fy=9.0 + 4 * math.sin(t), fz=-15.0, tz=0.2), wrench(fy=13.0, fz=-25.0, ty=0.3)

    def mirrored(t):
        left, right = pushes(t)
        return right * flip, left * flip
    a = run(WalkerModel(params), WalkerModel(params).initial_state(theta_c=math.pi - 0.3), pushes, 3.0, DT)
    b = run(WalkerModel(mirror), WalkerModel(mirror).initial_state(theta_c=-(math.pi - 0.3)), mirrored, 3.0, DT)
    assert abs(a[-1].q[2]) > 0.05
    for sa, sb in zip(a, b):
        np.testing.assert_allclose(sb.q[:3], sa.q[:3] * [-1, 1, -1], atol=1e-9)
        assert math.remainder(sb.q[3] + sa.q[3], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert sb.mode == sa.mode


def test_results_are_bit_identical_for_identical_inputs():
    model = WalkerModel(asymmetric_params())

    def noisy(t):
        rng = np.random.default_rng(int(t * 1000))
        return rng.normal(size=6) * 5 + [0, 10, -20, 0, 0, 0], rng.normal(size=6) * 5 + [0, 12, -20, 0, 0, 0]
    a = run(model, model.initial_state(), noisy, 1.0, 0.001)
    b = run(WalkerModel(asymmetric_params()), model.initial_state(), noisy, 1.0, 0.001)
    assert all(np.array_equal(x.q, y.q) and np.array_equal(x.qd, y.qd) and np.array_equal(x.lam, y.lam)
               for x, y in zip(a, b))


@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -float('inf')])
def test_non_finite_inputs_are_rejected(bad):
    model = WalkerModel(shipped_params())
    state = model.initial_state()
    with pytest.raises(NonFiniteInputError, match='wrench_left'):
        model.step(state, wrench(fy=bad), wrench(), DT)
    with pytest.raises(NonFiniteInputError, match='dt'):
        model.step(state, wrench(), wrench(), bad)
    with pytest.raises(NonFiniteInputError, match='wrench_right'):
        model.step(state, wrench(), [0.0] * 5, DT)


def test_constraint_forces_do_not_depend_on_heading():
    """No division by cos θ_w: λ is the same at θ_w = 0 and next to ±π/2."""
    model = WalkerModel(asymmetric_params())
    left, right = wrench(fx=4.0, fy=9.0, fz=-20.0), wrench(fy=14.0, fz=-10.0)
    reference = model.initial_state(speed=0.7, yaw_rate=0.3)
    _, lam0 = model.accelerations(reference.q, reference.qd, left, right)
    for heading in (math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-9, math.pi):
        turned = model.initial_state(theta_w=heading, speed=0.7, yaw_rate=0.3)
        qdd, lam = model.accelerations(turned.q, turned.qd, left, right)
        np.testing.assert_allclose(lam, lam0, rtol=1e-10, atol=1e-10)
        assert np.all(np.isfinite(qdd))


def test_a_state_owns_its_numbers_and_every_wrench_form_steps_alike():
    """A state is read-only and a copy: changing the array it was made from changes nothing. A wrench as
    a list, a strided view or contiguous float64 gives the same next state, bit for bit."""
    model = WalkerModel(shipped_params())
    start = model.initial_state(speed=0.5)
    packed = start.packed.copy()
    state = WalkerState(packed)
    packed[:] = np.nan
    assert np.array_equal(state.packed, start.packed) and not state.packed.flags.writeable
    with pytest.raises(ValueError):
        state.qd[0] = 1.0
    left, right = wrench(fy=9.0, fz=-20.0), wrench(fx=2.0, fy=11.0, fz=-15.0)
    strided = np.zeros((6, 2))
    strided[:, 0] = right
    contiguous = model.step(state, left, right, DT)
    frozen = left.copy()
    frozen.flags.writeable = False
    forms = ((list(left), list(right)), (left, strided[:, 0]), (frozen, right), (left.astype(np.float32), right))
    for pair in forms:
        assert np.array_equal(model.step(state, *pair, DT).packed, contiguous.packed)
    assert np.array_equal(state.packed, start.packed)
    if jit.COMPILED:    # each form converted in Python, none compiled as a variant of its own (seconds a form)
        assert len(walker._step_pair.signatures) == 1
