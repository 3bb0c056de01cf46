"""The compiled kernels: the same functions interpreted give the same numbers, the whole-bag loop gives
model_node's ticks one for one, the compiled code is cached where a read-only install can use it and
shared by every copy of the same sources, never stale, and small kernels are inlined into their callers."""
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

from walker_dynamics.bags import BagReader
from walker_dynamics.engine import HANDLES, ModelRunner, RunnerCounters
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.kernels import jit
from walker_dynamics.model import WalkerModel
from walker_dynamics.tools.offline import offline_run, wrench_input

from ros_fixtures import REPO

pytestmark = pytest.mark.usefixtures('compiled_kernels')

SAMPLE = REPO / 'test' / 'data' / 'sample_bag'
PARAMS = [REPO / 'config' / name for name in ('walker.yaml', 'wet_floor.yaml')]
REFERENCE_SECONDS = 11.2
"""Bag seconds of the sample run compared with the interpreted kernels (push-off, walk, turns, the shove)."""

SCENARIO = textwrap.dedent('''
    import sys
    import numpy as np
    from walker_dynamics.bags import BagReader
    from walker_dynamics.engine.loop import run_loop
    from walker_dynamics.kernels import jit
    from walker_dynamics.model import WalkerModel
    from walker_dynamics.tools.offline import offline_run, wrench_input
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
        from walker_dynamics.kernels import jit
        from walker_dynamics.model import frames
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


COPY_PROGRAM = textwrap.dedent('''
    import json
    from walker_dynamics.kernels import jit
    from walker_dynamics.model import frames
    point = frames.odom_from_frame0(1.0, 2.0)
    stats = frames.odom_from_frame0.stats
    print(json.dumps([str(jit.CACHE_DIR), sum(stats.cache_hits.values()), sum(stats.cache_misses.values()),
                      list(point)]))
''')


def run_copy(package: Path, cache: Path) -> list:
    """[cache dir, cache hits, cache misses, odom_from_frame0(1, 2)] of a process importing ``package``."""
    env = {**os.environ, 'PYTHONPATH': str(package), 'WALKER_DYNAMICS_CACHE': str(cache)}
    env.pop('NUMBA_CACHE_DIR', None)
    done = subprocess.run([sys.executable, '-c', COPY_PROGRAM], cwd=package, env=env, capture_output=True,
                          text=True, timeout=600, check=True)
    return json.loads(done.stdout)


@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
def test_every_copy_of_the_same_sources_shares_one_cache_and_a_changed_kernel_is_never_served_stale(tmp_path):
    """Two copies of the package (say a source tree and a pip install) on one cache: the second loads what
    the first compiled. A copy whose kernel changed compiles it anew and runs the change."""
    copies = [tmp_path / name for name in ('tree', 'install', 'changed')]
    for copy in copies:
        shutil.copytree(REPO / 'walker_dynamics', copy / 'walker_dynamics',
                        ignore=shutil.ignore_patterns('__pycache__'))
    frames = copies[2] / 'walker_dynamics' / 'model' / 'frames.py'
    text = frames.read_text(encoding='utf-8')
    assert '    return y0, -x0\n' in text
    frames.write_text(text.replace('    return y0, -x0\n', '    return y0, x0\n'), encoding='utf-8')
    cache = tmp_path / 'cache'
    tree, install, changed = (run_copy(copy, cache) for copy in copies)
    assert tree[1:] == [0, 1, [2.0, -1.0]]               # compiled (a miss), stored
    assert install == [tree[0], 1, 0, [2.0, -1.0]]       # the same folder, loaded (a hit)
    assert changed[0] != tree[0] and changed[1:] == [0, 1, [2.0, 1.0]]   # a folder of its own, compiled


def code_lines(function) -> int:
    return len({line for *_, line in function.__code__.co_lines() if line})


@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
def test_small_kernels_are_compiled_to_be_inlined_into_their_callers_and_large_ones_to_be_called():
    """``jit.INLINE_LINES`` decides numba's ``forceinline`` (its effect on speed: bench/bench_model_ab.py)."""
    from walker_dynamics.model import frames, integrator
    for small in (frames.odom_from_frame0, integrator.step_packed):
        assert code_lines(small.py_func) <= jit.INLINE_LINES and small.targetoptions['forceinline'] is True
    for large in (integrator.step_wrenches, integrator.advance):
        assert code_lines(large.py_func) > jit.INLINE_LINES and large.targetoptions['forceinline'] is False
    assert all(kernel.targetoptions['nogil'] for kernel in (frames.odom_from_frame0, integrator.step_wrenches))
