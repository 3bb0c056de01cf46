"""Start-up of the executables and the cold compile of model_node's kernels, whole processes.

    python bench/bench_startup.py [--repeat 3] [--baseline REF]

Rows: ``model_node --help``; model_node to its first published tick with the kernel cache warm; with
an empty cache (a fresh WALKER_DYNAMICS_CACHE), to its compile announcement and to its first tick;
the build step ``compile_kernels model_node`` on an empty cache and model_node's first tick after it;
``offline`` on the sample bag warm and cold. Then the cold compile of what model_node compiles at
start (its runner's and look-ahead's warm-up) in a fresh process: wall and CPU s, compiled
signatures, and the kernels that cost most (CPU s of their own, signatures) — with ``--baseline
REF`` also for the sources of git REF (e.g. the parent commit), run alternately with this tree's,
so both are measured in the same conditions (the machine may be shared: compare the two, medians).

Needs ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of its own (the probe and the node
meet on the graph). The targets: warm start to the first tick ≤ 2 s; the cold compile of
model_node's kernels ≤ 45 s; the first start after the build step ≤ 10 s.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import rclpy
from nav_msgs.msg import Odometry

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from walker_dynamics.interface.messages import ODOMETRY_TOPIC  # noqa: E402

TARGETS = {'warm': 2.0, 'compile': 45.0, 'after build': 10.0}
ANNOUNCEMENT = 'compiling the kernels of model_node'
PROBE = r'''
import json, sys, time
from numba.core import event
rows, stack = [], []
class Recorder(event.Listener):
    def on_start(self, ev):
        stack.append([time.process_time(), 0.0])
    def on_end(self, ev):
        start, children = stack.pop()
        total = time.process_time() - start
        if stack:
            stack[-1][1] += total
        f = ev.data['dispatcher'].py_func
        rows.append([f.__module__.rsplit('.', 1)[-1] + '.' + f.__qualname__, str(ev.data['args']), total - children])
event.register('numba:compile', Recorder())
from walker_dynamics.can.paths import resolve_config_path
from walker_dynamics.engine import ModelRunner, RunnerConfig
from walker_dynamics.engine.lookahead import BackgroundPredictor, HorizonConfig
from walker_dynamics.model import WalkerModel, WalkerParams
params = WalkerParams.from_yaml(resolve_config_path('walker.yaml'))
wall, cpu = time.perf_counter(), time.process_time()
runner = ModelRunner(WalkerModel(params), RunnerConfig())      # as model_node configures
predictor = BackgroundPredictor(HorizonConfig())
predictor.submit(runner.model.constants, runner.state.packed, (0.0,) * 6, (0.0,) * 6, 0.0)
predictor.forget()
predictor.close()
print(json.dumps({'wall': time.perf_counter() - wall, 'cpu': time.process_time() - cpu, 'rows': rows}))
'''


def first_tick(node, env: dict[str, str], timeout: float = 900.0) -> tuple[float, float]:
    """s from starting model_node (a new process) to its compile announcement (nan: none) and until
    the probe receives its first odometry (nan: none within ``timeout``)."""
    received = []
    subscription = node.create_subscription(Odometry, ODOMETRY_TOPIC, received.append, 10)
    announced = float('nan')
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / 'model_node.log'
        with open(log_path, 'w', encoding='utf-8') as log:
            started = time.perf_counter()
            process = subprocess.Popen([sys.executable, '-m', 'walker_dynamics.nodes.model_node'], env=env,
                                       stdout=log, stderr=subprocess.STDOUT)
        try:
            while not received and time.perf_counter() - started < timeout:
                rclpy.spin_once(node, timeout_sec=0.01)
                if announced != announced and ANNOUNCEMENT in log_path.read_text(encoding='utf-8'):
                    announced = time.perf_counter() - started
            return announced, time.perf_counter() - started if received else float('nan')
        finally:
            process.terminate()
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:   # still compiling: it stops only between kernels
                process.kill()
                process.wait()
            node.destroy_subscription(subscription)


def whole(command: list[str], env: dict[str, str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, env=env, check=True, capture_output=True)
    return time.perf_counter() - started


def cold_compile(source: Path, cache: Path) -> dict:
    """The PROBE's figures with the kernels of ``source`` (a package tree) and an empty ``cache``."""
    env = {**os.environ, 'WALKER_DYNAMICS_CACHE': str(cache), 'PYTHONPATH': str(source)}
    done = subprocess.run([sys.executable, '-c', PROBE], env=env, cwd=source, check=True, capture_output=True,
                          text=True)
    return json.loads(done.stdout.splitlines()[-1])


def breakdown(runs: list[dict], top: int) -> list[str]:
    """The kernels of most CPU s of their own (median over runs), with their signatures."""
    per_run = []
    for run in runs:
        kernels = defaultdict(lambda: [0.0, set()])
        for name, signature, seconds in run['rows']:
            kernels[name][0] += seconds
            kernels[name][1].add(signature)
        per_run.append(kernels)
    names = {name for kernels in per_run for name in kernels}
    cost = {name: statistics.median(k[name][0] if name in k else 0.0 for k in per_run) for name in names}
    lines = []
    for name in sorted(names, key=lambda n: -cost[n])[:top]:
        lines.append(f'    {name:46s} {cost[name]:5.2f} s  {len(per_run[0].get(name, (0, ()))[1])} signature(s)')
    return lines


def compile_rows(label: str, runs: list[dict], top: int) -> list[str]:
    wall = statistics.median(r['wall'] for r in runs)
    cpu = statistics.median(r['cpu'] for r in runs)
    count = statistics.median(len(r['rows']) for r in runs)
    return [f'  {label}: {wall:5.1f} s wall, {cpu:5.1f} s CPU, {count:.0f} signatures compiled '
            f'(median of {len(runs)}); most costly kernels (CPU s of their own):', *breakdown(runs, top)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=3, help='runs of each warm row, best kept (default 3)')
    parser.add_argument('--cold', type=int, default=1, help='runs of each cold row, median kept (default 1)')
    parser.add_argument('--baseline', metavar='REF', help='also the cold compile of git REF (e.g. HEAD~3)')
    parser.add_argument('--top', type=int, default=12, help='kernels listed per breakdown (default 12)')
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node('startup_probe')
    bag = REPO / 'test' / 'data' / 'sample_bag'
    offline = [sys.executable, '-m', 'walker_dynamics.tools.offline.offline', str(bag), '--no-plots', '--quiet',
               '--overwrite']
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        caches = iter(range(10**6))

        def cold() -> dict[str, str]:
            return {**os.environ, 'WALKER_DYNAMICS_CACHE': f'{tmp}/cache{next(caches)}'}

        warm = dict(os.environ)
        whole([*offline, '--out', f'{tmp}/o'], warm)                 # the cache is warm from here on
        helps = [whole([sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--help'], warm)
                 for _ in range(args.repeat)]
        ticks = [first_tick(node, warm)[1] for _ in range(args.repeat)]
        colds = [first_tick(node, cold()) for _ in range(args.cold)]
        builds, after = [], []
        for _ in range(args.cold):
            env = cold()
            builds.append(whole([sys.executable, '-m', 'walker_dynamics.tools.offline.compile_kernels', 'model_node'],
                                env))
            after.append(first_tick(node, env)[1])
        offline_warm = min(whole([*offline, '--out', f'{tmp}/o'], warm) for _ in range(args.repeat))
        offline_cold = statistics.median(whole([*offline, '--out', f'{tmp}/o'], cold()) for _ in range(args.cold))
        lines += [
            'start-up, whole processes (warm: best of runs; cold: median):',
            f'  model_node --help                        {min(helps):6.2f} s',
            f'  model_node to its first tick, warm cache {min(ticks):6.2f} s',
            f'  model_node, empty cache: announcement    {statistics.median(c[0] for c in colds):6.2f} s, '
            f'first tick {statistics.median(c[1] for c in colds):6.1f} s',
            f'  compile_kernels model_node, empty cache  {statistics.median(builds):6.1f} s, then model_node\'s '
            f'first tick {statistics.median(after):5.2f} s',
            f'  offline, sample bag (16 s), no plots     {offline_warm:6.2f} s warm, {offline_cold:6.1f} s cold']
        runs, base_runs = [], []
        base = None
        if args.baseline:
            base = Path(tmp) / 'baseline'
            base.mkdir()
            archive = subprocess.run(['git', '-C', str(REPO), 'archive', args.baseline], check=True,
                                     capture_output=True).stdout
            subprocess.run(['tar', '-x', '-C', str(base)], input=archive, check=True)
        for _ in range(args.cold):           # alternately, so that both see the same load
            if base is not None:
                base_runs.append(cold_compile(base, Path(f'{tmp}/cache{next(caches)}')))
            runs.append(cold_compile(REPO, Path(f'{tmp}/cache{next(caches)}')))
    node.destroy_node()
    rclpy.shutdown()
    print('\n'.join(lines))
    print("cold compile of model_node's kernels (its runner's and look-ahead's warm-up), a fresh process:")
    if base_runs:
        print('\n'.join(compile_rows(f'before ({args.baseline})', base_runs, args.top)))
    print('\n'.join(compile_rows('this tree', runs, args.top)))
    tick, cpu = min(ticks), statistics.median(r['cpu'] for r in runs)
    if base_runs:
        print(f'  this tree / before: {cpu / statistics.median(r["cpu"] for r in base_runs):.2f} of the CPU s')
    for name, value in (('warm', tick), ('compile', statistics.median(r['wall'] for r in runs)),
                        ('after build', statistics.median(after))):
        print(f'target {name} <= {TARGETS[name]:g} s: {value:.2f} s, {"met" if value <= TARGETS[name] else "not met"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
