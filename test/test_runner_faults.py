"""One wrench stamped in the future (a sensor PC's clock glitch) used to lock its
handle out until ``~/reset``; every later, correct sample was dropped as out of order. Now a run of
``resync_after`` out-of-order samples re-anchors the order, so a handle recovers from any bad stamp."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from walker_dynamics.engine import ModelRunner, RunnerConfig
from walker_dynamics.model import WalkerModel, WalkerParams

from ros_fixtures import REPO

MODEL = WalkerModel(WalkerParams.from_yaml(REPO / 'config' / 'walker.yaml'))
RECOVERY = 0.5
"""s: a handle is held again within this long of good input after any bad stamp."""


def wrench(k: int) -> np.ndarray:
    return np.array([0.0, 10.0 + 1e-3 * k, -20.0, 0.0, 0.0, 0.0])


def test_a_stamp_from_the_future_costs_two_samples_not_the_handle():
    runner = ModelRunner(MODEL, RunnerConfig())
    runner.tick(0.0)
    for k in range(10):
        assert runner.on_wrench('left', k * 0.01, wrench(k)) is None
    assert runner.on_wrench('left', 1e6, wrench(10)) is None     # the glitch (its force is fine)
    verdicts = [runner.on_wrench('left', k * 0.01, wrench(k)) for k in range(11, 20)]
    assert [v is None for v in verdicts] == [False, False] + [True] * 7
    np.testing.assert_array_equal(runner.held_wrench('left'), wrench(19))
    counts = runner.counters.handles['left']
    assert (counts.out_of_order, counts.resyncs, counts.accepted) == (2, 1, 18)


bad_stamp = st.sampled_from([math.nan, math.inf, -math.inf, 1e9, 1e6, -1e6, -5.0, 1e300])


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(rate_hz=st.floats(10.0, 2000.0), good_before=st.integers(1, 50), bad=st.lists(bad_stamp, min_size=1,
       max_size=5), resync_after=st.integers(1, 4))
def test_a_handle_recovers_within_half_a_second_of_good_input_after_any_bad_stamps(
        rate_hz, good_before, bad, resync_after):
    """Never more than RECOVERY s (and never more than resync_after samples) without the newest good
    wrench held, whatever stamps came before, at any sensor rate from 10 Hz to 2 kHz."""
    runner = ModelRunner(MODEL, RunnerConfig(resync_after=resync_after))
    period = 1.0 / rate_hz
    runner.tick(0.0)
    k = 0
    for _ in range(good_before):
        runner.on_wrench('right', k * period, wrench(k))
        k += 1
    for stamp in bad:
        runner.on_wrench('right', stamp, wrench(k))
        k += 1
    first_good = k * period
    while True:
        runner.on_wrench('right', k * period, wrench(k))
        if np.array_equal(runner.held_wrench('right'), wrench(k)):
            break
        k += 1
        assert k * period - first_good <= RECOVERY
    assert k * period - first_good <= min(RECOVERY, resync_after * period + 1e-12)
    assert not runner.tick(k * period + runner.config.period)[-1].stale[1]   # once its period is integrated


def test_samples_a_full_queue_dropped_are_counted_as_lost_from_the_stamps():
    """At 5 kHz model_node received 36 % of the samples and /diagnostics counted no drop. With
    the sensors' nominal rate given, every gap in the accepted stamps counts its missing samples."""
    rate = 1000.0
    runner = ModelRunner(MODEL, RunnerConfig(input_rate_hz=rate))
    rng = np.random.default_rng(5)
    kept = np.sort(rng.choice(5000, size=1800, replace=False))
    for k in kept:
        runner.on_wrench('left', k / rate + rng.normal(0.0, 1e-5), wrench(int(k)))
    counts = runner.counters.handles['left']
    assert counts.accepted == 1800
    assert counts.lost == kept[-1] - kept[0] + 1 - 1800
    unknown = ModelRunner(MODEL, RunnerConfig())
    for k in kept[:10]:
        unknown.on_wrench('left', k / rate, wrench(int(k)))
    assert unknown.counters.handles['left'].lost == 0                 # no nominal rate: nothing claimed
