"""The model's fault properties of test/test_model_faults.py, fuzzed longer than CI can afford (prints, never asserts).

    python bench/bench_fuzz_model.py [--cases 2000] [--seed 0]

- accuracy: random moving states, random handle wrenches up to what model_node admits (1500 N,
  300 N·m per handle, any direction), one step of 2.5 ms against 100 sub-steps; prints how many
  cases are more than 1 % off and the worst relative error;
- energy: a passive walker (μ = k = 0, random μ_n) shoved into a slide, then 100 steps of 5 ms with
  the hands off; prints how many steps gained more than 1e-6 J and the largest gain.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from walker_dynamics.model import WalkerModel, WalkerParams

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'walker.yaml'


def random_wrench(rng, force: float, torque: float) -> np.ndarray:
    f, t = rng.normal(size=3), rng.normal(size=3)
    return np.concatenate([f / np.linalg.norm(f) * rng.uniform(0, force),
                           t / np.linalg.norm(t) * rng.uniform(0, torque)])


def accuracy(model: WalkerModel, rng, cases: int, dt: float = 0.0025) -> tuple[int, float, int]:
    bad, worst, split = 0, 0.0, 0
    for _ in range(cases):
        state = model.initial_state(theta_c=rng.uniform(0, 2 * math.pi), speed=rng.uniform(-1, 1.5),
                                    yaw_rate=rng.uniform(-1, 1))
        push = random_wrench(rng, 100.0, 10.0)
        for _ in range(rng.integers(0, 40)):
            state = model.step(state, push, push, dt)
        left, right = random_wrench(rng, 1500.0, 300.0), random_wrench(rng, 1500.0, 300.0)
        one, fine = model.step(state, left, right, dt), state
        for _ in range(100):
            fine = model.step(fine, left, right, dt / 100)
        scale = max(np.max(np.abs(fine.qd)), np.max(np.abs(fine.qd - state.qd)), 1e-3)
        error = np.max(np.abs(one.qd - fine.qd)) / scale
        worst, bad, split = max(worst, error), bad + (error > 0.01), split + (one.substeps > 1)
    return bad, worst, split


def energy(params: WalkerParams, rng, cases: int) -> tuple[int, float, int]:
    gains, worst, steps = 0, -math.inf, 0
    for _ in range(cases):
        model = WalkerModel(dataclasses.replace(params, mu=0.0, k=0.0, mu_n=rng.uniform(0.02, 0.4)))
        state = model.initial_state(theta_c=rng.uniform(0, 2 * math.pi), speed=rng.uniform(-1.5, 1.5),
                                    yaw_rate=rng.uniform(-2, 2))
        shove = [rng.uniform(-150, 150), rng.uniform(-50, 50), -10.0, 0.0, 0.0, rng.uniform(-10, 10)]
        for _ in range(rng.integers(1, 60)):
            state = model.step(state, shove, shove, 0.005)
        before = model.kinetic_energy(state.q, state.qd)
        for _ in range(100):
            state = model.step(state, [0.0] * 6, [0.0] * 6, 0.005)
            after = model.kinetic_energy(state.q, state.qd)
            worst, gains, steps = max(worst, after - before), gains + (after - before > 1e-6), steps + 1
            before = after
    return gains, worst, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cases', type=int, default=2000, help='random cases of each property (default 2000)')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    params = WalkerParams.from_yaml(CONFIG)
    rng = np.random.default_rng(args.seed)
    started = time.perf_counter()
    bad, worst, split = accuracy(WalkerModel(params), rng, args.cases)
    print(f'accuracy: {bad} of {args.cases} violent steps more than 1 % off 100 sub-steps (worst {worst:.2e}); '
          f'{split} split themselves; {time.perf_counter() - started:.0f} s')
    started = time.perf_counter()
    gains, largest, steps = energy(params, rng, args.cases // 10)
    print(f'energy: {gains} of {steps} passive steps gained more than 1e-6 J (largest gain {largest:.2e} J); '
          f'{time.perf_counter() - started:.0f} s')


if __name__ == '__main__':
    main()
