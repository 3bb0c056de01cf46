"""The observer's figures on a generated 60 s floor-change walk: open loop against the observer.

    python bench/bench_observer.py [--seconds 60] [--seed 11] [--repeat 3]

The walk (test/observer_bags.py): a walker of 10.6 kg (m1 10.2 kg) whose floor's rolling resistance doubles
at half time, noisy wheel odometry at 50 Hz. The model starts from the shipped parameters (config/walker.yaml:
m1 9.0 kg, mu 0.03), as ``offline --horizon`` would run it; the observer adapts mu and m1. Prints
- the drift of the state: the distance of base_link from the truth at the end, and its maximum;
- the 2 s look-ahead (model_node's, every horizon_period, ``lookahead_replay.lookahead_of``): how far
  the end of its held path lies from where the walker really was 2 s later, median and max;
- the estimates: mu before the change and after it, the time from the change until mu stays within 15 %
  of the new value, the final m1;
- the CPU cost (process time, best of ``--repeat``, interleaved) of the observer with adaptation in
  model_node's per-message path (``ModelRunner``: each Odometry message's bytes read with
  ``messages.odometry_measurement`` and taken; each tick corrected) over the same path without it (its
  share of the whole node: ``bench/bench_node.py --sections observer``);
- ``offline --observer`` over a bag of the walk (``offline_run.run``): × real time.
The targets: mu within 15 % of the new value within 10 s and held; ``offline --observer`` ≥ 200× real time
(and the observer's cost ≤ 10 % of model_node's CPU: ``bench_node``).
"""
import argparse
import gc
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / 'test')]

from rclpy.serialization import serialize_message  # noqa: E402

from observer_bags import ODOMETRY_TOPIC, START_S, WALKER_10_6, generate, odometry_message, params_of, walking, \
    write_walk_bag  # noqa: E402
from walker_dynamics.engine import HANDLES, ModelRunner  # noqa: E402
from walker_dynamics.engine.layout import INFO_STAMP, OBSERVED_ESTIMATES, POSE_X, POSE_Y  # noqa: E402
from walker_dynamics.engine.loop import run_loop, tick_values_of  # noqa: E402
from walker_dynamics.interface.messages import odometry_measurement  # noqa: E402
from walker_dynamics.model import WalkerModel  # noqa: E402
from walker_dynamics.tools.offline import offline_run  # noqa: E402
from walker_dynamics.tools.offline.lookahead_replay import lookahead_of  # noqa: E402
from walker_dynamics.tools.offline.ticks import Ticks  # noqa: E402

CONFIG = REPO / 'config' / 'walker.yaml'
TRACKING = 0.15
COST_TARGET = 0.10
SPEED_TARGET = 200.0


def truth_at(walk, t: np.ndarray) -> np.ndarray:
    """(n, 2) m, the true base_link position at bag times ``t`` (s), linearly between ticks."""
    return np.column_stack([np.interp(t, walk.truth_t, walk.truth[:, i]) for i in (0, 1)])


def drift(loop, walk) -> np.ndarray:
    """m, base_link's distance from the truth at each tick with steps."""
    stamps = loop.info[:, INFO_STAMP]
    keep = stamps <= walk.truth_t[-1]
    values = tick_values_of(loop.states[keep])
    return np.hypot(*(values[:, :2] - truth_at(walk, stamps[keep])).T)


def lookahead_errors(loop, model, settings, adapt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps s, ends (n, 2) m, later s): each look-ahead's start, the end of its held path in odom, the time
    it predicts for."""
    looks = lookahead_of(Ticks.of(loop, 0.0), model, settings.horizon, adapt)
    stamps = loop.info[looks.ticks.published[looks.rows], INFO_STAMP]
    ends = np.array([p.hold_poses[-1, POSE_X:POSE_Y + 1] for p in looks.predictions])
    later = stamps + np.array([p.hold_times[-1] for p in looks.predictions])
    return stamps, ends, later


def look_error(walk, stamps, ends, later) -> np.ndarray:
    """m, each look-ahead's end against where the walker really was then (those within the walk)."""
    keep = later <= walk.truth_t[-1]
    return np.hypot(*(ends[keep] - truth_at(walk, later[keep])).T)


def per_message(runner: ModelRunner, walk, odometry: list[bytes] | None) -> float:
    """CPU s of model_node's per-message path over the walk: wrenches, odometry messages (serialized), ticks."""
    times_ns, handles, stamps, wrenches = walk.samples
    events = [(int(t), 0, k) for k, t in enumerate(times_ns)]
    if odometry is not None:
        events += [(int(t), 1, k) for k, t in enumerate(walk.odometry[0])]
    events.sort()
    period_ns = int(round(1e9 / runner.config.rate_hz))
    runner.reset()
    gc.collect()
    started = time.process_time()
    clock = events[0][0]
    runner.tick(clock * 1e-9)
    fire = (clock // period_ns + 1) * period_ns
    for time_ns, kind, k in events:
        if kind == 0:
            runner.on_wrench(HANDLES[handles[k]], stamps[k], wrenches[k])
        else:
            runner.on_odometry(*odometry_measurement(odometry[k]))
        clock = max(clock, time_ns)
        if clock >= fire:
            runner.tick(clock * 1e-9)
            fire = (clock // period_ns + 1) * period_ns
    return time.process_time() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--seed', type=int, default=11)
    parser.add_argument('--repeat', type=int, default=3)
    args = parser.parse_args()
    shipped = offline_run.load_settings([CONFIG])
    observing = offline_run.load_settings([CONFIG], observer=ODOMETRY_TOPIC, adapt='mu,m1')
    truth = params_of(shipped.params, **WALKER_10_6)
    change = args.seconds / 2.0
    walk = generate(walking(args.seconds, harder_from=change, harder=1.7), truth, shipped.runner,
                    changes={'mu': 2.0 * truth.mu}, change_at=change, seed=args.seed)
    model = WalkerModel(shipped.params)
    print(f'{args.seconds:g} s walk, truth m1 + m2 = {truth.m1 + truth.m2:g} kg, mu {truth.mu:g} → '
          f'{2 * truth.mu:g} at {change:g} s; model from the shipped parameters (m1 {shipped.params.m1:g} kg, '
          f'mu {shipped.params.mu:g}); odometry {len(walk.odometry[0])} messages at 50 Hz')

    open_loop = run_loop(model, shipped.runner, *walk.samples)
    observed = run_loop(model, observing.runner, *walk.samples, observing.observer, walk.odometry)
    for name, loop, adapt in (('open loop', open_loop, ()), ('observer ', observed, observing.observer.adapt)):
        d = drift(loop, walk)
        errors = look_error(walk, *lookahead_errors(loop, model, shipped, adapt))
        print(f'{name}: state off the truth at the end {d[-1]:.3g} m (max {d.max():.3g} m); 2 s look-ahead '
              f'end off the truth {np.median(errors):.3g} m median, {errors.max():.3g} m max '
              f'({len(errors)} predictions)')

    t = observed.info[:, INFO_STAMP] - START_S
    mu = observed.observed[:, OBSERVED_ESTIMATES]
    mu_sd = observed.observed[:, OBSERVED_ESTIMATES + 1]
    m1 = observed.observed[:, OBSERVED_ESTIMATES + 2]
    before = (t > change - 10.0) & (t < change)
    after = t >= change
    outside = after & (np.abs(mu - 2.0 * truth.mu) > TRACKING * 2.0 * truth.mu)
    settle = (t[outside].max() - change) if outside.any() else 0.0
    print(f'mu before the change (last 10 s) {np.median(mu[before]):.4g} (range {mu[before].min():.4g}–'
          f'{mu[before].max():.4g}, truth {truth.mu:g}); within {TRACKING:.0%} of {2 * truth.mu:g} for good '
          f'{settle:.2f} s after the change (target ≤ 10 s: {"met" if settle <= 10.0 else "NOT met"}); final mu '
          f'{mu[-1]:.4g} ± {mu_sd[-1]:.2g}, m1 {m1[-1]:.4g} kg (truth {truth.m1:g})')

    messages = [serialize_message(odometry_message(s, v)) for s, v in zip(walk.odometry[1], walk.odometry[2])]
    plain = ModelRunner(model, shipped.runner)
    adapting = ModelRunner(model, observing.runner, observing.observer)
    per_message(plain, walk, None)
    per_message(adapting, walk, messages)
    without, with_ = [], []
    for _ in range(args.repeat):
        without.append(per_message(plain, walk, None))
        with_.append(per_message(adapting, walk, messages))
    base, cost = min(without), min(with_) - min(without)
    print(f'per-message path over {args.seconds:g} s: {1e3 * base / args.seconds:.2f} CPU ms/s without, '
          f'+{1e3 * cost / args.seconds:.2f} ms/s with the observer and adaptation at 50 Hz ({cost / base:.0%} of '
          f'the runner alone, which is a small part of model_node: its share of the node, target ≤ '
          f'{COST_TARGET:.0%}, is what bench/bench_node.py --sections observer measures)')

    with tempfile.TemporaryDirectory() as directory:
        bag = Path(directory) / 'walk'
        write_walk_bag(bag, walk)
        offline_run.run(bag, observing)
        speeds = []
        for _ in range(args.repeat):
            gc.collect()
            result = offline_run.run(bag, observing)
            speeds.append(result.bag_duration / result.wall_time)
        speed = statistics.median(speeds)
    print(f'offline --observer {ODOMETRY_TOPIC} --adapt mu,m1: {speed:.0f}× real time (median of {args.repeat}; '
          f'target ≥ {SPEED_TARGET:.0f}×: {"met" if speed >= SPEED_TARGET else "NOT met"})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
