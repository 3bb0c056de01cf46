"""``simulate``: run a scenario file through the model core, no ROS and no CAN, and print the result.

    simulate [--scenario config/scenarios/demo.yaml] [--params config/walker.yaml] [--dt 0.005]
             [--csv out.csv]

Every ``--every`` seconds it prints time, pose in odom (REP 103: x forward, y left), speed, the
normal forces N1–N3, the constraint forces λ1/λ2 and the slip-mode flags.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from .model import InvalidParameterError, WalkerModel, WalkerParams
from .model.frames import odometry_from_state
from .scenario import Scenario, ScenarioError

SHARE = Path(__file__).resolve().parents[1] / 'config'
COLUMNS = ('t', 'x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate', 'theta_c', 'N1', 'N2', 'N3',
           'lambda1', 'lambda2', 'slip_mode')


def slip_byte(state) -> int:
    """The /walker/slip_mode byte: bit 0 rear sliding, bit 1 caster sliding, bit 2 a wheel lifted."""
    return int(state.mode) | (4 if state.lifted else 0)


def rows(model: WalkerModel, scenario: Scenario, dt: float):
    """Yield one row of COLUMNS per step over the scenario (noise-free wrenches)."""
    state = model.initial_state()
    steps = int(round(scenario.duration / dt))
    for n in range(steps + 1):
        t = n * dt
        x, y, yaw, vf, vl, wz = odometry_from_state(state.q, state.qd)
        yield (t, x, y, yaw, vf, vl, wz, float(state.q[3]), *map(float, state.normal_forces),
               *map(float, state.lam), slip_byte(state))
        left, right = scenario.wrench_at(t)
        state = model.step(state, left, right, dt)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='simulate', description=__doc__.split('\n\n')[0])
    parser.add_argument('--scenario', default=str(SHARE / 'scenarios' / 'demo.yaml'))
    parser.add_argument('--params', action='append', help='ROS 2 parameters file; repeat to overlay '
                        '(default: config/walker.yaml)')
    parser.add_argument('--dt', type=float, default=0.005, help='fixed step, s')
    parser.add_argument('--every', type=float, default=0.5, help='print interval, s')
    parser.add_argument('--csv', help='also write every step to this CSV file')
    args = parser.parse_args(argv)
    try:
        model = WalkerModel(WalkerParams.from_yaml(*(args.params or [SHARE / 'walker.yaml'])))
        scenario = Scenario.from_yaml(args.scenario)
    except (InvalidParameterError, ScenarioError, OSError) as error:
        print(f'simulate: {error}', file=sys.stderr)
        return 2
    if not args.dt > 0:
        print('simulate: --dt must be > 0', file=sys.stderr)
        return 2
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
