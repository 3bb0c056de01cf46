"""Offline speed: bag seconds processed per wall second (× real time), both handles at 1 kHz, stage by stage.

    python bench/bench_offline.py [--seconds 10] [--repeat 3]

Writes a bag of the demo scenario's wrenches at 1 kHz per handle (mcap, in a temporary directory),
then times, in the same run (best of ``--repeat``, interleaved):
- ``offline``: walker_dynamics.tools.offline.run with the output bag written, plus the CSV (the command's
  work without plots; the plots are timed separately);
- its stages: reading + decoding the wrenches (``offline.wrench_samples``), the loop kernel
  (``engine.loop.run_loop``: the model steps and the runner's rules), selecting and evaluating the
  published ticks, encoding + writing the output bag, writing the CSV;
- ``per-message path``: the same run through ModelRunner, one Python call per sample and per tick
  (what model_node does live), for comparison;
- start-up: the ``offline`` command as a whole process on a 1 s bag, with the kernel cache warm and
  with an empty cache (a fresh WALKER_DYNAMICS_CACHE), best of 2.
The issue's targets: model steps ≥ 3000× and ``offline`` ≥ 300× real time.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402

from walker_dynamics.tools import offline  # noqa: E402
from walker_dynamics.bags import BagReader, BagWriter  # noqa: E402
from walker_dynamics.tools.demo import DEFAULT_PARAMS  # noqa: E402
from walker_dynamics.engine import HANDLES, ModelRunner  # noqa: E402
from walker_dynamics.engine.loop import run_loop  # noqa: E402
from walker_dynamics.nodes.messages import WRENCH_TOPICS, array_to_wrench  # noqa: E402
from walker_dynamics.model import WalkerModel  # noqa: E402
from walker_dynamics.scenario import Scenario  # noqa: E402

TARGET = 300.0
START_NS = 1_800_000_000_000_000_000


def write_bag(path: Path, seconds: float, rate_hz: float = 1000.0) -> int:
    """The demo scenario's noisy wrenches on both handles at ``rate_hz``; returns the message count."""
    scenario = Scenario.from_yaml(REPO / 'config' / 'scenarios' / 'demo.yaml')
    rng = scenario.rng()
    count = 0
    with BagWriter(path, storage='mcap') as bag:
        for topic in WRENCH_TOPICS.values():
            bag.add_topic(topic, WrenchStamped, qos_profile_sensor_data)
        for i in range(int(seconds * rate_hz)):
            t = i / rate_hz
            left, right = scenario.noisy_wrench_at(t % scenario.duration, rng)
            stamp = START_NS + int(round(t * 1e9))
            for handle, wrench in (('left', left), ('right', right)):
                bag.write(WRENCH_TOPICS[handle], array_to_wrench(wrench, stamp * 1e-9, handle), stamp)
                count += 1
    return count


def time_stages(bag: Path, out: Path, settings) -> dict[str, float]:
    """Wall times of offline.run + CSV and of each of its stages, in one pass."""
    times = {}
    started = time.perf_counter()
    with BagReader(bag, gap_s=settings.runner.input_timeout) as reader:
        samples = offline.wrench_samples(reader)
    times['read + decode'] = time.perf_counter() - started
    mark = time.perf_counter()
    loop = run_loop(WalkerModel(settings.params), settings.runner, *samples)
    times['loop kernel (model + rules)'] = time.perf_counter() - mark
    mark = time.perf_counter()
    ticks = offline.Ticks.of(loop, 0.0)
    table = ticks.table()
    times['published ticks + table'] = time.perf_counter() - mark
    mark = time.perf_counter()
    with BagWriter(out / 'stages', storage='mcap') as writer:
        offline.write_outputs(writer, ticks, settings)
    times['encode + write output bag'] = time.perf_counter() - mark
    mark = time.perf_counter()
    offline.write_csv(table, out / 'stages.csv')
    times['CSV'] = time.perf_counter() - mark
    mark = time.perf_counter()
    with BagWriter(out / 'whole', storage='mcap') as writer:
        result = offline.run(bag, settings, output_bag=writer)
    offline.write_csv(result.table, out / 'whole.csv')
    times['offline (bag + CSV)'] = time.perf_counter() - mark
    return times, result, samples


def time_per_message(samples, settings) -> float:
    """The same run through ModelRunner, one call per sample and per tick, on the bag clock."""
    times, handles, stamps, wrenches = samples
    runner = ModelRunner(WalkerModel(settings.params), settings.runner)
    period_ns = int(round(1e9 / settings.runner.rate_hz))
    started = time.perf_counter()
    clock = int(times[0])
    runner.tick(clock * 1e-9)
    next_fire = (clock // period_ns + 1) * period_ns
    for time_ns, handle, stamp, wrench in zip(times.tolist(), handles.tolist(), stamps.tolist(), wrenches):
        runner.on_wrench(HANDLES[handle], stamp, wrench)
        clock = max(clock, time_ns)
        if clock >= next_fire:
            runner.tick(clock * 1e-9)
            next_fire = (clock // period_ns + 1) * period_ns
    return time.perf_counter() - started


def time_start_up(bag: Path, out: Path, cache: str | None) -> float:
    """Wall time of the whole ``offline`` command (a new process), no plots."""
    env = dict(os.environ)
    if cache is not None:
        env['WALKER_DYNAMICS_CACHE'] = cache
    started = time.perf_counter()
    subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.offline', str(bag), '--out', str(out), '--overwrite',
                    '--no-plots', '--quiet', '--params', *[str(REPO / 'config' / n) for n in DEFAULT_PARAMS]],
                   check=True, capture_output=True, env=env)
    return time.perf_counter() - started


def time_plots(result, settings, out: Path) -> float:
    from walker_dynamics.tools.plots import plot_all
    started = time.perf_counter()
    plot_all(result.table, settings.params, out, period=settings.runner.period)
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='bag length, s (default 10)')
    parser.add_argument('--repeat', type=int, default=3, help='timed runs, best kept (default 3)')
    args = parser.parse_args()
    settings = offline.load_settings([REPO / 'config' / name for name in DEFAULT_PARAMS])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bag, short = tmp / 'bench_bag', tmp / 'short_bag'
        messages = write_bag(bag, args.seconds)
        write_bag(short, 1.0)
        time_stages(bag, tmp, settings)                 # compile or load the kernels first
        best: dict[str, float] = {}
        for k in range(args.repeat):
            (tmp / f'run{k}').mkdir()
            stages, result, samples = time_stages(bag, tmp / f'run{k}', settings)
            stages['per-message path (ModelRunner)'] = time_per_message(samples, settings)
            for name, seconds in stages.items():
                best[name] = min(best.get(name, seconds), seconds)
        plots = time_plots(result, settings, tmp)
        warm = min(time_start_up(short, tmp / 'warm', None) for _ in range(2))
        cold = min(time_start_up(short, tmp / f'cold{k}', str(tmp / f'cache{k}')) for k in range(2))
    duration = result.bag_duration
    steps = int(result.counters.steps)
    print(f'bag: {duration:.2f} s, {messages} wrench messages (2 handles x 1 kHz), {len(result.table["t"])} ticks '
          f'at {settings.runner.rate_hz:g} Hz x {settings.runner.substeps} substeps, {steps} model steps; '
          f'best of {args.repeat}')
    for label, seconds in best.items():
        print(f'  {label:34s} {seconds * 1e3:8.1f} ms  {duration / seconds:8.0f}x real time')
    print(f'  per model step in the loop kernel {1e6 * best["loop kernel (model + rules)"] / max(steps, 1):.2f} us; '
          f'plots (not counted) {plots:.2f} s')
    print(f'  offline command, 1 s bag, whole process: {warm:.2f} s with the kernel cache warm, {cold:.1f} s cold')
    speed = duration / best['offline (bag + CSV)']
    model = duration / best['loop kernel (model + rules)']
    print(f'offline speed: {speed:.0f}x real time (target >= {TARGET:g}x: {"met" if speed >= TARGET else "not met"}); '
          f'model steps {model:.0f}x (target >= 3000x: {"met" if model >= 3000 else "not met"})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
