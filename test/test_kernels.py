"""The compiled kernels: the same functions interpreted give the same numbers, the whole-bag loop gives
model_node's ticks one for one, the compiled code is cached where a read-only install can use it, and
a kernel that kernels call is compiled as a twin without machine code of its own."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from walker_dynamics.tools import offline_run, wrench_input
from walker_dynamics.bags import BagReader
from walker_dynamics.engine import HANDLES, ModelRunner, RunnerCounters
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.model import WalkerModel, jit

from ros_fixtures import REPO

pytestmark = pytest.mark.usefixtures('compiled_kernels')

SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
PARAMS = [REPO / 'config' / name for name in ('walker.yaml', 'wet_floor.yaml')]
REFERENCE_SECONDS = 11.2
"""Bag seconds of the sample run compared with the interpreted kernels (push-off, walk, turns, the shove)."""

SCENARIO = textwrap.dedent('''
    import sys
    import numpy as np
    from walker_dynamics.tools import offline_run, wrench_input
    from walker_dynamics.bags import BagReader
    from walker_dynamics.engine.loop import run_loop
    from walker_dynamics.model import WalkerModel, jit
    settings = offline_run.load_settings(sys.argv[2:])
    with BagReader(sys.argv[1]) as reader:
        times, handles, stamps, wrenches = wrench_input.wrench_samples(reader)
    keep = times <= times[0] + int({seconds} * 1e9)
    loop = run_loop(WalkerModel(settings.params), settings.runner, times[keep], handles[keep], stamps[keep],
                    wrenches[keep])
    sys.stdout.buffer.write(np.ascontiguousarray(loop.states).tobytes())
    print(jit.COMPILED, file=sys.stderr)
''').format(seconds=REFERENCE_SECONDS)


@pytest.fixture(scope='module')
def settings():
    return offline_run.load_settings(PARAMS)


@pytest.fixture(scope='module')
def samples():
    with BagReader(SAMPLE) as reader:
        return wrench_input.wrench_samples(reader)


def run_scenario(env: dict[str, str]) -> tuple[np.ndarray, str]:
    done = subprocess.run([sys.executable, '-c', SCENARIO, str(SAMPLE), *map(str, PARAMS)], cwd=REPO,
                          env={**os.environ, **env}, capture_output=True, timeout=600, check=True)
    return np.frombuffer(done.stdout).reshape(-1, 27), done.stderr.decode().strip().splitlines()[-1]


@pytest.mark.slow
def test_compiled_and_interpreted_kernels_agree_on_the_sample_bag():
    """NUMBA_DISABLE_JIT=1 runs the very same Python: the states of every tick agree to 1e-12 (the
    compiled code does the same IEEE operations in the same order; only libm calls could differ)."""
    compiled, was_compiled = run_scenario({})
    interpreted, was_interpreted = run_scenario({'NUMBA_DISABLE_JIT': '1'})
    assert (was_compiled, was_interpreted) == ('True', 'False')
    assert len(compiled) == len(interpreted) > 1000
    assert np.max(np.abs(compiled - interpreted)) <= 1e-12
    assert np.max(compiled[:, 26]) > 1                     # the run includes steps that split themselves


def test_the_loop_kernel_gives_model_nodes_ticks_one_for_one(settings, samples):
    """The whole-bag loop and ModelRunner (one call per sample and tick, as model_node makes them on
    the bag's clock) give bit-identical states, stamps, flags and counters at every tick."""
    times, handles, stamps, wrenches = samples
    loop = run_loop(WalkerModel(settings.params), settings.runner, times, handles, stamps, wrenches)
    runner = ModelRunner(WalkerModel(settings.params), settings.runner)
    period_ns = int(round(1e9 / settings.runner.rate_hz))
    clock = int(times[0])
    results = runner.tick(clock * 1e-9)
    next_fire = (clock // period_ns + 1) * period_ns
    for time_ns, handle, stamp, wrench in zip(times.tolist(), handles.tolist(), stamps.tolist(), wrenches):
        if handle >= 0:
            runner.on_wrench(HANDLES[handle], stamp, wrench)
        clock = max(clock, time_ns)
        if clock >= next_fire:
            results += runner.tick(clock * 1e-9)
            next_fire = (clock // period_ns + 1) * period_ns
    assert len(results) == len(loop) > 3000
    np.testing.assert_array_equal(np.array([r.state.packed for r in results]), loop.states)
    np.testing.assert_array_equal([r.stamp for r in results], loop.info[:, 0])
    np.testing.assert_array_equal([r.steps for r in results], loop.info[:, 1])
    np.testing.assert_array_equal([r.stale for r in results], loop.info[:, 2:4].astype(bool))
    np.testing.assert_array_equal([(*r.used[0], *r.used[1]) for r in results], loop.used)
    assert results[-1].counters == RunnerCounters.of(loop.counts[-1])


def test_a_read_only_install_caches_its_kernels_per_user(tmp_path):
    """A copy of the package in a read-only directory compiles into $XDG_CACHE_HOME, once: a second
    process loads every kernel it calls from there."""
    install = tmp_path / 'site'
    shutil.copytree(REPO / 'walker_dynamics', install / 'walker_dynamics',
                    ignore=shutil.ignore_patterns('__pycache__'))
    for path in [install, *install.rglob('*')]:
        path.chmod(0o555 if path.is_dir() else 0o444)
    cache = tmp_path / 'cache'
    program = textwrap.dedent('''
        import numpy as np
        from walker_dynamics.model import frames, jit
        frames.odometry_from_state(np.zeros(4), np.ones(4))    # a small kernel: the cache rule is the same
        stats = frames.odometry_from_state.stats
        print(jit.CACHE_DIR, sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
    ''')
    env = {**os.environ, 'PYTHONPATH': str(install), 'XDG_CACHE_HOME': str(cache)}
    env.pop('NUMBA_CACHE_DIR', None)
    env.pop('WALKER_DYNAMICS_CACHE', None)
    try:
        runs = [subprocess.run([sys.executable, '-c', program], cwd=tmp_path, env=env, capture_output=True,
                               text=True, timeout=600, check=True).stdout.split() for _ in range(2)]
    finally:
        for path in [install, *install.rglob('*')]:
            path.chmod(0o755)
    assert Path(runs[0][0]).parent == cache / 'walker_dynamics'
    assert runs[0][1:] == ['0', '1']                    # first process: compiled (a miss), and stored
    assert runs[1][1:] == ['1', '0']                    # second process: loaded from the cache
    assert not list(install.rglob('*.nbi'))               # nothing written next to the read-only sources
    assert jit.CACHE_DIR.name.startswith('kernels-')


@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
def test_the_callees_in_an_emitted_kernel_are_internal_to_it_under_names_of_its_own(tmp_path):
    """Compiled in a fresh cache and loaded from it again: the standalone step (``WalkerModel.step``'s)
    and the cold ``rules.reset`` both keep copies of the contact solve out of line; each such copy is
    internal, and no name is defined by both. (With shared names, MCJIT resolved a name to the first
    module loaded that defined it, internal or not: a kernel called another's copy, whose arguments
    LLVM had changed, and crashed.)"""
    program = textwrap.dedent('''
        import json
        import numpy as np
        from walker_dynamics.engine import ModelRunner, RunnerConfig, rules
        from walker_dynamics.model import WalkerModel, WalkerParams, integrator, jit
        from walker_dynamics.can.paths import resolve_config_path
        model = WalkerModel(WalkerParams.from_yaml(resolve_config_path('walker.yaml')))
        state = model.step(model.initial_state(speed=0.5), np.ones(6), np.ones(6), 0.005)
        ModelRunner(model, RunnerConfig())                                       # its reset
        marker = f'{len(jit.IN_KERNELS) - 1}{jit.IN_KERNELS[1:]}'                # numba's spelling of it
        names = []
        for kernel in (integrator.step_wrenches.twin, rules.reset):
            library = next(iter(kernel.overloads.values())).library
            module = library._shared_module or library._final_module
            copies = [f for f in module.functions if not f.is_declaration and marker in f.name]
            names.append([(f.name, f.linkage.name) for f in copies])
        print(json.dumps([names, state.packed.tolist()]))
    ''')
    env = {**os.environ, 'WALKER_DYNAMICS_CACHE': str(tmp_path / 'cache')}
    env.pop('NUMBA_CACHE_DIR', None)
    runs = [json.loads(subprocess.run([sys.executable, '-c', program], cwd=tmp_path, env=env, capture_output=True,
                                      text=True, timeout=600, check=True).stdout) for _ in ('compiled', 'cached')]
    for names, after in runs:
        assert names[0] and names[1] and all(linkage == 'internal' for pairs in names for _, linkage in pairs)
        assert not {name for name, _ in names[0]} & {name for name, _ in names[1]}
        assert after == runs[0][1]


def test_a_kernel_that_kernels_call_is_a_twin_without_machine_code_and_cached_apart(tmp_path):
    """``rules._hold`` calls ``frames.rotate_into``: the twin compiled for it has no Python wrapper and
    no machine code of its own (its code is in ``_hold``'s); Python's ``rotate_into``, first called in
    a second process on the same cache, is a compile of its own (not the twin's entry, which has no
    entry point) and rotates as the interpreted kernel does."""
    program = textwrap.dedent('''
        import json, sys
        import numpy as np
        from walker_dynamics.engine import layout, rules
        from walker_dynamics.model import frames
        rotation = np.array([0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0] * 2)
        wrench = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        out = np.zeros(12)
        if sys.argv[1] == 'kernel':
            settings = np.zeros(layout.SETTINGS_SIZE)
            settings[layout.MOUNTING:layout.MOUNTING + 2 * layout.ROTATION_SIZE] = rotation
            rules._hold(settings, out, 0, 1.0, wrench)
            twin, caller = (next(iter(d.overloads.values())).library for d in (frames.rotate_into.twin, rules._hold))
            print(json.dumps([out[:6].tolist(), len(frames.rotate_into.overloads), twin.link_only,
                              [twin._compiled, caller._compiled]]))          # made into machine code
        else:
            frames.rotate_into(rotation, 9, wrench, out, 0)
            print(json.dumps([out[:6].tolist(), sum(frames.rotate_into.stats.cache_misses.values())]))
    ''')
    env = {**os.environ, 'WALKER_DYNAMICS_CACHE': str(tmp_path / 'cache')}
    env.pop('NUMBA_CACHE_DIR', None)
    runs = [json.loads(subprocess.run([sys.executable, '-c', program, how], cwd=tmp_path, env=env, capture_output=True,
                                      text=True, timeout=600, check=True).stdout) for how in ('kernel', 'python')]
    expected = [-2.0, 1.0, 3.0, -5.0, 4.0, 6.0]          # R·f, R·t with R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    assert runs[0] == [expected, 0, True, [False, True]]  # only the twin compiled: linked into _hold, not emitted
    assert runs[1] == [expected, 1]                      # Python's own compile, correct


@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
def test_a_standalone_kernel_is_emitted_once_and_called_by_symbol_also_from_the_cache(tmp_path):
    """``integrator.step_wrenches`` is standalone: its twin is machine code of its own, which
    ``rules.period`` calls by symbol (its library lists it and only declares the function) instead of
    optimising a copy of the step; a second process on the same cache loads both without compiling
    (the step first, so that period's code links to it) and steps the walker bit for bit as the first,
    and as the interpreted kernels to 1e-12 (libm). No emitted library leaves a callee's copy weak:
    the JIT bound the step's to the cold ``rules.reset``'s unoptimised ones (the step 2× slower)."""
    program = textwrap.dedent('''
        import json, sys
        from walker_dynamics.can.paths import resolve_config_path
        from walker_dynamics.engine import ModelRunner, RunnerConfig, rules
        from walker_dynamics.model import WalkerModel, WalkerParams, integrator, jit
        runner = ModelRunner(WalkerModel(WalkerParams.from_yaml(resolve_config_path('walker.yaml'))), RunnerConfig())
        for k in range(100):                              # 0.5 s of a push on both handles
            for handle in ('left', 'right'):
                runner.on_wrench(handle, 0.005 * k, (0.0, 40.0, -30.0, 0.0, 0.0, 0.0))
            runner.tick(0.005 * k + 0.02)
        facts = []
        if jit.COMPILED:
            step, period = (next(iter(d.overloads.values())) for d in (integrator.step_wrenches.twin, rules.period))
            facts = [step.library.standalone, [c is step.library for c in period.library.calls]] + [
                [sum(getattr(d.stats, n).values()) for d in (integrator.step_wrenches.twin, rules.period)]
                for n in ('cache_misses', 'cache_hits')]
            if sys.argv[1] == 'first':       # made into machine code; period's code only declares it
                facts += [step.library._compiled,
                          period.library._final_module.get_function(step.fndesc.mangled_name).is_declaration]
                reset = next(iter(rules.reset.overloads.values()))    # cold, compiled first (the runner's start)
                facts.append(sorted({f.linkage.name for c in (step, period, reset)   # no symbol the JIT could bind
                                     for f in c.library._final_module.functions if not f.is_declaration}))
        print(json.dumps([runner.state.packed.tolist(), facts]))
    ''')
    env = {**os.environ, 'WALKER_DYNAMICS_CACHE': str(tmp_path / 'cache')}
    env.pop('NUMBA_CACHE_DIR', None)

    def run(how: str, extra: dict) -> list:
        return json.loads(subprocess.run([sys.executable, '-c', program, how], cwd=tmp_path, env={**env, **extra},
                                         capture_output=True, text=True, timeout=600, check=True).stdout)
    first, second, interpreted = run('first', {}), run('second', {}), run('interpreted', {'NUMBA_DISABLE_JIT': '1'})
    assert first[1] == [True, [True], [1, 1], [0, 0], True, True,   # compiled once each
                        ['external', 'internal']]                  # to another library's copy: no weak ones
    assert second[1] == [True, [True], [0, 0], [1, 1]]              # both loaded from the cache
    assert second[0] == first[0]
    assert np.max(np.abs(np.array(first[0]) - interpreted[0])) <= 1e-12
    assert np.hypot(first[0][0], first[0][1]) > 0.01           # it moved (m)
