"""Back-to-back benchmark of the model against an older commit's model (figures printed).

The machine is shared, so timings of separate runs are not comparable: this runs ``--baseline`` (a git
revision of this repository, extracted into a temporary folder, with a kernel cache of its own) and this
tree in two worker processes side by side, and has them time the same work in alternating rounds by
thread CPU time, printing min and median of the rounds and the ratio of the medians:

1. the step kernel over a 1 kHz noisy handle-wrench stream (bench_model's), from compiled code, at
   dt = 1 ms and 5 ms;
2. ``WalkerModel.step`` from Python over the same stream at dt = 1 ms;
3. the 860 kernel steps of a look-ahead prediction's roll-outs (400 pushed + 400 released + 60 trend
   steps at 5 ms from walking pace), from compiled code;

and whether both models give the same states, bit for bit, over each of these streams and over shoves
that slide and lift the walker (a hash of every state of each).

    python bench/bench_model_ab.py --baseline d807263 [--seconds 2] [--repeats 9] [--python PYTHON]

``--python`` runs this tree under another interpreter (e.g. a venv with Ubuntu 24.04's numba 0.58.1),
the baseline under this one: the figures of one numba against the baseline's on the other.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'walker.yaml'
SAMPLE_DT = 0.001


def _worker(seconds: float) -> None:
    """Time the work of the module doc for each line 'round' on stdin; print JSON lines (hashes first)."""
    import math
    import time

    import numba
    import numpy as np

    from walker_dynamics.model import WalkerModel, WalkerParams, integrator
    from walker_dynamics.model.layout import STATE_SIZE

    @numba.njit
    def loop(p, packed, wrenches, dt, out):
        state = packed.copy()
        for k in range(len(wrenches)):
            integrator.step_packed(p, state, wrenches[k], dt, out)
            state[:] = out

    rng = np.random.default_rng(3)
    stream = []
    for n in range(int(round(seconds / SAMPLE_DT))):
        t = n * SAMPLE_DT
        swing, push = 3.0 * math.sin(0.6 * t), 1.6 + 2.0 * math.sin(0.8 * t)
        left = np.array([0.5, push - swing, -20.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
        noise = rng.normal(size=6) * [.3, .3, .5, .02, .02, .01]
        right = np.array([0.0, push + swing, -20.0, 0.0, 0.0, 0.1]) + noise
        stream.append(np.concatenate([left, right]))
    rows = {dt: np.array(stream[::int(round(dt / SAMPLE_DT))]) for dt in (0.001, 0.005)}
    model = WalkerModel(WalkerParams.from_yaml(CONFIG))
    push = np.array([0.0, 4.0, -20.0, 0.0, 0.0, 0.0])
    both = np.concatenate([push, push])
    plan = np.array([both] * 400 + [np.zeros(12)] * 400 + [both * 1.01] * 60)
    state = model.initial_state()
    for _ in range(400):
        state = model.step(state, push, push, 0.005)
    walking = state.packed
    shove_rng = np.random.default_rng(5)
    scale = np.array([300, 120, 150, 20, 20, 10] * 2)
    shoves = np.repeat(shove_rng.uniform(-1.0, 1.0, (int(seconds / 0.2), 12)) * scale, 200, axis=0)

    def path_hash(speed, wrenches, dt, start=None):
        state = (model.initial_state(speed=speed).packed if start is None else start).copy()
        out, digest, steps = np.empty(STATE_SIZE), hashlib.sha256(), 0
        for row in wrenches:
            if integrator.step_packed(model.constants, state, row, dt, out) != integrator.OK:
                break
            state, steps = out.copy(), steps + 1
            digest.update(state.tobytes())
        return f'{steps} steps {digest.hexdigest()[:16]}'

    hashes = {'the stream at 1 ms': path_hash(0.6, rows[0.001], 0.001),
              'the roll-out plan at 5 ms': path_hash(0.0, plan, 0.005, walking),
              'shoves at 1 ms': path_hash(0.6, shoves, 0.001), 'shoves at 5 ms': path_hash(0.6, shoves[::5], 0.005)}
    print(json.dumps({**hashes, 'numba': numba.__version__}), flush=True)
    clock = time.thread_time
    out = np.empty(STATE_SIZE)
    start = model.initial_state(speed=0.6)
    held = [(row[:6].copy(), row[6:].copy()) for row in rows[0.001][:2000]]
    for line in sys.stdin:
        if line.strip() != 'round':
            break
        figures = {}
        for dt, wrenches in rows.items():
            began = clock()
            loop(model.constants, start.packed, wrenches, dt, out)
            name = f'step kernel in a compiled loop, dt = {dt * 1e3:g} ms (µs)'
            figures[name] = (clock() - began) / len(wrenches) * 1e6
        state, began = start, clock()
        for left, right in held:
            state = model.step(state, left, right, 0.001)
        figures['WalkerModel.step from Python, dt = 1 ms (µs)'] = (clock() - began) / len(held) * 1e6
        began = clock()
        loop(model.constants, walking, plan, 0.005, out)
        figures["a prediction's 860 roll-out steps, kernel (ms)"] = (clock() - began) * 1e3
        print(json.dumps(figures), flush=True)


def _start(python: str, tree: Path, cache: Path | None, seconds: float) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(tree), os.environ.get('PYTHONPATH')])))
    if cache is not None:
        env['WALKER_DYNAMICS_CACHE'] = str(cache)
    return subprocess.Popen([python, __file__, '--worker', '--seconds', str(seconds)], env=env, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--baseline', help='git revision whose model is the baseline (required but with --worker)')
    parser.add_argument('--seconds', type=float, default=2.0, help='simulated seconds of the stream')
    parser.add_argument('--repeats', type=int, default=9, help='alternating rounds per figure')
    parser.add_argument('--python', default=sys.executable, help="this tree's interpreter (default: this one)")
    parser.add_argument('--worker', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args.seconds)
        return
    if not args.baseline:
        parser.error('--baseline is required')
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(['git', '-C', str(REPO), 'archive', args.baseline, 'walker_dynamics', 'config'],
                                 check=True, capture_output=True).stdout
        subprocess.run(['tar', '-x', '-C', tmp], input=archive, check=True)
        print('compiling both models (the baseline into a cache of its own) ...', file=sys.stderr, flush=True)
        workers = {'baseline': _start(sys.executable, Path(tmp), Path(tmp) / 'cache', args.seconds),
                   'this tree': _start(args.python, REPO, None, args.seconds)}
        hashes = {name: json.loads(worker.stdout.readline()) for name, worker in workers.items()}
        times: dict[str, dict[str, list[float]]] = {name: {} for name in workers}
        for _ in range(args.repeats):
            for name, worker in workers.items():
                worker.stdin.write('round\n')
                worker.stdin.flush()
                for label, value in json.loads(worker.stdout.readline()).items():
                    times[name].setdefault(label, []).append(value)
        for worker in workers.values():
            worker.stdin.close()
            worker.wait()
    versions = {name: hashes[name].pop('numba') for name in workers}
    print(f'model, baseline {args.baseline} (numba {versions["baseline"]}) vs this tree (numba '
          f'{versions["this tree"]}), thread CPU time, {args.repeats} alternating rounds (the machine may be '
          'shared: compare the ratio)')
    for label in times['this tree']:
        medians = {name: statistics.median(times[name][label]) for name in workers}
        figures = '  '.join(f'{name} min {min(times[name][label]):.3f} median {medians[name]:.3f}' for name in workers)
        print(f'{label}: {figures}  (this tree / baseline: {medians["this tree"] / medians["baseline"]:.2f}x)')
    for label, digest in hashes['this tree'].items():
        same = digest == hashes['baseline'][label]
        print(f'states, {label}: {digest}: ' + ('identical bit for bit' if same else
                                                f'DIFFERENT from the baseline ({hashes["baseline"][label]})'))


if __name__ == '__main__':
    main()
