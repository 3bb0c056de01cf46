"""Normal forces that feel the walker's own acceleration: the d'Alembert forces −m_i·a_Gi of both
bodies at their heights z1, z2 enter the vertical and tipping balances; with z1 = z2 = 0 the model is the
paper's quasi-static one, bit for bit (the golden test of test_offline.py runs it so)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from walker_dynamics.model import WalkerModel

from model_fixtures import asymmetric_params, shipped_params, wrench

DT = 0.0025
ZERO = np.zeros(6)


def com_positions(p, q) -> np.ndarray:
    """Global 3-D positions of the two centres of mass (independent of the model's code)."""
    x, y, th_w, th_c = q
    rot = np.array([[math.cos(th_w), -math.sin(th_w)], [math.sin(th_w), math.cos(th_w)]])
    body1 = np.array([x, y]) + rot @ [p.u1, p.v1]
    caster = [p.x_c + p.u2 * math.sin(th_c) - p.v2 * math.cos(th_c),
              p.y_c + p.u2 * math.cos(th_c) + p.v2 * math.sin(th_c)]
    body2 = np.array([x, y]) + rot @ caster
    return np.array([[*body1, p.z1], [*body2, p.z2]])


def com_accelerations(p, q, qd, qdd, h=1e-4) -> np.ndarray:
    """Second differences of the positions along q(t) = q + q̇·t + q̈·t²/2: a check on the Jacobians."""
    at = [com_positions(p, np.asarray(q) + np.asarray(qd) * t + 0.5 * np.asarray(qdd) * t * t) for t in (-h, 0.0, h)]
    return (at[0] - 2.0 * at[1] + at[2]) / (h * h)


def to_frame1(q, vectors) -> np.ndarray:
    """Global 3-D vectors in frame-1 axes (x along the axle, y forward)."""
    c, s = math.cos(q[2]), math.sin(q[2])
    return np.array([[c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]] for v in vectors])


@pytest.mark.parametrize('seed', range(20))
def test_forces_and_tipping_moments_vanish_with_the_inertia_forces_at_random_states(seed):
    """Weight, handle wrenches, the inertia forces −m·a_G at the COM heights and N1–N3 at the true
    contact points: their vertical force and both horizontal moments (3-D cross products in frame 1)
    sum to zero at random states and accelerations."""
    rng = np.random.default_rng(seed)
    p = asymmetric_params(z1=rng.uniform(0.2, 0.7), z2=rng.uniform(0.02, 0.15))
    model = WalkerModel(p)
    q = [rng.normal(), rng.normal(), rng.uniform(-math.pi, math.pi), rng.uniform(0, 2 * math.pi)]
    qd, qdd = rng.normal(size=4) * [0.8, 0.8, 1.0, 3.0], rng.normal(size=4) * [2.0, 2.0, 3.0, 20.0]
    left, right = rng.normal(size=6) * [20, 20, 30, 2, 2, 2], rng.normal(size=6) * [20, 20, 30, 2, 2, 2]
    n1, n2, n3 = model.normal_forces(q, left, right, qd, qdd)
    com = to_frame1(q, com_positions(p, q) - [q[0], q[1], 0.0])          # relative to the axle midpoint
    inertia = -np.array([[p.m1], [p.m2]]) * to_frame1(q, com_accelerations(p, q, qd, qdd))
    th_c = q[3]
    contact = [p.x_c + p.L_c * math.sin(th_c), p.y_c + p.L_c * math.cos(th_c), 0.0]
    points = [*com, *com, [-p.x_lc, p.y_lc, p.h], [p.x_lc, p.y_lc, p.h], contact, [-p.L / 2, 0, 0], [p.L / 2, 0, 0]]
    forces = [[0, 0, -p.m1 * p.g], [0, 0, -p.m2 * p.g], *inertia, left[:3], right[:3],
              [0, 0, n1], [0, 0, n2], [0, 0, n3]]
    moment = sum(np.cross(r, f) for r, f in zip(points, forces)) + left[3:] + right[3:]
    assert abs(sum(f[2] for f in forces)) < 1e-9
    # the second differences carry ~ε·|r|/h² ≈ 1e-7 m/s² of rounding: 1e-6 N·m bounds m·z times that
    assert abs(moment[0]) < 1e-6 and abs(moment[1]) < 1e-6
    quasi = model.normal_forces(q, left, right)
    assert np.max(np.abs(np.array([n1, n2, n3]) - quasi)) > 1.0       # the inertia forces do matter here


def test_the_balance_holds_at_a_steps_own_accelerations():
    """Normal forces and accelerations depend on each other through the friction limits (here a sideways
    slide on a slippery floor): a step's normal forces are those of its own start accelerations, to
    1e-6 N (the fixed point of contact_solve.solve_loaded). ``accelerations`` gives the same start
    accelerations while the contacts do not switch."""
    model = WalkerModel(shipped_params(mu_n=0.15))
    state = model.initial_state(speed=1.0, yaw_rate=0.5)
    shove = wrench(fx=70.0, fy=10.0, fz=-30.0)
    checked = 0
    for _ in range(60):
        before = state
        state = model.step(before, shove, shove, DT)
        if state.mode != before.mode or any(before.sticking[2:]):
            continue
        qdd, _ = model.accelerations(before.q, before.qd, shove, shove, before.mode)
        np.testing.assert_allclose(state.normal_forces, model.normal_forces(before.q, shove, shove, before.qd, qdd),
                                   rtol=0.0, atol=1e-6)
        checked += 1
    assert checked >= 40 and state.mode != 0                           # it slid


def push_normals(model, push, steps=40):
    state = model.initial_state()
    for _ in range(steps):
        state = model.step(state, push, push, DT)
    return state


def test_pushing_moves_load_from_the_caster_to_the_rear_wheels_and_braking_back():
    p = shipped_params()
    dynamic, static = WalkerModel(p), WalkerModel(dataclasses.replace(p, z1=0.0, z2=0.0))
    push = wrench(fy=25.0, fz=-20.0)
    accelerating = push_normals(dynamic, push)
    reference = push_normals(static, push)
    assert accelerating.normal_forces.sum() == pytest.approx(reference.normal_forces.sum(), abs=1e-9)
    assert accelerating.normal_forces[0] < reference.normal_forces[0] - 5.0            # off the caster
    assert accelerating.normal_forces[1] + accelerating.normal_forces[2] > \
        reference.normal_forces[1] + reference.normal_forces[2] + 5.0                  # onto the rear wheels
    brake = wrench(fy=-25.0, fz=-20.0)
    moving = dynamic.initial_state(speed=1.2)
    braking = dynamic.step(moving, brake, brake, DT)
    coasting = WalkerModel(dataclasses.replace(p, z1=0.0, z2=0.0)).step(moving, brake, brake, DT)
    assert braking.qd[1] < moving.qd[1]
    assert braking.normal_forces[0] > coasting.normal_forces[0] + 5.0                  # onto the caster


def test_a_steady_turn_moves_load_to_the_outer_wheel_by_2_m_ac_z_over_l():
    """Body 1 alone (z2 = 0): in a steady left turn at v = 1 m/s on R = 1 m, N_outer − N_inner grows by
    2·m1·a_c·z1/L with a_c = v²/R (within 2 %); the caster trails straight back (x_p = 0), so the load
    the turn takes off or puts on the caster does not tilt the rear pair."""
    p = shipped_params(z1=0.45, z2=0.0)
    model = WalkerModel(p)
    speed, radius = 1.0, 1.0
    omega = speed / radius
    q = [0.0, 0.0, 0.0, math.pi]
    qd = [0.0, speed, omega, omega]
    qdd = [-speed * omega, 0.0, 0.0, 0.0]                 # the axle midpoint accelerates towards the centre
    quasi = model.normal_forces(q, ZERO, ZERO)
    dynamic = model.normal_forces(q, ZERO, ZERO, qd, qdd)
    grown = (dynamic[2] - dynamic[1]) - (quasi[2] - quasi[1])       # right (outer) minus left (inner)
    expected = 2.0 * p.m1 * (speed * speed / radius) * p.z1 / p.L
    assert grown == pytest.approx(expected, rel=0.02)
    assert expected == pytest.approx(15.6, abs=0.1)                 # 9 kg, 1 m/s², 0.45 m, 0.52 m
    assert dynamic.sum() == pytest.approx(quasi.sum(), abs=1e-9)


def test_a_fast_turn_lifts_the_inner_rear_wheel_which_the_quasi_static_model_does_not_see():
    p = shipped_params()
    fast = dict(speed=2.0, yaw_rate=3.0)                               # 6 m/s² towards the centre
    dynamic = WalkerModel(p)
    static = WalkerModel(dataclasses.replace(p, z1=0.0, z2=0.0))
    lifted = dynamic.step(dynamic.initial_state(**fast), ZERO, ZERO, DT)
    flat = static.step(static.initial_state(**fast), ZERO, ZERO, DT)
    assert lifted.lifted and lifted.normal_forces[1] <= 0.0            # the inner (left) rear wheel
    assert not flat.lifted and flat.normal_forces[1] > 10.0


def test_without_heights_the_normal_forces_are_the_quasi_static_ones_bit_for_bit():
    p = shipped_params(z1=0.0, z2=0.0)
    model = WalkerModel(p)
    state = model.initial_state(speed=1.0, yaw_rate=0.8)
    push = wrench(fx=3.0, fy=12.0, fz=-25.0, tz=0.5)
    for _ in range(100):
        before = state
        state = model.step(before, push, push, DT)
        assert np.array_equal(state.normal_forces, model.normal_forces(before.q, push, push))
