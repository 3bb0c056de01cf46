"""Benchmark of the model core: one fixed step versus scipy's solve_ivp (RK45, the document's ode45).

Prints median and p99 wall time of ``WalkerModel.step`` at dt = 1 ms and 5 ms on a 1 kHz stream of
noisy handle wrenches, simulated seconds per wall second, the same model integrated by
``solve_ivp(method='RK45')`` one call per 1 kHz sample in the same run, the speed ratio, and the
position error of each after the run against DOP853 at rtol 1e-12 (same zero-order-hold input).

    python bench/bench_model.py [--seconds 10]
"""
from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from walker_dynamics.model import Mode, WalkerModel, WalkerParams

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'walker.yaml'
SAMPLE_DT = 0.001


def wrench_stream(seconds: float, seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Measured-looking 1 kHz handle wrenches: a weaving push plus sensor noise (N, N·m)."""
    rng = np.random.default_rng(seed)
    stream = []
    for n in range(int(round(seconds / SAMPLE_DT))):
        t = n * SAMPLE_DT
        swing = 3.0 * math.sin(0.6 * t)
        left = np.array([0.5, 9.0 - swing, -20.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
        right = np.array([0.0, 9.0 + swing, -20.0, 0.0, 0.0, 0.1]) + rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
        stream.append((left, right))
    return stream


def held(stream, dt: float):
    """The stream as a fixed-step loop of ``dt`` sees it: the latest sample held over each step."""
    stride = int(round(dt / SAMPLE_DT))
    return stream[::stride]


def run_fixed(model: WalkerModel, stream, dt: float):
    state = model.initial_state(speed=0.6)
    times = []
    clock = time.perf_counter
    for left, right in held(stream, dt):
        start = clock()
        state = model.step(state, left, right, dt)
        times.append(clock() - start)
    return state, times


def run_ivp(model: WalkerModel, stream, dt: float, **options):
    state = model.initial_state(speed=0.6)
    x = np.concatenate([state.q, state.qd])
    times = []
    for left, right in held(stream, dt):
        def rhs(_, y, left=left, right=right):
            qdd, _ = model.accelerations(y[:4], y[4:], left, right, Mode(0))
            return np.concatenate([y[4:], qdd])
        start = time.perf_counter()
        x = solve_ivp(rhs, (0.0, dt), x, **options).y[:, -1]
        times.append(time.perf_counter() - start)
    return x, times


def percentile(values, fraction):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='simulated seconds per run')
    args = parser.parse_args()
    model = WalkerModel(WalkerParams.from_yaml(CONFIG))
    stream = wrench_stream(args.seconds)
    print(f'walker model benchmark: {args.seconds:g} s of a 1 kHz noisy handle-wrench stream')
    rk45_state, rk45_times = run_ivp(model, stream, SAMPLE_DT, method='RK45')
    rk45_per_sample = statistics.median(rk45_times)
    print(f'{"integrator":34s} {"median µs":>10s} {"p99 µs":>9s} {"sim s/wall s":>13s} '
          f'{"× RK45":>8s} {"pos. error":>11s}')
    for dt in (0.001, 0.005):
        reference, _ = run_ivp(model, stream, dt, method='DOP853', rtol=1e-12, atol=1e-13)
        state, times = run_fixed(model, stream, dt)
        error = math.hypot(state.q[0] - reference[0], state.q[1] - reference[1])
        median = statistics.median(times)
        speed = dt / median
        ratio = (rk45_per_sample * dt / SAMPLE_DT) / median
        print(f'{"WalkerModel.step, dt = %g ms" % (dt * 1e3):34s} {median * 1e6:10.1f} '
              f'{percentile(times, 0.99) * 1e6:9.1f} {speed:13.1f} {ratio:8.1f} {error:11.2e} m')
        if dt == SAMPLE_DT:
            rk45_error = math.hypot(rk45_state[0] - reference[0], rk45_state[1] - reference[1])
            loop_share = median / SAMPLE_DT
    print(f'{"solve_ivp RK45, one call / sample":34s} {rk45_per_sample * 1e6:10.1f} '
          f'{percentile(rk45_times, 0.99) * 1e6:9.1f} {SAMPLE_DT / rk45_per_sample:13.1f} {1.0:8.1f} '
          f'{rk45_error:11.2e} m')
    print(f'a 1 kHz loop of WalkerModel.step uses {100 * loop_share:.1f} % of one core '
          f'(target: step ≤ 50 µs median, ≥ 20× RK45)')


if __name__ == '__main__':
    main()
