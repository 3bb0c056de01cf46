"""Without dissipation the constrained walker keeps its kinetic energy and its constraints."""
import numpy as np
import pytest

from walker_dynamics.model import Mode, WalkerModel

from model_fixtures import asymmetric_params, run, wrench

DT = 0.005


def push_then_release(t):
    """1 s of a turning push (right handle harder), then hands off."""
    if t < 1.0:
        return wrench(fy=8.0, fz=-10.0), wrench(fx=2.0, fy=14.0, fz=-10.0, tz=0.5)
    return wrench(), wrench()


def coast(model):
    """States after the release over 60 s at dt = 5 ms, and their kinetic energies (J)."""
    states = run(model, model.initial_state(), push_then_release, 61.0, DT)
    released = [s for n, s in enumerate(states) if n * DT >= 1.0 + DT]
    return released, np.array([model.kinetic_energy(s.q, s.qd) for s in released])


@pytest.mark.slow
def test_rolling_walker_conserves_energy_and_constraints():
    model = WalkerModel(asymmetric_params(mu=0.0, k=0.0, mu_n=50.0))
    released, energy = coast(model)
    assert energy[0] > 0.5                               # it really moves (J)
    assert max(abs(s.qd[2]) for s in released) > 0.05   # it turns, so this is not a straight line
    assert np.abs(energy / energy[0] - 1.0).max() <= 1e-6
    assert max(model.constraint_residual(s) for s in released) <= 1e-9
    assert all(s.mode == Mode(0) for s in released)


@pytest.mark.slow
def test_free_sliding_walker_conserves_energy():
    model = WalkerModel(asymmetric_params(mu=0.0, k=0.0, mu_n=0.0))
    released, energy = coast(model)
    assert energy[0] > 0.5
    assert all(s.mode == Mode.REAR_SLIDING | Mode.CASTER_SLIDING for s in released)
    assert np.abs(energy / energy[0] - 1.0).max() <= 1e-6


def test_rolling_resistance_and_damping_dissipate():
    model = WalkerModel(asymmetric_params())
    states = run(model, model.initial_state(), push_then_release, 4.0, DT)
    energy = [model.kinetic_energy(s.q, s.qd) for s in states[int(1.2 / DT):]]
    assert all(b <= a + 1e-12 for a, b in zip(energy, energy[1:]))
