"""Benchmark of the model core: one fixed step, compiled and interpreted, versus scipy's solve_ivp (RK45,
the paper's ode45), and the whole-loop kernel.

Prints, all in one run: median and p99 wall time of ``WalkerModel.step`` at dt = 1 ms and 5 ms on a
1 kHz stream of noisy handle wrenches with the compiled kernels, the same with the interpreted
kernels (a subprocess with NUMBA_DISABLE_JIT=1, shorter stream), the step kernel alone (called from
compiled code, no Python call), ``solve_ivp(method='RK45')`` one call per 1 kHz sample, simulated
seconds per wall second, the speed ratios, the position error of each after the run against DOP853
at rtol 1e-12 (same zero-order-hold input), and the loop kernel (``engine.loop.run_loop``, the
runner's rules included) over the stream as a 2 × 1 kHz bag at 200 Hz × 2 and 1000 Hz × 1.

    python bench/bench_model.py [--seconds 10]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np
from scipy.integrate import solve_ivp

from walker_dynamics.engine import RunnerConfig, layout
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.kernels import jit
from walker_dynamics.model import Mode, WalkerModel, WalkerParams, integrator
from walker_dynamics.model.layout import STATE_SIZE

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'walker.yaml'
SAMPLE_DT = 0.001


def wrench_stream(seconds: float, seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Measured-looking 1 kHz handle wrenches: a weaving push at walking pace plus sensor noise (N, N·m).

    (Until the kernels were compiled the push was 9 N a handle for good, which took the walker to 15 m/s;
    there the caster's swivel mode, about v/L_c = 375 rad/s, rightly makes 5 ms steps split.)"""
    rng = np.random.default_rng(seed)
    stream = []
    for n in range(int(round(seconds / SAMPLE_DT))):
        t = n * SAMPLE_DT
        swing = 3.0 * math.sin(0.6 * t)
        push = 1.6 + 2.0 * math.sin(0.8 * t)          # about the rolling resistance: 0.5–2 m/s, walking pace
        left = np.array([0.5, push - swing, -20.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
        right = np.array([0.0, push + swing, -20.0, 0.0, 0.0, 0.1]) + rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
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


@numba.njit
def _kernel_steps(p, packed, wrenches, dt, out):
    """``integrator.step_packed`` over the held wrenches, from compiled code (no Python call per step)."""
    state = packed.copy()
    for k in range(len(wrenches)):
        integrator.step_packed(p, state, wrenches[k], dt, out)
        state[:] = out


def run_kernel(model: WalkerModel, stream, dt: float) -> float:
    """s of wall time per step of the step kernel alone."""
    wrenches = np.array([np.concatenate(pair) for pair in held(stream, dt)])
    packed, out = model.initial_state(speed=0.6).packed, np.empty(STATE_SIZE)
    _kernel_steps(model.constants, packed, wrenches[:10], dt, out)
    started = time.perf_counter()
    _kernel_steps(model.constants, packed, wrenches, dt, out)
    return (time.perf_counter() - started) / len(wrenches)


def run_loop_kernel(model: WalkerModel, stream, rate_hz: float, substeps: int) -> tuple[float, int]:
    """(simulated s per wall s, model steps) of the loop kernel over the stream as a 2 × 1 kHz bag."""
    count = len(stream)
    times = 1_800_000_000_000_000_000 + np.repeat(np.arange(count) * 1_000_000, 2)
    handles = np.tile([0, 1], count)
    wrenches = np.array([w for pair in stream for w in pair])
    config = RunnerConfig(rate_hz=rate_hz, substeps=substeps)
    run_loop(model, config, times[:20], handles[:20], times[:20] * 1e-9, wrenches[:20])
    started = time.perf_counter()
    result = run_loop(model, config, times, handles, times * 1e-9, wrenches)
    wall = time.perf_counter() - started
    return count * SAMPLE_DT / wall, int(result.counts[-1, layout.STEPS])


def interpreted(seconds: float) -> dict:
    """The step medians with NUMBA_DISABLE_JIT=1 (this script in a subprocess)."""
    done = subprocess.run([sys.executable, __file__, '--interpreted', '--seconds', str(seconds)], check=True,
                          capture_output=True, text=True, env={**os.environ, 'NUMBA_DISABLE_JIT': '1'})
    return json.loads(done.stdout.splitlines()[-1])


def percentile(values, fraction):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='simulated seconds per run')
    parser.add_argument('--interpreted', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args()
    model = WalkerModel(WalkerParams.from_yaml(CONFIG))
    stream = wrench_stream(args.seconds)
    if args.interpreted:
        assert not jit.COMPILED
        medians = {dt: statistics.median(run_fixed(model, stream, dt)[1]) for dt in (0.001, 0.005)}
        print(json.dumps({str(dt): value for dt, value in medians.items()}))
        return
    slow = interpreted(min(args.seconds, 2.0))
    run_fixed(model, stream[:20], 0.001)       # compile (or load) before timing
    print(f'walker model benchmark: {args.seconds:g} s of a 1 kHz noisy handle-wrench stream '
          f'(interpreted: {min(args.seconds, 2.0):g} s)')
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
        kernel = run_kernel(model, stream, dt)
        print(f'{"  step kernel alone (no Python call)":34s} {kernel * 1e6:10.2f} {"":9s} {dt / kernel:13.1f} '
              f'{(rk45_per_sample * dt / SAMPLE_DT) / kernel:8.1f}')
        print(f'{"  interpreted (NUMBA_DISABLE_JIT=1)":34s} {slow[str(dt)] * 1e6:10.1f} {"":9s} '
              f'{dt / slow[str(dt)]:13.1f} {(rk45_per_sample * dt / SAMPLE_DT) / slow[str(dt)]:8.2f}   '
              f'compiled is {slow[str(dt)] / median:.0f}x faster')
        if dt == SAMPLE_DT:
            rk45_error = math.hypot(rk45_state[0] - reference[0], rk45_state[1] - reference[1])
            loop_share = median / SAMPLE_DT
    print(f'{"solve_ivp RK45, one call / sample":34s} {rk45_per_sample * 1e6:10.1f} '
          f'{percentile(rk45_times, 0.99) * 1e6:9.1f} {SAMPLE_DT / rk45_per_sample:13.1f} {1.0:8.1f} '
          f'{rk45_error:11.2e} m')
    print(f'a 1 kHz loop of WalkerModel.step uses {100 * loop_share:.1f} % of one core '
          f'(target: step ≤ 10 µs median from Python)')
    for rate_hz, substeps in ((200.0, 2), (1000.0, 1)):
        speed, steps = run_loop_kernel(model, stream, rate_hz, substeps)
        print(f'loop kernel, {rate_hz:g} Hz x {substeps}: {speed:8.0f} simulated s per wall s '
              f'({steps} steps, rules and hold included; target >= 3000x at 200 Hz x 2)')


if __name__ == '__main__':
    main()
