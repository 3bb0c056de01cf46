"""The fixed-step integrator against scipy's DOP853 at tight tolerances on a smooth scenario."""
import math

import numpy as np
from scipy.integrate import solve_ivp

from walker_dynamics.model import Mode, WalkerModel

from model_fixtures import asymmetric_params, wrench

DT = 0.005
DURATION = 10.0


def smooth_pushes(t):
    """A walk with a slow weave: both handles push, the difference between them swings."""
    swing = 3.0 * math.sin(0.6 * t)
    return (wrench(fy=9.0 - swing, fz=-20.0, fx=0.5), wrench(fy=9.0 + swing, fz=-20.0, tz=0.1))


def test_fixed_step_matches_dop853_within_a_millimetre_after_10_s():
    model = WalkerModel(asymmetric_params())
    state = model.initial_state(speed=0.6)
    steps = int(DURATION / DT)
    reference = np.concatenate([state.q, state.qd])
    for n in range(steps):
        left, right = smooth_pushes(n * DT)          # zero-order hold over each step, for both

        def rhs(_, x, left=left, right=right):
            qdd, _ = model.accelerations(x[:4], x[4:], left, right, Mode(0))
            return np.concatenate([x[4:], qdd])
        reference = solve_ivp(rhs, (0.0, DT), reference, method='DOP853', rtol=1e-12, atol=1e-13).y[:, -1]
        state = model.step(state, left, right, DT)
        assert state.mode == Mode(0) and not any(state.sticking[2:])   # stays smooth: no stick events
    assert reference[1] > 4.0 and abs(reference[2]) > 0.05             # it walked and weaved
    position_error = math.hypot(state.q[0] - reference[0], state.q[1] - reference[1])
    assert position_error <= 1e-3
    assert abs(state.q[2] - reference[2]) <= 1e-3
