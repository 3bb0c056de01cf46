"""The look-ahead's cost in model sub-steps, bounded whatever state it starts from: the predictions of
the sample bag (a lean that lifts a rear wheel at ~13.1 s, a shove that slides the rear wheels at
~10.6 s), with the shipped and the wet-floor parameters."""
from __future__ import annotations

import numpy as np
import pytest

from model_fixtures import CONFIG
from walker_dynamics.bags import BagReader
from walker_dynamics.engine.layout import LEFT, RIGHT
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.engine.lookahead import HorizonConfig
from walker_dynamics.model import WalkerModel, WalkerState
from walker_dynamics.model.layout import SUBSTEPS
from walker_dynamics.tools.offline.lookahead_replay import lookahead_of
from walker_dynamics.tools.offline.offline_run import load_settings
from walker_dynamics.tools.offline.ticks import Ticks
from walker_dynamics.tools.offline.wrench_input import wrench_samples

SAMPLE = CONFIG.parents[1] / 'test' / 'data' / 'sample_bag'
PARAMS = {'shipped': [CONFIG], 'wet_floor': [CONFIG, CONFIG.parent / 'wet_floor.yaml']}
HORIZON = HorizonConfig()
BUDGET = 2 * (2 * HORIZON.steps + HORIZON.trend_steps)
"""Model sub-steps a prediction may take: twice its steps (the sample's median is ~0.9 of them)."""


@pytest.fixture(scope='module', params=sorted(PARAMS))
def sample_run(request):
    """(model, ticks, look-ahead) of the sample bag run with one parameter set, as offline --horizon makes it."""
    settings = load_settings(PARAMS[request.param])
    with BagReader(SAMPLE, gap_s=settings.runner.input_timeout) as reader:
        samples = wrench_samples(reader)
    model = WalkerModel(settings.params)
    ticks = Ticks.of(run_loop(model, settings.runner, *samples), 0.0)
    return model, ticks, lookahead_of(ticks, model, settings.horizon)


def prediction_near(sample_run, t: float):
    """(index into the run's loop, prediction) of the last prediction made at or before ``t`` (s of the bag)."""
    _, ticks, looks = sample_run
    made = ticks.table()['t'][looks.rows]
    i = int(np.flatnonzero(made <= t + 1e-9)[-1])
    return int(ticks.published[looks.rows[i]]), looks.predictions[i]


def test_every_prediction_of_the_sample_takes_a_bounded_number_of_sub_steps(sample_run):
    """Failed before: the prediction from the lean at 13.09 s took 72 533 sub-steps (~750x the median's time)."""
    _, _, looks = sample_run
    substeps = np.array([p.substeps for p in looks.predictions])
    assert len(substeps) > 300 and np.all(substeps > 0)
    assert substeps.max() <= BUDGET, f'{substeps.max()} sub-steps, median {np.median(substeps):.0f}'


def test_a_walker_at_the_stick_slip_boundary_stays_at_rest_in_few_sub_steps(sample_run):
    """The lean held from 13.09 s: the walker comes to rest on a light rear wheel whose contacts neither
    hold it nor let it move (a sticking contact over its break-away force slips against its own
    friction once released). Each step stays at rest after a few returns to it; failed before
    with 2 731 sub-steps of dt/4096 in every other step, each moving it ~1e-14 m."""
    model, ticks, _ = sample_run
    k, prediction = prediction_near(sample_run, 13.1)
    used = ticks.loop.used[k]
    state = WalkerState(ticks.loop.states[k])
    rest, at_rest = None, 0
    for _ in range(HORIZON.steps):
        state = model.step(state, used[LEFT:RIGHT], used[RIGHT:], HORIZON.step)
        assert state.packed[SUBSTEPS] <= 64
        if not np.any(state.qd):
            at_rest += 1
            rest = state.q.copy() if rest is None else rest
            assert np.max(np.abs(state.q - rest)) <= 1e-9
    assert at_rest >= 20                   # it rests at the boundary for a stretch of the horizon
    assert np.allclose(prediction.hold[-1, :4], state.q, atol=1e-9)


def test_a_roll_out_held_at_rest_stops_stepping_and_keeps_the_models_path(sample_run):
    """The lean from 13.09 s comes to rest with the contacts at the stick-slip boundary: the hold
    roll-out takes no step once one holds the walker at rest (the model's steps would each take the
    sub-steps of a break-away and a return to rest), and its path is the model's to 1 µm."""
    model, ticks, _ = sample_run
    k, prediction = prediction_near(sample_run, 13.1)
    used = ticks.loop.used[k]
    state, poses, taken = WalkerState(ticks.loop.states[k]), [], 0
    for n in range(1, HORIZON.steps + 1):
        state = model.step(state, used[LEFT:RIGHT], used[RIGHT:], HORIZON.step)
        taken += int(state.packed[SUBSTEPS])
        if n % HORIZON.every == 0:
            poses.append(state.q.copy())
    assert np.max(np.abs(prediction.hold[1:, :4] - np.array(poses))) <= 1e-6
    assert prediction.substeps < taken        # all three roll-outs take fewer than the model stepping the hold path
