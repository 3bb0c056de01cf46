"""identify speed: wall time of fitting the default five parameters (m1, mu, I1, v1, k) to 60 s bags.

    python bench/bench_identify.py [--seconds 60] [--bags 8] [--jobs 2]

Writes bags of a 60 s walk (push off, walks, turns of three strengths both ways, brakes, rests; both
handles at 250 Hz) with the truth odometry of the model with known parameters (+30 % m1, −27 % mu, ...,
2 mm / 0.005 rad / 0.01 m/s noise) in a temporary directory, then times, from the start parameters
config/walker.yaml: loading + fitting one bag with one process, N bags with ``--jobs`` and, for
comparison, N bags with one process. Prints
the wall times, the parameter sets evaluated and the segment runs of the model, and the fitted values
against the true ones. The target: one bag in ≤ 30 s. Never asserts.
"""
import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'test'))  # synthetic_bags, shared with the tests

from synthetic_bags import scenario_samples, write_synthetic_bag  # noqa: E402
from walker_dynamics.scenario import Scenario  # noqa: E402
from walker_dynamics.tools.identify.identify import DEFAULT_FIT, identify  # noqa: E402
from walker_dynamics.tools.identify.identify_data import load_bag  # noqa: E402
from walker_dynamics.tools.offline.offline_run import load_settings  # noqa: E402

TARGET_S = 30.0
TRUE = {'m1': 11.7, 'mu': 0.022, 'I1': 1.05, 'v1': 0.25, 'k': 0.013}
TRUTH = '/walker/truth_odom'
SEGMENT_S = 2.0


def walk(seconds: float, seed: int, mirror: bool) -> Scenario:
    """A walk of ``seconds`` s: 12 s blocks of push off, walk, a turn (1.5, 3 or 4 N between the hands, alternating
    sides), walk, brake, rest."""
    segments, t, block = [], 0.0, 0
    while t < seconds:
        turn = (1.5, 3.0, 4.0)[block % 3] * (-1.0 if (block % 2) != mirror else 1.0)
        for length, ramp, left, right in ((1.0, 0.0, 0.0, 0.0), (1.5, 0.3, 6.0, 6.0), (1.5, 0.3, 2.0, 2.0),
                                          (2.5, 0.4, 2.0 - turn / 2, 2.0 + turn / 2), (1.5, 0.3, 2.0, 2.0),
                                          (1.0, 0.2, -4.0, -4.0), (3.0, 0.2, 0.0, 0.0)):
            t += length
            segments.append({'until': t, 'ramp': ramp, 'left': [0, left, -20, 0, 0, 0],
                             'right': [0, right, -20, 0, 0, 0]})
        block += 1
    segments = [s for s in segments if s['until'] <= seconds] or segments[:1]
    return Scenario.from_mapping({'segments': segments, 'rate_hz': 250,
                                  'noise': {'force': 0.3, 'torque': 0.01, 'seed': seed}})


def fit_time(paths, settings, jobs: int):
    """(wall s of loading + fitting, FitResult)."""
    started = time.perf_counter()
    bags = [load_bag(path, TRUTH, settings.params, settings.runner, SEGMENT_S) for path in paths]
    result = identify(bags, settings.params, DEFAULT_FIT, jobs=jobs)
    return time.perf_counter() - started, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--bags', type=int, default=8)
    parser.add_argument('--jobs', type=int, default=2)
    args = parser.parse_args()
    settings = load_settings([REPO / 'config' / 'walker.yaml'])
    true = dataclasses.replace(settings.params, **TRUE)
    with tempfile.TemporaryDirectory(prefix='bench_identify_') as tmp:
        started = time.perf_counter()
        paths = []
        for index in range(args.bags):
            paths.append(Path(tmp) / f'walk_{index}')
            write_synthetic_bag(paths[-1], scenario_samples(walk(args.seconds, index + 1, index % 2 == 1)), true,
                                settings.runner, seed=100 + index)
        print(f'wrote {args.bags} bags of {args.seconds:g} s in {time.perf_counter() - started:.1f} s')
        for label, chosen, jobs in (('1 bag, 1 process', paths[:1], 1),
                                    (f'{args.bags} bags, --jobs {args.jobs}', paths, args.jobs),
                                    (f'{args.bags} bags, 1 process', paths, 1)):
            wall, result = fit_time(chosen, settings, jobs)
            target = (f'target {TARGET_S:g} s: {"met" if wall <= TARGET_S else "NOT met"}' if len(chosen) == 1
                      else f'{wall / len(chosen):.1f} s per bag')
            print(f'{label:24s} {wall:6.1f} s wall ({target}); '
                  f'{result.evaluations} parameter sets, {result.segment_runs} segment runs '
                  f'({result.segment_runs / wall:.0f}/s), {"converged" if result.converged else "NOT converged"}')
            for p in result.params:
                print(f'    {p.name:4s} {p.value:.4g} ± {max(p.se, p.se_segments):.2g} ({p.status}), true '
                      f'{TRUE[p.name]:.4g}: {p.value / TRUE[p.name] - 1:+.1%}')


if __name__ == '__main__':
    main()
