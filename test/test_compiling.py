"""The kernels' build step (``compile_kernels``, run by the set-up and by colcon build) and the
announcement of a compile: an installed model_node with an empty kernel cache says at once that it
compiles (before any kernel is compiled: numba's NUMBA_DEBUG_CACHE lines come after it), where the
cache is and how long it takes; after ``compile_kernels`` it compiles nothing; ``--help`` never compiles.
How fast the announcement comes is bench/bench_startup.py's figure, not a test's."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ros_fixtures import colcon_install  # noqa: F401 (fixture)
from walker_dynamics import processes
from walker_dynamics.kernels import jit

pytestmark = [pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)'),
              pytest.mark.usefixtures('compiled_kernels')]
ANNOUNCEMENT = 'compiling the kernels of model_node: about'


def empty_home(colcon_install, tmp_path: Path) -> dict[str, str]:  # noqa: F811
    """The installed package's environment with an empty HOME and an empty kernel cache."""
    (tmp_path / 'home').mkdir()
    return {**colcon_install.env, 'HOME': str(tmp_path / 'home'), 'WALKER_DYNAMICS_CACHE': str(tmp_path / 'cache'),
            'PYTHONUNBUFFERED': '1', 'NUMBA_DEBUG_CACHE': '1'}


def compiled_files(cache: Path) -> list[Path]:
    return [p for p in cache.rglob('*') if p.suffix in ('.nbi', '.nbc')] if cache.exists() else []


def output_until(process: subprocess.Popen, *markers: str) -> list[str]:
    """The lines ``process`` writes up to the first holding one of ``markers`` (all if none does)."""
    lines = []
    for line in process.stdout:
        lines.append(line.rstrip('\n'))
        if any(marker in line for marker in markers):
            break
    return lines


def test_model_node_help_compiles_nothing(colcon_install, tmp_path):  # noqa: F811
    env = empty_home(colcon_install, tmp_path)
    done = subprocess.run([str(colcon_install.executable('model_node')), '--help'], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and 'compiling' not in done.stdout + done.stderr
    assert compiled_files(tmp_path / 'cache') == []


@pytest.mark.ros
def test_an_installed_model_node_with_an_empty_cache_announces_the_compile_before_compiling(
        colcon_install, tmp_path):  # noqa: F811
    env = empty_home(colcon_install, tmp_path)
    node = processes.start([str(colcon_install.executable('model_node'))], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        lines = output_until(node, ANNOUNCEMENT, 'running at')   # a node that says nothing ticks at last
    finally:
        node.kill()
        node.communicate()
    assert lines and ANNOUNCEMENT in lines[-1], '\n'.join(lines)
    assert not any(line.startswith('[cache]') for line in lines[:-1]), 'a kernel was compiled before it said so'
    assert str(tmp_path / 'cache') in lines[-1] and '`compile_kernels`' in lines[-1]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(1200)   # a cold compile: ~1 min on an idle 2-core machine, far more on a shared one
def test_after_compile_kernels_the_installed_model_node_starts_without_compiling(
        colcon_install, tmp_path):  # noqa: F811
    env = empty_home(colcon_install, tmp_path)
    built = subprocess.run([str(colcon_install.executable('compile_kernels')), 'model_node'], env=env,
                           capture_output=True, text=True, timeout=1100)
    assert built.returncode == 0, built.stdout + built.stderr
    assert 'compiled the kernels of model_node' in built.stderr and str(tmp_path / 'cache') in built.stderr
    assert compiled_files(tmp_path / 'cache')
    node = processes.start([str(colcon_install.executable('model_node'))], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        lines = output_until(node, 'running at')
    finally:
        processes.stop(node)
        node.communicate()
    assert 'running at' in lines[-1], '\n'.join(lines)
    assert not [line for line in lines if 'compiling the kernels' in line or 'saved to' in line], '\n'.join(lines)
    assert any(line.startswith('[cache] data loaded from') for line in lines)   # it loaded them instead


def test_a_bad_target_is_one_line_naming_it_and_exit_2():
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.offline.compile_kernels', 'model_nod'],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "'model_nod'" in done.stderr and 'Traceback' not in done.stderr


def test_a_batch_compiles_once_in_its_own_process_and_not_again_once_marked_ready(tmp_path, monkeypatch):
    """offline's batch path: before its workers start, it compiles (announced) in its own process unless
    the kernels of these sources were marked ready; compile_kernels always compiles (or loads) anew."""
    from walker_dynamics.tools.offline import compile_kernels

    runs, said = [], []
    monkeypatch.setattr(jit, 'CACHE_DIR', tmp_path / 'kernels-x')
    monkeypatch.setitem(compile_kernels.KERNELS, 'offline', lambda: runs.append('offline'))
    compile_kernels.ensure('offline', said.append)
    assert runs == ['offline'] and compile_kernels.ready_mark('offline').is_file()
    compile_kernels.ensure('offline', said.append)
    assert runs == ['offline']                              # marked ready: nothing to do
    assert compile_kernels.main(['offline']) == 0
    assert runs == ['offline', 'offline']


def test_a_partial_compile_leaves_the_full_compiles_estimate(tmp_path, monkeypatch):
    """Fault: a run that compiled two signatures into a full cache recorded them (0.2 s, 2), and the next full
    compile of model_node (~40 s, ~200 signatures) announced "about 0 s" and counted "37/~2 signatures". The
    first compile with new kernel sources, or a fuller one, is the estimate; a partial one is not. The record
    keeps the [s, signatures] an earlier version of the package, sharing the file, reads (one that unpacked
    a third value failed there with ValueError)."""
    import json

    import numba
    from walker_dynamics import compiling
    monkeypatch.setattr(compiling, 'RECORD', tmp_path / 'compile-times.json')

    def compile_some(count: int) -> None:
        with compiling.announced('model_node', lambda line: None):
            for k in range(count):
                numba.njit(lambda x, k=k: x + k)(1.0)       # a new function: numba compiles it
    compile_some(3)
    assert compiling.expected('model_node')[1] == 3
    seconds, count = json.loads(compiling.RECORD.read_text())['model_node']   # as an earlier version reads it
    assert count == 3 and seconds >= 0.0
    compile_some(1)
    assert compiling.expected('model_node')[1] == 3         # a signature added to the same kernels' cache
    monkeypatch.setattr(jit, 'CACHE_DIR', tmp_path / 'kernels-of-other-sources')
    compile_some(1)
    assert compiling.expected('model_node')[1] == 1         # new kernel sources: a new, empty cache
