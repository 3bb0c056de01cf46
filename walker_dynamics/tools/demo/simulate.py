"""``simulate``: run a scenario file through the model core, no ROS and no CAN, and print the result.

    simulate [--scenario config/scenarios/demo.yaml] [--params config/walker.yaml] [--dt 0.005]
             [--csv out.csv]

Every ``--every`` seconds it prints time, pose in odom (REP 103: x forward, y left), speed, the
normal forces N1–N3, the constraint forces λ1/λ2 and the slip-mode flags.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from typing import Iterator

from walker_dynamics.can.paths import resolve_config_path
from walker_dynamics.exit_codes import EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.model import InvalidParameterError, WalkerModel, WalkerParams, slip_mode_byte
from walker_dynamics.model.frames import odometry_from_state
from walker_dynamics.parameters import ParamsFileError
from walker_dynamics.scenario import Scenario, ScenarioError

DEFAULT_SCENARIO = 'scenarios/demo.yaml'
DEFAULT_PARAMS = 'walker.yaml'
COLUMNS = ('t', 'x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate', 'theta_c', 'N1', 'N2', 'N3',
           'lambda1', 'lambda2', 'slip_mode')


def rows(model: WalkerModel, scenario: Scenario, dt: float) -> Iterator[tuple]:
    """Yield one row of COLUMNS per step over the scenario (noise-free wrenches)."""
    state = model.initial_state()
    steps = int(round(scenario.duration / dt))
    for n in range(steps + 1):
        t = n * dt
        x, y, yaw, vf, vl, wz = odometry_from_state(state.q, state.qd)
        yield (t, x, y, yaw, vf, vl, wz, float(state.q[3]), *map(float, state.normal_forces),
               *map(float, state.lam), slip_mode_byte(state))
        left, right = scenario.wrench_at(t)
        state = model.step(state, left, right, dt)


def _positive(text: str) -> float:
    """argparse type of ``--dt`` and ``--every``: a finite number > 0, s."""
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a finite number of seconds > 0, got {text}')
    return value


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``simulate``: 0 done, 2 an invalid parameter, scenario or option, 130 Ctrl-C."""
    parser = argparse.ArgumentParser(
        prog='simulate', description=__doc__.split('\n\n')[0].replace('``', ''))
    parser.add_argument('--scenario', default=DEFAULT_SCENARIO,
                        help=f'scenario file, absolute or under config/ (default {DEFAULT_SCENARIO})')
    parser.add_argument('--params', action='append', help='ROS 2 parameters file (model_node section), '
                        f'absolute or under config/; repeat to overlay (default {DEFAULT_PARAMS})')
    parser.add_argument('--dt', type=_positive, default=0.005, help='fixed step, s (default 0.005)')
    parser.add_argument('--every', type=_positive, default=0.5, help='print interval, s (default 0.5)')
    parser.add_argument('--csv', help='also write every step to this CSV file')
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:
        print('simulate: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED


def _run(args: argparse.Namespace) -> int:
    try:
        params = [resolve_config_path(name) for name in (args.params or [DEFAULT_PARAMS])]
        model = WalkerModel(WalkerParams.from_yaml(*params))
        scenario = Scenario.from_yaml(resolve_config_path(args.scenario))
    except (InvalidParameterError, ParamsFileError, ScenarioError, OSError) as error:
        print(f'simulate: {error}', file=sys.stderr)
        return EXIT_INVALID
    print(f'scenario: {scenario.description or args.scenario} ({scenario.duration:g} s, dt {args.dt:g} s)')
    print(f'{"t s":>6} {"x m":>7} {"y m":>7} {"yaw rad":>8} {"v m/s":>6} {"N1 N":>7} {"N2 N":>7} '
          f'{"N3 N":>7} {"λ1 N":>7} {"λ2 N":>7} flags')
    stride = max(1, int(round(args.every / args.dt)))
    writer = None
    stream = open(args.csv, 'w', newline='', encoding='utf-8') if args.csv else None
    if stream:
        writer = csv.writer(stream)
        writer.writerow(COLUMNS)
    for n, row in enumerate(rows(model, scenario, args.dt)):
        if writer:
            writer.writerow(row)
        if n % stride == 0:
            t, x, y, yaw, vf, _, _, _, n1, n2, n3, l1, l2, flags = row
            names = [name for bit, name in ((1, 'rear-sliding'), (2, 'caster-sliding'), (4, 'lifted'))
                     if flags & bit]
            print(f'{t:6.2f} {x:7.3f} {y:7.3f} {yaw:8.3f} {vf:6.2f} {n1:7.1f} {n2:7.1f} {n3:7.1f} '
                  f'{l1:7.2f} {l2:7.2f} {",".join(names) or "rolling"}')
    if stream:
        stream.close()
        print(f'wrote {args.csv}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
