"""The coded M, C, A and handle Q equal a sympy derivation from the Lagrangian at random states."""
import numpy as np
import pytest
import sympy as sp

from walker_dynamics.model import WalkerModel

from model_fixtures import asymmetric_params

t = sp.symbols('t')
NAMES = ('m1', 'u1', 'v1', 'I1', 'm2', 'u2', 'v2', 'I2', 'L', 'x_c', 'y_c', 'L_c', 'x_lc', 'y_lc')


def rot(angle):
    return sp.Matrix([[sp.cos(angle), -sp.sin(angle)], [sp.sin(angle), sp.cos(angle)]])


@pytest.fixture(scope='module')
def derivation():
    """M, C, A and Q (for handle forces) from positions, energies and virtual work."""
    P = dict(zip(NAMES, sp.symbols(' '.join(NAMES))))
    x, y, th_w, th_c = (sp.Function(n)(t) for n in ('x', 'y', 'th_w', 'th_c'))
    q = sp.Matrix([x, y, th_w, th_c])
    qd = q.diff(t)
    origin = sp.Matrix([x, y])
    com1 = origin + rot(th_w) * sp.Matrix([P['u1'], P['v1']])
    hinge = origin + rot(th_w) * sp.Matrix([P['x_c'], P['y_c']])
    body2 = th_w + sp.pi / 2 - th_c                         # caster frame: frame 1 turned by π/2 − θ_c
    com2 = hinge + rot(body2) * sp.Matrix([P['u2'], P['v2']])
    i1_com = P['I1'] - P['m1'] * (P['u1'] ** 2 + P['v1'] ** 2)
    i2_com = P['I2'] - P['m2'] * (P['u2'] ** 2 + P['v2'] ** 2)
    v1, v2 = com1.diff(t), com2.diff(t)
    T = (P['m1'] * v1.dot(v1) + i1_com * th_w.diff(t) ** 2
         + P['m2'] * v2.dot(v2) + i2_com * body2.diff(t) ** 2) / 2
    M = sp.hessian(T, qd)
    dT_dqd = sp.Matrix([T.diff(v) for v in qd])
    dT_dq = sp.Matrix([T.diff(v) for v in q])
    qdd = qd.diff(t)
    C = sp.expand(dT_dqd.diff(t) - dT_dq - M * qdd)
    # Lateral slip of the rear axle and of the caster wheel contact.
    axle_dir = rot(th_w) * sp.Matrix([1, 0])
    contact = hinge + rot(th_w) * sp.Matrix([P['L_c'] * sp.sin(th_c), P['L_c'] * sp.cos(th_c)])
    caster_lateral = rot(th_w) * sp.Matrix([-sp.cos(th_c), sp.sin(th_c)])
    slip = sp.Matrix([origin.diff(t).dot(axle_dir), contact.diff(t).dot(caster_lateral)])
    A = slip.jacobian(qd)
    # Virtual work of the handle forces (frame-1 axes) at (∓x_lc, y_lc) and the yaw moments.
    f = sp.symbols('fx1 fy1 tz1 fx2 fy2 tz2')
    left = origin + rot(th_w) * sp.Matrix([-P['x_lc'], P['y_lc']])
    right = origin + rot(th_w) * sp.Matrix([P['x_lc'], P['y_lc']])
    power = (left.diff(t).dot(rot(th_w) * sp.Matrix([f[0], f[1]])) + (f[2] + f[5]) * th_w.diff(t)
             + right.diff(t).dot(rot(th_w) * sp.Matrix([f[3], f[4]])))
    Q = sp.Matrix([sp.expand(power).diff(v) for v in qd])
    plain = sp.symbols('X Y TW TC')
    rates = sp.symbols('XD YD TWD TCD')
    swap = {**{qd[i]: rates[i] for i in range(4)}, **{q[i]: plain[i] for i in range(4)}}
    args = (list(P.values()), plain, rates, f)

    def numeric(expr):
        return sp.lambdify(args, expr.subs(swap), 'numpy')

    return {name: numeric(expr) for name, expr in (('M', M), ('C', C), ('A', A), ('Q', Q))}, list(P)


def random_states(count, seed):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi),
                      rng.uniform(-np.pi, np.pi)])
        yield q, rng.normal(size=4) * np.array([0.8, 0.8, 1.5, 4.0])


def test_mass_coupling_and_constraints_match_the_lagrangian(derivation):
    funcs, names = derivation
    params = asymmetric_params()
    model = WalkerModel(params)
    values = [getattr(params, n) for n in names]
    for q, qd in random_states(25, seed=1):
        args = (values, q, qd, [0.0] * 6)
        np.testing.assert_allclose(model.mass_matrix(q), np.array(funcs['M'](*args), float), atol=1e-12)
        np.testing.assert_allclose(model.coupling(q, qd), np.array(funcs['C'](*args), float).ravel(),
                                   atol=1e-11)
        np.testing.assert_allclose(model.constraint_jacobian(q), np.array(funcs['A'](*args), float),
                                   atol=1e-12)


def test_handle_generalized_forces_match_virtual_work(derivation):
    funcs, names = derivation
    params = asymmetric_params(mu=0.0, k=0.0)          # only the handles contribute to Q
    model = WalkerModel(params)
    values = [getattr(params, n) for n in names]
    rng = np.random.default_rng(2)
    for q, qd in random_states(10, seed=3):
        left, right = rng.normal(size=6) * 20, rng.normal(size=6) * 20
        handle = [left[0], left[1], left[5], right[0], right[1], right[5]]
        expected = np.array(funcs['Q'](values, q, qd, handle), float).ravel()
        np.testing.assert_allclose(model.generalized_forces(q, qd, left, right), expected, atol=1e-11)


def test_mass_matrix_is_symmetric_positive_definite_and_matches_document_eq16():
    params = asymmetric_params()
    model = WalkerModel(params)
    for q, _ in random_states(10, seed=4):
        M = model.mass_matrix(q)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0
        th_w, th_c = q[2], q[3]
        p = params
        s, c = np.sin(th_c - th_w), np.cos(th_c - th_w)
        m13 = (-p.m2 * (p.x_c * np.sin(th_w) + p.y_c * np.cos(th_w) + p.u2 * c + p.v2 * s)
               - p.m1 * (p.u1 * np.sin(th_w) + p.v1 * np.cos(th_w)))
        m33 = (p.I1 + p.I2 + p.m2 * (p.x_c ** 2 + p.y_c ** 2) + 2 * p.m2 * (
            (p.u2 * p.x_c + p.v2 * p.y_c) * np.sin(th_c) + (p.u2 * p.y_c - p.v2 * p.x_c) * np.cos(th_c)))
        assert M[0, 2] == pytest.approx(m13, abs=1e-12)
        assert M[2, 2] == pytest.approx(m33, abs=1e-12)
        assert M[3, 3] == pytest.approx(p.I2, abs=1e-15)
