"""Where a step's time goes, stage by stage: the step kernel and each of its parts alone, compiled.

Every part runs in one compiled loop over the same states, taken every 20 ms from 10 s of bench_model's
1 kHz stream (a weaving push at walking pace; dt 1 ms, default parameters with load transfer), each
with its own wrenches; a loop computes a part's inputs from the state as ``integrator.advance`` does (the
contact terms, loads, limits and stick candidates at the step's start) and the loop of those inputs
alone is subtracted. Printed: the step as Python calls it (``step_packed``), then ns per call (median of
the repeats), calls per step, ns per step and the share of ``advance`` (the step, measured with its
parts: inlined into the same loop); the "own" rows are what a kernel does besides the parts listed under it (the
difference of the two figures, so it carries both figures' noise).

A part measured alone is inlined into a loop of its own, so its figure is close to, not exactly, what
it costs inside the step (LLVM schedules and spills the whole step at once).

    python bench/bench_step_parts.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_model import CONFIG, wrench_stream  # noqa: E402
from walker_dynamics.model import WalkerModel, WalkerParams, contact_solve, integrator, sticking, terms  # noqa: E402
from walker_dynamics.model.contacts import limits  # noqa: E402
from walker_dynamics.model.layout import DIRECTIONS, STATE_SIZE, STICKING, SUBSTEPS  # noqa: E402
from walker_dynamics.model.linalg import NONE5, columns5, factor4  # noqa: E402

DT = 1e-3
PARTS = ('inputs', 'step', 'advance', 'settle', 'kutta', 'acceleration_at', 'solve_loaded', 'factor4 + columns5',
         'transfer_solve', 'coupled', 'equations', 'loads_at', 'candidates', 'project', 'reversal')
"""What the loop times; 'inputs' is the loop of the inputs alone (subtracted from the others)."""


@numba.njit
def _timed(part, p, states, wrenches, out):
    """Run ``part`` (an index of PARTS) once per state; returns a sum of its results (kept from elimination)."""
    c = terms.constants(p)
    total = 0.0
    for n in range(states.shape[0]):
        s, w = states[n], wrenches[n]
        q, qd = (s[0], s[1], s[2], s[3]), (s[4], s[5], s[6], s[7])
        left, right = (w[0], w[1], w[2], w[3], w[4], w[5]), (w[6], w[7], w[8], w[9], w[10], w[11])
        was_sticking = (s[STICKING] != 0.0, s[STICKING + 1] != 0.0, s[STICKING + 2] != 0.0, s[STICKING + 3] != 0.0,
                        s[STICKING + 4] != 0.0)
        was_direction = (s[DIRECTIONS], s[DIRECTIONS + 1], s[DIRECTIONS + 2], s[DIRECTIONS + 3], s[DIRECTIONS + 4])
        eq = terms.equations(c, q, qd)
        load = terms.loads_at(c, eq.kinematics, left, right)
        limit = limits(c.mu, c.mu_n, load.normal)
        stuck, directions = sticking.candidates(c, was_sticking, was_direction, NONE5, eq.rows, qd, limit)
        total += eq.mass[2][3] + load.normal[0] + limit[0] + directions[2] + (1.0 if stuck[1] else 0.0)
        half = (q[0] + 5e-4 * qd[0], q[1] + 5e-4 * qd[1], q[2] + 5e-4 * qd[2], q[3] + 5e-4 * qd[3])
        if part == 1:
            integrator.step_packed(p, s, w, DT, out)
            total += out[0]
        elif part == 2:
            total += integrator.advance(c, q, qd, was_sticking, was_direction, left, right, DT)[0][0]
        elif part == 3:
            total += sticking.settle(c, eq, load, qd, stuck, directions)[0][0]
        elif part == 4:
            total += integrator.kutta(c, q, qd, qd, left, right, stuck, directions, DT)[0][0]
        elif part == 5:
            total += integrator.acceleration_at(c, half, qd, left, right, stuck, directions)[0][0]
        elif part == 6:
            total += contact_solve.solve_loaded(c, qd, eq, load, stuck, directions)[0][0]
        elif part == 7:
            mass_factor = factor4(eq.mass)
            total += columns5(mass_factor, eq.rows, stuck)[1][2] + mass_factor[9]
        elif part == 8 or part == 9:
            mass_factor = factor4(eq.mass)
            columns = columns5(mass_factor, eq.rows, stuck)
            if part == 8:
                total += contact_solve.transfer_solve(c, eq, mass_factor, columns, load, qd, stuck, directions)[0][0]
            else:
                kx, ky, k0x, k0y = terms.inertia_moments(c, eq.kinematics)
                ux, uy = terms.transfer_columns(c, eq.kinematics)
                rd = eq.rows_dot_qd
                base = (load.normal[0] + ux[0] * k0x + uy[0] * k0y, load.normal[1] + ux[1] * k0x + uy[1] * k0y,
                        load.normal[2] + ux[2] * k0x + uy[2] * k0y)
                total += contact_solve.coupled(c.mu, c.mu_n, c.regularization, eq.rows, eq.coupling,
                                               (-rd[0], -rd[1], -rd[2], -rd[3], -rd[4]),
                                               contact_solve.damped(c, load.handle, qd), mass_factor, columns, stuck,
                                               directions, kx, ky, base, ux, uy, (True, True, True))[0][0]
        elif part == 10:
            total += terms.equations(c, half, qd).mass[2][3]
        elif part == 11:
            total += terms.loads_at(c, terms.com_kinematics(c, half, qd), left, right).normal[0]
        elif part == 12:
            total += sticking.candidates(c, was_sticking, was_direction, NONE5, eq.rows, half, limit)[1][2]
        elif part == 13:
            total += sticking.project(c, eq, stuck, qd)[0]
        elif part == 14:
            total += integrator.reversal(eq, qd, eq, half, stuck, directions)[0]
    return total


def timings(model: WalkerModel, repeats: int) -> tuple[dict[str, float], float]:
    """(ns per call of each part, inputs subtracted; mean substeps per step) over the stream's states."""
    stream = wrench_stream(10.0)
    state, states, wrenches = model.initial_state(speed=0.6), [], []
    for k, (left, right) in enumerate(stream):
        if k % 20 == 0:
            states.append(state.packed.copy())
            wrenches.append(np.concatenate([left, right]))
        state = model.step(state, left, right, DT)
    states, wrenches, out = np.array(states), np.array(wrenches), np.empty(STATE_SIZE)
    substeps = []
    for s, w in zip(states, wrenches):
        integrator.step_packed(model.constants, s, w, DT, out)
        substeps.append(out[SUBSTEPS])
    figures = {}
    for index, name in enumerate(PARTS):
        _timed(index, model.constants, states, wrenches, out)
        runs = []
        for _ in range(repeats):
            started = time.perf_counter()
            _timed(index, model.constants, states, wrenches, out)
            runs.append((time.perf_counter() - started) / len(states) * 1e9)
        figures[name] = statistics.median(runs)
    inputs = figures.pop('inputs')
    return {name: ns - inputs for name, ns in figures.items()}, float(np.mean(substeps))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=7, help='timed runs of each part, median kept (default 7)')
    args = parser.parse_args()
    model = WalkerModel(WalkerParams.from_yaml(CONFIG))
    ns, substeps = timings(model, args.repeats)
    whole = ns['advance']
    derived = {
        'advance: its own': ns['advance'] - ns['settle'] - ns['kutta'] - ns['project'] - ns['reversal']
        - 2 * ns['equations'] - ns['loads_at'] - ns['candidates'],
        'kutta: its own': ns['kutta'] - 2 * ns['acceleration_at'],
        'acceleration_at: its own': ns['acceleration_at'] - ns['equations'] - ns['loads_at'] - ns['solve_loaded'],
        'solve_loaded: its own': ns['solve_loaded'] - ns['factor4 + columns5'] - ns['transfer_solve'],
        'transfer_solve: its own': ns['transfer_solve'] - ns['coupled'],
    }
    rows = [  # (label, ns per call, calls per step of one sub-step)
        ('advance (one step, with the parts below)', whole, 1),
        ('  start terms (equations, loads_at)', ns['equations'] + ns['loads_at'], 1),
        ('  stick candidates', ns['candidates'], 1),
        ('  settle (one loaded solve + break-away)', ns['settle'], 1),
        ('  kutta (two stages)', ns['kutta'], 1),
        ('    a stage: equations', ns['equations'], 2),
        ('    a stage: loads_at', ns['loads_at'], 2),
        ('    a stage: solve_loaded', ns['solve_loaded'], 2),
        ('      factor4 + columns5', ns['factor4 + columns5'], 3),
        ('      transfer_solve', ns['transfer_solve'], 3),
        ('        coupled (3 right-hand sides + 2x2)', ns['coupled'], 3),
        ('        transfer_solve: its own (inertia terms, active set)', derived['transfer_solve: its own'], 3),
        ('      solve_loaded: its own', derived['solve_loaded: its own'], 3),
        ('    a stage: break-away check', derived['acceleration_at: its own'], 2),
        ('    kutta: RK3 arithmetic, error', derived['kutta: its own'], 1),
        ('  end-of-step equations', ns['equations'], 1),
        ('  reversal', ns['reversal'], 1),
        ('  project', ns['project'], 1),
        ('  advance: its own (energy check, sub-step logic)', derived['advance: its own'], 1),
    ]
    print(f'numba {numba.__version__}; {substeps:.3f} sub-steps per step on average; dt {DT * 1e3:g} ms; '
          f'the step as Python and the runner call it (step_packed): {ns["step"]:.1f} ns')
    print(f'{"part":60s} {"ns/call":>8s} {"calls":>6s} {"ns/step":>8s} {"share":>6s}')
    for label, per_call, calls in rows:
        print(f'{label:60s} {per_call:8.1f} {calls:6d} {per_call * calls:8.1f} {100 * per_call * calls / whole:5.1f}%')
    return 0


if __name__ == '__main__':
    sys.exit(main())
