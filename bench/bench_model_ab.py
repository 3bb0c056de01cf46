"""Back-to-back benchmark of the model against an older commit's model, in one process (figures printed).

The machine is shared, so timings of separate runs are not comparable: this loads ``walker_dynamics/model``
of ``--baseline`` (a git revision of this repository, extracted into a temporary package ``oldmodel``)
next to this tree's, and times both in interleaved chunks by thread CPU time, printing min and median
of the chunks and the ratio of the medians:

1. the step kernel over a 1 kHz noisy handle-wrench stream (bench_model's), from compiled code, at
   dt = 1 ms and 5 ms;
2. ``WalkerModel.step`` from Python over the same stream at dt = 1 ms;
3. the 860 kernel steps of a look-ahead prediction's roll-outs (400 pushed + 400 released + 60 trend
   steps at 5 ms from walking pace), from compiled code;

and whether both models give the same states, bit for bit, over each of these streams and over shoves
that slide and lift the walker (the largest difference if not).

    python bench/bench_model_ab.py --baseline 469a831 [--seconds 2]
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'bench'))

import bench_model  # noqa: E402
from walker_dynamics.model import WalkerModel, WalkerParams, integrator, jit  # noqa: E402
from walker_dynamics.model.layout import STATE_SIZE  # noqa: E402

CONFIG = REPO / 'config' / 'walker.yaml'
PUSH = np.array([0.0, 4.0, -20.0, 0.0, 0.0, 0.0])


def baseline_package(revision: str, into: Path):
    """``walker_dynamics/model`` of ``revision`` as the importable package ``oldmodel`` under ``into``."""
    archive = subprocess.run(['git', '-C', str(REPO), 'archive', revision, 'walker_dynamics/model'],
                             check=True, capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(into)], input=archive, check=True)
    (into / 'walker_dynamics' / 'model').rename(into / 'oldmodel')
    for name in ('model', 'engine', 'bags'):                      # what its jit.py hashes
        (into / name).mkdir(exist_ok=True)
    sys.path.insert(0, str(into))
    cache = os.environ.get('WALKER_DYNAMICS_CACHE')
    os.environ['WALKER_DYNAMICS_CACHE'] = str(into / 'cache')   # compiled anew, by this tree's code generator:
    import oldmodel
    if jit.COMPILED:       # its jit.py patched numba's over this tree's, whose cached code it cannot load
        jit._CODEGEN._library_class, jit._CODEGEN.set_env = jit._Library, jit._set_environment
    if cache is None:
        del os.environ['WALKER_DYNAMICS_CACHE']
    else:
        os.environ['WALKER_DYNAMICS_CACHE'] = cache
    return oldmodel


def loop_of(module):
    """A compiled loop of ``module.step_packed`` over rows of wrenches."""
    @numba.njit
    def loop(p, packed, wrenches, dt, out):
        state = packed.copy()
        for k in range(len(wrenches)):
            module.step_packed(p, state, wrenches[k], dt, out)
            state[:] = out
    return loop


def shoves(seconds: float, seed: int = 5) -> np.ndarray:
    """Rows of 12 wrenches at 1 kHz: random shoves held 0.2 s each (up to 300 N sideways, 150 N down) that
    slide the axles and lift wheels."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(int(seconds / 0.2)):
        shove = rng.uniform(-1.0, 1.0, 12) * np.array([300, 120, 150, 20, 20, 10] * 2)
        rows += [shove] * 200
    return np.array(rows)


def agreement(models: dict, streams: dict) -> None:
    """Print, per stream (name → (start speed m/s, wrench rows, dt s)), whether every state of both models'
    step kernels (``models``: name → (model, its integrator module)) agrees bit for bit."""
    for label, (speed, wrenches, dt) in streams.items():
        paths = {}
        for name, (model, module) in models.items():
            state, out = model.initial_state(speed=speed).packed.copy(), np.empty(STATE_SIZE)
            path = []
            for row in wrenches:
                if module.step_packed(model.constants, state, row, dt, out) != module.OK:
                    break
                state = out.copy()
                path.append(state)
            paths[name] = np.array(path)
        old, new = paths['baseline'], paths['this tree']
        same = old.shape == new.shape and np.array_equal(old.view(np.int64), new.view(np.int64))
        worst = np.max(np.abs(old - new)) if old.shape == new.shape else math.inf
        print(f'states, {label}: {len(new)} steps, ' + ('identical bit for bit' if same else
                                                        f'DIFFERENT (largest difference {worst:.3g})'), flush=True)


def compare(label: str, runs: dict, repeats: int, unit: str) -> None:
    """Time each run of ``runs`` (name → callable returning a per-item time) interleaved; print."""
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            times[name].append(run())
    medians = {name: statistics.median(values) for name, values in times.items()}
    figures = '  '.join(f'{name} min {min(v):.2f} median {medians[name]:.2f} {unit}' for name, v in times.items())
    print(f'{label}: {figures}  (baseline / this tree: {medians["baseline"] / medians["this tree"]:.2f}x)',
          flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--baseline', required=True, help='git revision whose model is the baseline')
    parser.add_argument('--seconds', type=float, default=2.0, help='simulated seconds of the stream')
    parser.add_argument('--repeats', type=int, default=9, help='interleaved chunks per figure')
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = baseline_package(args.baseline, Path(tmp))
        models = {'baseline': (old.WalkerModel(old.WalkerParams.from_yaml(CONFIG)), loop_of(old.integrator)),
                  'this tree': (WalkerModel(WalkerParams.from_yaml(CONFIG)), loop_of(integrator))}
        stream = bench_model.wrench_stream(args.seconds)
        clock = time.thread_time
        print(f'model step, baseline {args.baseline} vs this tree, thread CPU time, {args.repeats} interleaved '
              f'chunks (the machine may be shared: compare the ratio)', flush=True)
        for dt in (0.001, 0.005):
            wrenches = np.array([np.concatenate(pair) for pair in bench_model.held(stream, dt)])

            def kernel(model, loop, wrenches=wrenches, dt=dt):
                packed, out = model.initial_state(speed=0.6).packed, np.empty(STATE_SIZE)
                start = clock()
                loop(model.constants, packed, wrenches, dt, out)
                return (clock() - start) / len(wrenches) * 1e6
            for model, loop in models.values():
                loop(model.constants, model.initial_state(speed=0.6).packed, wrenches[:10], dt,
                     np.empty(STATE_SIZE))
            compare(f'step kernel in a compiled loop, dt = {dt * 1e3:g} ms',
                    {name: (lambda m=m, lp=lp: kernel(m, lp)) for name, (m, lp) in models.items()}, args.repeats, 'µs')
        held = bench_model.held(stream, 0.001)[:2000]

        def python_steps(model):
            state = model.initial_state(speed=0.6)
            start = clock()
            for left, right in held:
                state = model.step(state, left, right, 0.001)
            return (clock() - start) / len(held) * 1e6
        runs = {name: (lambda m=m: python_steps(m)) for name, (m, _) in models.items()}
        compare('WalkerModel.step from Python, dt = 1 ms', runs, args.repeats, 'µs')
        pushed = np.concatenate([PUSH, PUSH])
        plan = np.array([pushed] * 400 + [np.zeros(12)] * 400 + [pushed * 1.01] * 60)
        starts = {}
        for name, (model, loop) in models.items():
            state = model.initial_state()
            for _ in range(400):
                state = model.step(state, PUSH, PUSH, 0.005)
            starts[name] = state.packed
            loop(model.constants, state.packed, plan[:5], 0.005, np.empty(STATE_SIZE))

        def rollouts(name):
            model, loop = models[name]
            start = clock()
            loop(model.constants, starts[name], plan, 0.005, np.empty(STATE_SIZE))
            return (clock() - start) * 1e3
        compare('a prediction\'s 860 roll-out steps (kernel)', {name: (lambda n=name: rollouts(n)) for name in models},
                args.repeats, 'ms')
        shoved = shoves(args.seconds)
        modules = {'baseline': old.integrator, 'this tree': integrator}
        agreement({name: (model, modules[name]) for name, (model, _) in models.items()},
                  {'the stream at 1 ms': (0.6, np.array([np.concatenate(p) for p in held]), 0.001),
                   'the roll-out plan at 5 ms': (0.0, plan, 0.005),
                   'shoves at 1 ms': (0.6, shoved, 0.001), 'shoves at 5 ms': (0.6, shoved[::5], 0.005)})


if __name__ == '__main__':
    main()
