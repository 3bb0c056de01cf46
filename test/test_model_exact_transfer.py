"""The load transfer solved exactly: N is affine in q̈ (the d'Alembert forces at the COM heights)
and q̈ affine in N (the friction limits); ``contact_solve.transfer_solve`` solves both together, with an
active set of the wheels on the ground, instead of iterating between them (which ran away where the
friction fed back on its own normal force faster than it was damped)."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from walker_dynamics.model import (Mode, NonFiniteStateError, WalkerModel, WalkerParams, WalkerState, contact_solve,
                                   contacts, linalg, terms)
from walker_dynamics.model.layout import DIRECTIONS, Q, QD, STATE_SIZE, STICKING

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'walker.yaml'
"""the shipped parameters (z1 = 0.45 m, z2 = 0.08 m)."""

RUNAWAY_PARAMS = dict(m1=9.995346, u1=0.010261, v1=0.293892, I1=1.037248, m2=0.504365, u2=0.003374,
                      v2=0.00328, I2=0.000433, L=0.354821, x_c=-0.01439, y_c=0.626737, L_c=0.035059,
                      x_lc=0.267178, y_lc=0.034379, h=0.626117, g=9.81, mu=0.037544, mu_n=0.720031,
                      k=0.008251, z1=0.510248, z2=0.086783)
RUNAWAY_STATE = dict(q=[-0.200372, -1.454203, 2.573828, 0.561272], qd=[-0.848611, -0.897162, -1.774352, 0.14632],
                     left=[-10.074486, -5.55161, -27.293916, -0.308375, 0.292082, -1.222326],
                     right=[-39.392295, 2.897584, -19.327569, 1.317272, -0.094782, 0.438542], mode=Mode.REAR_SLIDING)
"""The state where the fixed point returned N = (6.2e5, −5.5e7, 5.4e7) N."""


def com_accelerations(p, q, qd, qdd) -> np.ndarray:
    """Global horizontal accelerations of the two centres of mass, differentiated by hand (independent of the
    model's code): X + R(θ_w)·r with r = (u1, v1) and r = hinge + R(π/2 − θ_c)-rotated caster COM."""
    th, thc = q[2], q[3]
    w, wc, al, alc = qd[2], qd[3], qdd[2], qdd[3]

    def rot(v):                                   # R(θ_w)·v
        return np.array([math.cos(th) * v[0] - math.sin(th) * v[1], math.sin(th) * v[0] + math.cos(th) * v[1]])

    def perp(v):                                  # J·v, J = d/dθ of a rotation
        return np.array([-v[1], v[0]])
    base = np.array(qdd[:2])
    r1 = np.array([p.u1, p.v1])
    a1 = base + rot(perp(r1)) * al - rot(r1) * w * w
    r2 = np.array([p.x_c + p.u2 * math.sin(thc) - p.v2 * math.cos(thc),
                   p.y_c + p.u2 * math.cos(thc) + p.v2 * math.sin(thc)])
    d2 = np.array([p.u2 * math.cos(thc) + p.v2 * math.sin(thc), -p.u2 * math.sin(thc) + p.v2 * math.cos(thc)])
    dd2 = np.array([-r2[0] + p.x_c, -r2[1] + p.y_c])                    # second derivative in θ_c
    a2 = (base + rot(perp(r2)) * al - rot(r2) * w * w + 2.0 * rot(perp(d2)) * w * wc
          + rot(d2) * alc + rot(dd2) * wc * wc)
    return np.array([a1, a2])


def balance_residuals(p, q, qd, qdd, left, right, normal) -> np.ndarray:
    """Vertical force and both horizontal moments (about the rear-axle midpoint, frame-1 axes) of weight,
    handle wrenches, the d'Alembert forces −m·a_G at the COM heights and N1–N3 at the true contacts (N, N·m)."""
    c, s = math.cos(q[2]), math.sin(q[2])
    to1 = np.array([[c, s], [-s, c]])
    acc = [to1 @ a for a in com_accelerations(p, q, qd, qdd)]
    th_c = q[3]
    com1 = [p.u1, p.v1, p.z1]
    com2 = [p.x_c + p.u2 * math.sin(th_c) - p.v2 * math.cos(th_c),
            p.y_c + p.u2 * math.cos(th_c) + p.v2 * math.sin(th_c), p.z2]
    contact = [p.x_c + p.L_c * math.sin(th_c), p.y_c + p.L_c * math.cos(th_c), 0.0]
    points = [com1, com2, com1, com2, [-p.x_lc, p.y_lc, p.h], [p.x_lc, p.y_lc, p.h], contact, [-p.L / 2, 0, 0],
              [p.L / 2, 0, 0]]
    forces = [[0, 0, -p.m1 * p.g], [0, 0, -p.m2 * p.g], [*(-p.m1 * acc[0]), 0.0], [*(-p.m2 * acc[1]), 0.0],
              left[:3], right[:3], [0, 0, normal[0]], [0, 0, normal[1]], [0, 0, normal[2]]]
    moment = sum(np.cross(r, f) for r, f in zip(points, forces)) + np.asarray(left[3:]) + np.asarray(right[3:])
    return np.array([sum(f[2] for f in forces), moment[0], moment[1]])


PARAMS = st.fixed_dictionaries(dict(
    m1=st.floats(4.0, 16.0), u1=st.floats(-0.06, 0.06), v1=st.floats(0.0, 0.35), m2=st.floats(0.2, 1.0),
    u2=st.floats(-0.03, 0.03), v2=st.floats(-0.01, 0.01), L=st.floats(0.3, 0.7), x_c=st.floats(-0.05, 0.05),
    y_c=st.floats(0.3, 0.7), L_c=st.floats(0.015, 0.08), x_lc=st.floats(0.1, 0.3), y_lc=st.floats(-0.1, 0.25),
    h=st.floats(0.5, 1.0), mu=st.floats(0.0, 0.1), mu_n=st.floats(0.0, 1.2), k=st.floats(0.0, 0.02),
    z1=st.floats(0.0, 0.8), z2=st.floats(0.0, 0.8), extra1=st.floats(0.05, 1.5),
    extra2=st.floats(1e-4, 3e-3))).filter(lambda values: max(values['z1'], values['z2']) <= values['h'])
"""Walkers far beyond real ones: COM heights up to 0.8 m (never above the handles, z <= h), μ_n up to 1.2,
narrow tracks, short wheelbases."""
ANGLE = st.floats(-math.pi, math.pi)
STATE = st.tuples(st.floats(-2, 2), st.floats(-2, 2), ANGLE, ANGLE)
RATE = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-2.0, 2.0), st.floats(-6.0, 6.0))
WRENCH = st.tuples(*[st.floats(-40, 40)] * 3, *[st.floats(-3, 3)] * 3)
MODES = st.sampled_from([Mode(0), Mode.REAR_SLIDING, Mode.CASTER_SLIDING, Mode.REAR_SLIDING | Mode.CASTER_SLIDING])


def walker(values: dict) -> WalkerParams:
    """Valid parameters from a PARAMS draw (the yaw inertias above the COMs' own share)."""
    values = dict(values)
    extra1, extra2 = values.pop('extra1'), values.pop('extra2')
    return WalkerParams(g=9.81, I1=values['m1'] * (values['u1'] ** 2 + values['v1'] ** 2) + extra1,
                        I2=values['m2'] * (values['u2'] ** 2 + values['v2'] ** 2) + extra2, **values)


def normal_bound(p, q, qd, qdd, left, right) -> float:
    """N: what the weight, the handles and the d'Alembert forces of the motion (q̇, q̈) can put on one wheel,
    through the largest lever ratio of the geometry: every moment about the axle or the track, over the
    shortest arm a normal force has (the caster contact's y_p >= y_c − L_c, or L/2)."""
    arm = min(p.y_c - p.L_c, p.L / 2)
    reach = max(p.h, p.z1, p.z2, p.y_c + p.L_c + abs(p.x_c), abs(p.y_lc) + p.x_lc, p.L / 2,
                abs(p.u1) + abs(p.v1))
    accelerations = np.linalg.norm(com_accelerations(p, q, qd, qdd), axis=1)
    weight = abs(p.m * p.g - left[2] - right[2])
    moments = (p.m * p.g * reach + (np.abs(left[:3]).sum() + np.abs(right[:3]).sum()) * reach
               + np.abs(left[3:]).sum() + np.abs(right[3:]).sum() + p.m1 * p.z1 * accelerations[0]
               + p.m2 * p.z2 * accelerations[1])
    return (weight + moments / arm) * (1.0 + 2.0 * reach / arm)


def acceleration_bound(p, model, q, qd, left, right, normal) -> float:
    """m/s² (or rad/s²): |q̈| in the kinetic metric at most what the handles, the friction limits of ``normal``
    and the velocity-product terms can do: ||q̈||_M <= ||Q + Σ f_i a_i − C||_M⁻¹ + ||q̈ of the constraints||,
    bounded here by the smallest eigenvalue of M."""
    c = terms.Constants.of(p)
    t = terms.equations(c, tuple(q), tuple(qd))
    handle = terms.loads(c, tuple(q), tuple(left), tuple(right)).handle
    limit = contacts.limits(p.mu, p.mu_n, tuple(normal))
    force = np.linalg.norm(handle) + abs(p.k * qd[3]) + np.linalg.norm(t.coupling) + sum(
        limit[i] * np.linalg.norm(t.rows[i]) for i in range(5))
    lowest = np.linalg.eigvalsh(np.array(t.mass))[0]
    curvature = max(abs(v) for v in t.rows_dot_qd) / min(np.linalg.norm(r) for r in t.rows)
    return force / lowest + 10.0 * curvature * math.sqrt(np.linalg.cond(np.array(t.mass)))


def check(p, q, qd, left, right, mode) -> tuple:
    """(q̈, forces, N, planar) at one state, with every property the exact solve must have asserted."""
    model = WalkerModel(p)
    qdd, forces, normal, planar = model.contact_solution(q, qd, left, right, mode)
    assert np.all(np.isfinite(qdd)) and np.all(np.isfinite(forces)) and np.all(np.isfinite(normal))
    assert np.max(np.abs(normal)) <= normal_bound(p, q, qd, qdd, left, right)
    t = terms.equations(terms.Constants.of(p), tuple(q), tuple(qd))
    sticking = (Mode.REAR_SLIDING not in mode, Mode.CASTER_SLIDING not in mode, False, False, False)
    if not planar:
        assert np.min(normal) <= 0.0 and 0.0 in normal           # said so: a wheel reports lifted (N = 0)
        return qdd, forces, normal, planar
    # the friction of every slipping contact is its limit at the normal forces reported, against the slip
    limit = contacts.limits(p.mu, p.mu_n, tuple(normal))
    for i in range(5):
        if not sticking[i]:
            assert forces[i] == pytest.approx(-limit[i] * linalg.sign(np.dot(t.rows[i], qd)), abs=1e-9)
    # the equations of motion with those forces, and the sticking constraints
    load = terms.loads(terms.Constants.of(p), tuple(q), tuple(left), tuple(right))
    applied = np.array(load.handle) - [0, 0, 0, p.k * qd[3]] + np.array(t.rows).T @ forces
    scale = 1.0 + np.abs(applied).max()
    assert np.abs(np.array(t.mass) @ qdd + t.coupling - applied).max() <= 1e-9 * scale
    compliance = 1.0 / np.linalg.eigvalsh(np.array(t.mass))[0]        # the 1e-10 regularization's share
    for i in range(5):
        if sticking[i]:
            assert abs(np.dot(t.rows[i], qdd) + t.rows_dot_qd[i]) <= 1e-9 * (
                1.0 + np.abs(qdd).max() + compliance * np.abs(forces).max())
    assert np.max(np.abs(qdd)) <= acceleration_bound(p, model, q, qd, left, right, normal)
    if np.min(normal) > 0.0:
        # no wheel lifts: weight, handles, d'Alembert forces and N balance (vertical force, both moments)
        assert np.abs(balance_residuals(p, q, qd, qdd, left, right, normal)).max() <= 1e-6
    return qdd, forces, normal, planar


@settings(max_examples=600, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(PARAMS, STATE, RATE, WRENCH, WRENCH, MODES)
def test_the_exact_solve_balances_bounded_and_says_when_the_walker_tips(values, q, qd, left, right, mode):
    """Random walkers, states, wrenches and all four modes: everything finite and within the physical bound;
    where no wheel lifts, the three balances with the inertia terms hold to 1e-6 N; the friction of the
    slipping contacts is μ·N of the N reported and q̈ solves the equations of motion with it; where no
    planar state exists (tipping), a wheel reports N = 0 (the lift bit)."""
    check(walker(values), list(q), list(qd), list(left), list(right), mode)


def test_the_runaway_state_is_bounded_and_flagged_tipping():
    """The runaway state (rear axle sliding): the fixed point returned N = (6.2e5, −5.5e7, 5.4e7) N. No
    wheel set is consistent there (with both rear wheels loaded N2 < 0; with the right one alone its own
    friction feeds back with a gain above 1): the walker tips, the left rear wheel reports lifted."""
    p = WalkerParams(**RUNAWAY_PARAMS)
    qdd, forces, normal, planar = check(p, RUNAWAY_STATE['q'], RUNAWAY_STATE['qd'], RUNAWAY_STATE['left'],
                                        RUNAWAY_STATE['right'], RUNAWAY_STATE['mode'])
    assert not planar and normal[1] == 0.0
    assert np.max(np.abs(normal)) < 300.0 and np.max(np.abs(qdd)) < 2000.0


def test_a_step_from_the_runaway_state_stays_bounded_and_reports_the_lift():
    """``step`` from the runaway state (fails on the fixed point: its normal forces ran away)."""
    p = WalkerParams(**RUNAWAY_PARAMS)
    model = WalkerModel(p)
    packed = np.zeros(STATE_SIZE)
    packed[Q:Q + 4], packed[QD:QD + 4] = RUNAWAY_STATE['q'], RUNAWAY_STATE['qd']
    packed[STICKING + contacts.CASTER_LATERAL] = 1.0          # the caster rolls, the rear axle slides
    t = terms.equations(terms.Constants.of(p), tuple(RUNAWAY_STATE['q']), tuple(RUNAWAY_STATE['qd']))
    packed[DIRECTIONS:DIRECTIONS + 5] = [-linalg.sign(np.dot(row, RUNAWAY_STATE['qd'])) for row in t.rows]
    after = model.step(WalkerState(packed), RUNAWAY_STATE['left'], RUNAWAY_STATE['right'], 0.0025)
    assert after.lifted and np.max(np.abs(after.normal_forces)) < 300.0
    # (θ̇_c is the caster's rolling constraint's, 17 rad/s: the step starts by projecting q̇ onto it)
    assert np.all(np.isfinite(after.packed)) and np.max(np.abs(after.qd[:3])) < 10.0


def inputs(p, q, qd, left, right, mode) -> tuple:
    """(c, eq, mass factor, columns, load, q̇, sticking, directions): ``transfer_solve``'s arguments at one state."""
    c = terms.Constants.of(p)
    q, qd = tuple(q), tuple(qd)
    t, load = terms.equations(c, q, qd), terms.loads(c, q, tuple(left), tuple(right))
    sticking = (Mode.REAR_SLIDING not in mode, Mode.CASTER_SLIDING not in mode, False, False, False)
    directions = tuple(-linalg.sign(np.dot(row, qd)) for row in t.rows)
    mass_factor = linalg.factor4(t.mass)
    return c, t, mass_factor, linalg.columns5(mass_factor, t.rows, sticking), load, qd, sticking, directions


def all_wheels_first(c, eq, mass_factor, columns, load, qd, sticking, directions) -> tuple:
    """The active set started from all three wheels on the ground (as the solve did before it started from
    the wheels that carry load at q̈ = 0): (q̈, forces, N) of the wheel set it settles on, or None where none
    is consistent (the walker tips)."""
    kx, ky, k0x, k0y = terms.inertia_moments(c, eq.kinematics)
    ux, uy = terms.transfer_columns(c, eq.kinematics)
    base = tuple(load.normal[j] + ux[j] * k0x + uy[j] * k0y for j in range(3))
    targets = tuple(-v for v in eq.rows_dot_qd)
    on = (True, True, True)
    for _ in range(4):
        qdd, forces, normal, det = contact_solve.coupled(
            c.mu, c.mu_n, c.regularization, eq.rows, eq.coupling, targets, contact_solve.damped(c, load.handle, qd),
            mass_factor, columns, sticking, directions, kx, ky, base, ux, uy, on)
        kept = tuple(on[j] and normal[j] > 0.0 for j in range(3))
        if det <= contact_solve.DET_MIN:
            return None
        if kept == on:
            return (qdd, forces, normal) if all(on[j] or normal[j] <= 0.0 for j in range(3)) else None
        on = kept
    return None


@settings(max_examples=1500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(PARAMS, STATE, RATE, WRENCH, WRENCH, MODES)
def test_the_wheels_on_the_ground_are_those_of_the_solve_from_all_wheels_on(values, q, qd, left, right, mode):
    """The solve starts from the wheels that carry load at q̈ = 0. Over random walkers, states and wrenches it
    never settles on other numbers than the active set started from all three wheels where that finds a
    consistent wheel set (bit for bit). Where that finds none (it dropped a wheel that then presses again),
    the solve tips too or has found a consistent set that the drops skipped (0.3 % of 20 000 such draws),
    whose state balances (``check``)."""
    p = walker(values)
    args = inputs(p, q, qd, left, right, mode)
    qdd, forces, normal, planar = contact_solve.transfer_solve(*args)
    reference = all_wheels_first(*args)
    if reference is not None:
        assert planar and (qdd, forces, normal) == reference
    elif planar:
        check(p, list(q), list(qd), list(left), list(right), mode)


def test_a_walker_on_two_wheels_is_solved_in_one_solve(monkeypatch):
    """A lean on the left handle that lifts the right rear wheel (N3 < 0 at q̈ = 0): one solve of the
    coupled system, with that wheel off, gives the consistent state. Failed before with two a call
    (all wheels on, then the right one dropped): a lifted walker's step cost twice a rolling one's."""
    p = WalkerParams.from_yaml(CONFIG)
    args = inputs(p, [0.0, 0.0, 0.0, math.pi], [0.0, 0.3, 0.0, 0.0], [-25.0, 0.0, -350.0, 0.0, 0.0, 0.0],
                  [0.0] * 6, Mode(0))
    solves = []
    compiled = contact_solve.coupled
    monkeypatch.setattr(contact_solve, 'coupled', lambda *a: solves.append(a[-1]) or compiled(*a))
    python = getattr(contact_solve.transfer_solve, 'py_func', contact_solve.transfer_solve)
    qdd, forces, normal, planar = python(*args)
    assert planar and normal[2] < 0.0 < min(normal[:2])
    assert solves == [(True, True, False)]
    assert (qdd, forces, normal) == all_wheels_first(*args)


def fixed_point(p, q, qd, left, right, mode, tolerance=1e-10, rounds=500):
    """The iteration the exact solve replaced (normal forces ↔ accelerations), or None where it does not
    converge: (q̈, forces, N)."""
    c, t, _, _, load, qd, sticking, directions = inputs(p, q, qd, left, right, mode)
    kinematics = terms.com_kinematics(c, tuple(q), qd)
    normal = load.normal
    for _ in range(rounds):
        limit = contacts.limits(c.mu, c.mu_n, normal)
        slipping = contact_solve.slip_forces_of(limit, directions)
        qdd, forces = contact_solve.solve(c, t, load.handle, qd, sticking, slipping)
        moved = terms.transferred(c, kinematics, qdd, load.normal)
        if max(abs(a - b) for a, b in zip(moved, normal)) <= tolerance:
            return np.array(qdd), np.array(forces), np.array(moved)
        normal = moved
    return None


@pytest.mark.parametrize('seed', range(3))
def test_the_exact_solve_is_the_fixed_point_wherever_that_converges(seed):
    """Random walkers and states in all modes: where the old iteration converges (to 1e-10 N) to a state with
    all wheels down, the exact solve gives its q̈, forces and N (to 1e-6)."""
    rng = np.random.default_rng(seed)
    compared = 0
    for _ in range(100):
        values = dict(m1=rng.uniform(4, 16), u1=rng.uniform(-.06, .06), v1=rng.uniform(0, .35),
                      m2=rng.uniform(.2, 1), u2=rng.uniform(-.03, .03), v2=rng.uniform(-.01, .01),
                      L=rng.uniform(.3, .7), x_c=rng.uniform(-.05, .05), y_c=rng.uniform(.3, .7),
                      L_c=rng.uniform(.015, .08), x_lc=rng.uniform(.1, .3), y_lc=rng.uniform(-.1, .25),
                      h=rng.uniform(.5, 1), mu=rng.uniform(0, .1), mu_n=rng.uniform(0, 1.2), k=rng.uniform(0, .02),
                      z1=rng.uniform(0, .8), z2=rng.uniform(0, .2), extra1=rng.uniform(.05, 1.5),
                      extra2=rng.uniform(1e-4, 3e-3))
        values['z1'] *= min(0.8, values['h']) / 0.8                  # uniform in [0, min(0.8, h)]: z <= h
        p = walker(values)
        q = [*rng.uniform(-2, 2, 2), *rng.uniform(-math.pi, math.pi, 2)]
        qd = list(rng.uniform(-1, 1, 4) * [1.0, 1.0, 1.0, 3.0])
        left, right = (list(rng.uniform(-1, 1, 6) * [30, 30, 30, 2, 2, 2]) for _ in range(2))
        mode = Mode(int(rng.integers(4)))
        old = fixed_point(p, q, qd, left, right, mode)
        if old is None or np.min(old[2]) <= 0.0:
            continue
        qdd, forces, normal, planar = WalkerModel(p).contact_solution(q, qd, left, right, mode)
        assert planar
        for new, before in zip((qdd, forces, normal), old):
            np.testing.assert_allclose(new, before, rtol=1e-9, atol=1e-6)
        compared += 1
    assert compared >= 30


@pytest.mark.parametrize('k', [1e5, 1e9])
def test_a_stiff_swivel_damping_diverges_cleanly_instead_of_running_away(k):
    """The shipped walker (z1 = 0.45, z2 = 0.08 m) with a swivel damping k (N·m·s/rad) far too stiff for
    RK3 even at dt/4096, pushed for 25 ms: each step raises NonFiniteStateError (the caller keeps its
    state) or gives a bounded state that the push could reach. Failed before: the sub-steps of dt/4096 were
    accepted whatever their error; the contacts sticking again reset the runaway velocities while the
    positions kept it: q ≈ 1e131–1e144 m, finite, with no error."""
    model = WalkerModel(dataclasses.replace(WalkerParams.from_yaml(CONFIG), k=k))
    state = model.initial_state()
    push = [0.0, 4.0, -20.0, 0.0, 0.0, 0.0]
    dt, steps = 0.0025, 10
    force = 2.0 * push[1]                                         # N forward, both handles
    work = (force * dt * steps) ** 2 / (2.0 * model.params.m)     # J: F·s of the free mass, no friction
    for _ in range(steps):
        try:
            after = model.step(state, push, push, dt)
        except NonFiniteStateError:
            continue                                              # the state before is the caller's
        state = after
        assert np.all(np.isfinite(state.packed))
        assert np.max(np.abs(state.q[:2])) < 1.0 and np.max(np.abs(state.qd)) < 10.0
        assert model.kinetic_energy(state.q, state.qd) <= work * (1.0 + 1e-6) + 1e-9
