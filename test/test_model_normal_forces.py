"""Normal forces balance every vertical force and tipping moment (eq. 32 corrected:
docs/model.md)."""
import math

import numpy as np
import pytest

from walker_dynamics.model import WalkerModel

from model_fixtures import asymmetric_params, shipped_params


def balance(params, q, left, right, normal):
    """Net vertical force (N) and moments about frame-1 x and y at the ground (N·m), in 3-D."""
    th_c = q[3]
    p = params
    points = [np.array([p.x_c + p.L_c * math.sin(th_c), p.y_c + p.L_c * math.cos(th_c), 0.0]),
              np.array([-p.L / 2, 0.0, 0.0]), np.array([p.L / 2, 0.0, 0.0])]
    forces = [np.array([0.0, 0.0, n]) for n in normal]
    caster_com = np.array([p.x_c + p.u2 * math.sin(th_c) - p.v2 * math.cos(th_c),
                           p.y_c + p.u2 * math.cos(th_c) + p.v2 * math.sin(th_c), 0.0])
    points += [np.array([p.u1, p.v1, 0.0]), caster_com]
    forces += [np.array([0.0, 0.0, -p.m1 * p.g]), np.array([0.0, 0.0, -p.m2 * p.g])]
    total_moment = sum(np.cross(r, f) for r, f in zip(points, forces))
    total_force = sum(forces)
    for x, wrench in ((-p.x_lc, left), (p.x_lc, right)):
        r = np.array([x, p.y_lc, p.h])
        total_force = total_force + wrench[:3]
        total_moment = total_moment + np.cross(r, wrench[:3]) + wrench[3:]
    return total_force[2], total_moment[0], total_moment[1]


@pytest.mark.parametrize('seed', range(8))
def test_normal_forces_satisfy_static_balance_for_any_caster_angle(seed):
    rng = np.random.default_rng(seed)
    params = asymmetric_params()
    model = WalkerModel(params)
    q = np.array([0.3, -0.2, rng.uniform(-3, 3), rng.uniform(-3, 3)])
    left, right = rng.normal(size=6) * [10, 10, 40, 2, 2, 1], rng.normal(size=6) * [10, 10, 40, 2, 2, 1]
    normal = model.normal_forces(q, left, right)
    fz, mx, my = balance(params, q, left, right, normal)
    assert abs(fz) < 1e-9 and abs(mx) < 1e-9 and abs(my) < 1e-9


def test_printed_eq32_breaks_the_vertical_balance_that_the_corrected_form_keeps():
    """The paper's printed N2 lacks −N3; as printed, N1 + N2 + N3 exceeds the load by N3."""
    params = shipped_params()
    model = WalkerModel(params)
    q = np.array([0.0, 0.0, 0.0, math.pi])
    push = np.array([0.0, 10.0, -30.0, 0.0, 0.0, 0.0])
    n1, n2, n3 = model.normal_forces(q, push, push)
    load = params.m * params.g - 2 * push[2]
    assert n1 + n2 + n3 == pytest.approx(load, abs=1e-9)
    printed_n2 = load - n1                                   # eq. 32 as printed: mg − (Fz1+Fz2) − N1
    assert n1 + printed_n2 + n3 - load == pytest.approx(n3) and n3 > 20.0


def test_symmetric_walker_at_rest_shares_the_rear_load_equally():
    params = shipped_params()
    n1, n2, n3 = WalkerModel(params).normal_forces([0, 0, 0, math.pi], [0] * 6, [0] * 6)
    assert n2 == pytest.approx(n3, abs=1e-12)
    com_y = (params.m1 * params.v1 + params.m2 * (params.y_c - params.u2)) / params.m
    assert n1 == pytest.approx(params.m * params.g * com_y / (params.y_c - params.L_c), rel=1e-12)
