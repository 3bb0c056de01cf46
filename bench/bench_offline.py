"""Offline speed: bag seconds processed per wall second (× real time), both handles at 1 kHz, stage by stage,
then batches of bags on one and two cores and on a Dask LocalCluster.

    python bench/bench_offline.py [--seconds 10] [--repeat 3] [--bags 40] [--no-batch] [--no-start-up] [--cpu]

Writes a bag of the demo scenario's wrenches at 1 kHz per handle (mcap, in a temporary directory),
then times, in the same run (best of ``--repeat``, interleaved; the garbage collected before each stage,
so that no stage pays for the objects the one before left, e.g. rosbags' Writer's):
- ``offline``: walker_dynamics.tools.offline.offline_run.run with the output bag written (the command's work without
  plots, its default: no CSV), and with the CSV (``--csv``); the plots are timed separately;
- its stages: reading + decoding the wrenches (``wrench_input.wrench_samples``), the loop kernel
  (``engine.loop.run_loop``: the model steps and the runner's rules), selecting and evaluating the
  published ticks, encoding + writing the output bag, writing the CSV;
- ``per-message path``: the same run through ModelRunner, one Python call per sample and per tick
  (what model_node does live), for comparison;
- ``rosbags Writer``: the same output messages written one by one through rosbags' public Writer (what
  the output bag costs without the bulk mcap writer of ``bags.mcap_writer``), for comparison;
- a batch (``tools.offline.batch.run_batch``) of ``--bags`` copies of the bag, no plots: in this process, in
  2 local worker processes (``--jobs 2``) and on a Dask LocalCluster of 2 worker processes (when
  dask.distributed is installed); bags/s and × real time of the median of ``--repeat`` batches, the
  workers warm (their start-up, timed once, is printed apart), with the machine's load average, and
  the serial batch's CPU time per bag (user, system: page faults and file-system calls show there);
- the control: as many pure-Python tasks of a bag's serial time each, serial and on ``--jobs 2``: the
  speed-up two workers can have here at all (cores shared with other work, the CPU's clock with both
  busy, the pool's own cost);
- start-up: the ``offline`` command as a whole process on a 1 s bag, with the kernel cache warm and
  with an empty cache (a fresh WALKER_DYNAMICS_CACHE), best of 2.
The targets: ``offline`` ≥ 300× real time end to end; a batch on 2 cores ≥ 1.7× one process.
"""
import argparse
import gc
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402

from walker_dynamics.bags import BagReader, BagWriter  # noqa: E402
from walker_dynamics.engine import HANDLES, ModelRunner  # noqa: E402
from walker_dynamics.engine.loop import run_loop  # noqa: E402
from walker_dynamics.interface.messages import WRENCH_TOPICS, array_to_wrench  # noqa: E402
from walker_dynamics.model import WalkerModel  # noqa: E402
from walker_dynamics.scenario import Scenario  # noqa: E402
from walker_dynamics.tools.demo.demo import DEFAULT_PARAMS  # noqa: E402
from walker_dynamics.tools.offline import offline_run, output_bag, table_csv, wrench_input  # noqa: E402
from walker_dynamics.tools.offline.ticks import Ticks  # noqa: E402

TARGET = 300.0
PARALLEL_TARGET = 1.7
START_NS = 1_800_000_000_000_000_000
CLOCK = time.perf_counter
"""The clock of the single-bag stages: wall time, or this process's CPU time (``--cpu``, for a shared machine)."""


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
    """Wall times of offline_run.run + CSV and of each of its stages, in one pass."""
    times = {}
    gc.collect()
    started = CLOCK()
    with BagReader(bag, gap_s=settings.runner.input_timeout) as reader:
        samples = wrench_input.wrench_samples(reader)
    times['read + decode'] = CLOCK() - started
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    loop = run_loop(WalkerModel(settings.params), settings.runner, *samples)
    times['loop kernel (model + rules)'] = CLOCK() - mark
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    ticks = Ticks.of(loop, 0.0)
    table = ticks.table()
    times['published ticks + table'] = CLOCK() - mark
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    with BagWriter(out / 'stages', storage='mcap') as writer:
        output_bag.write_outputs(writer, ticks, settings)
    times['encode + write output bag'] = CLOCK() - mark
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    with Recorded() as recorded:
        output_bag.write_outputs(recorded, ticks, settings)
    write_with_rosbags(out / 'rosbags', recorded)
    times['same bag, rosbags Writer (compare)'] = CLOCK() - mark
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    table_csv.write_csv(table, out / 'stages.csv')
    times['CSV'] = CLOCK() - mark
    gc.collect()                  # the garbage of the stage before is not this stage's work
    mark = CLOCK()
    with BagWriter(out / 'whole', storage='mcap') as writer:
        result = offline_run.run(bag, settings, output_bag=writer)
    times['offline (default: bag, no CSV)'] = CLOCK() - mark
    table_csv.write_csv(result.table, out / 'whole.csv')
    times['offline --csv (bag + CSV)'] = CLOCK() - mark
    return times, result, samples


class Recorded:
    """A stand-in output bag that keeps what write_outputs writes (topic → class, QoS; the messages)."""

    def __init__(self):
        self.topics, self.messages = {}, ([], [], [])

    def add_topic(self, topic, msg_type, qos=None):
        self.topics[topic] = (msg_type, qos)

    def write_raw(self, raw):
        topics = [raw.topics[c] for c in raw.connection.tolist()]
        for column, values in zip(self.messages, (topics, raw.time_ns.tolist(),
                                                  [raw.data(i) for i in range(len(raw.connection))])):
            column.extend(values)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


def write_with_rosbags(path: Path, recorded: Recorded) -> None:
    """The recorded messages through rosbags' public Writer, one ``write`` call each."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from walker_dynamics.bags.message_types import type_name, typestore
    from walker_dynamics.bags.qos import qos_to_rosbags
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, type_name(msg_type), typestore=typestore(),
                                                    offered_qos_profiles=[qos_to_rosbags(qos)] if qos else [])
                       for topic, (msg_type, qos) in recorded.topics.items()}
        for topic, time_ns, data in zip(*recorded.messages):
            writer.write(connections[topic], time_ns, data)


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
    subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.offline.offline', str(bag), '--out', str(out),
                    '--overwrite', '--no-plots', '--quiet', '--params',
                    *[str(REPO / 'config' / n) for n in DEFAULT_PARAMS]],
                   check=True, capture_output=True, env=env)
    return time.perf_counter() - started


def time_plots(result, settings, out: Path) -> float:
    from walker_dynamics.tools.offline.plots import plot_all
    started = time.perf_counter()
    plot_all(result.table, settings.params, out, period=settings.runner.period)
    return time.perf_counter() - started


def time_batches(bag: Path, tmp: Path, settings, count: int, repeat: int) -> dict[str, tuple[float, float]]:
    """(median s of a batch of ``count`` copies of ``bag``, worker start-up s) serial, --jobs 2 and on Dask."""
    from walker_dynamics.tools.offline import backends, batch
    archive = tmp / 'archive'
    for k in range(count):
        shutil.copytree(bag, archive / f'walker{k % 4}' / f'walk{k:03d}')
    jobs = batch.find_bags([archive])
    options = batch.BatchOptions(settings, str(tmp / 'batch'), plots=False, overwrite=True)   # one pool per options

    def one(runner) -> float:
        started = time.perf_counter()
        rows = batch.run_batch(jobs, options, runner)
        assert not any(row.failed for row in rows), [row.error for row in rows if row.failed]
        return time.perf_counter() - started

    def cpu() -> tuple[float, float]:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime, usage.ru_stime

    out = {}
    backends_of = [('serial (one process)', lambda: backends.SerialBackend()),
                   ('--jobs 2 (local processes)', lambda: backends.LocalBackend(2))]
    cluster = None
    try:
        import distributed
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                           silence_logs=40)
        backends_of.append(('Dask LocalCluster, 2 workers', lambda: backends.DaskBackend(cluster.scheduler_address)))
    except ImportError:
        print('  (dask.distributed not installed: no Dask batch)')
    try:
        for label, make in backends_of:
            with make() as runner:
                first = one(runner)                       # starts the workers, loads the kernels
                before = cpu()
                times = [one(runner) for _ in range(repeat)]
                used = [(b - a) / (repeat * count) for a, b in zip(before, cpu())]
            out[label] = (statistics.median(times), first - statistics.median(times))
            if label.startswith('serial'):
                out['cpu per bag'] = used
    finally:
        if cluster is not None:
            cluster.close()
    return out


def cpu_task(iterations: int) -> int:
    """A task of pure Python arithmetic (no I/O, no numpy): the control of the batch figures."""
    total = 0
    for k in range(iterations):
        total += k & 7
    return total


def time_control(count: int, repeat: int, task_s: float) -> float:
    """× serial of ``count`` CPU-only tasks of about ``task_s`` s each on ``--jobs 2`` (the same local
    backend as the batch): what this machine and the pool allow two workers, whatever the bags cost."""
    from walker_dynamics.tools.offline import backends
    started = time.perf_counter()
    cpu_task(100_000)
    iterations = int(100_000 * task_s / max(time.perf_counter() - started, 1e-9))

    def batch(runner) -> float:
        started = time.perf_counter()
        list(runner.map(cpu_task, [iterations] * count))
        return time.perf_counter() - started

    with backends.SerialBackend() as serial, backends.LocalBackend(2) as local:
        batch(local)                                          # starts the workers
        times = [(batch(serial), batch(local)) for _ in range(repeat)]
    return statistics.median(one for one, _ in times) / statistics.median(two for _, two in times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='bag length, s (default 10)')
    parser.add_argument('--repeat', type=int, default=3, help='timed runs, best kept (default 3)')
    parser.add_argument('--bags', type=int, default=40,
                        help='bags in a batch (default 40: 20 now last 0.65 s serially, too short for a stable median)')
    parser.add_argument('--no-batch', action='store_true', help='single-bag figures only')
    parser.add_argument('--no-start-up', action='store_true', help='skip the whole-process start-up figures')
    parser.add_argument('--cpu', action='store_true',
                        help="single-bag stages in this process's CPU time (a shared machine), not wall time")
    args = parser.parse_args()
    global CLOCK
    CLOCK = time.process_time if args.cpu else time.perf_counter
    settings = offline_run.load_settings([REPO / 'config' / name for name in DEFAULT_PARAMS])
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
        if not args.no_start_up:
            warm = min(time_start_up(short, tmp / 'warm', None) for _ in range(2))
            cold = min(time_start_up(short, tmp / f'cold{k}', str(tmp / f'cache{k}')) for k in range(2))
        batches = {} if args.no_batch else time_batches(bag, tmp, settings, args.bags, args.repeat)
        if batches:
            per_bag = batches['serial (one process)'][0] / args.bags
            control = time_control(args.bags, args.repeat, per_bag)
    duration = result.bag_duration
    steps = int(result.counters.steps)
    print(f'bag: {duration:.2f} s, {messages} wrench messages (2 handles x 1 kHz), {len(result.table["t"])} ticks '
          f'at {settings.runner.rate_hz:g} Hz x {settings.runner.substeps} substeps, {steps} model steps; '
          f'best of {args.repeat}, {"CPU" if args.cpu else "wall"} time')
    for label, seconds in best.items():
        print(f'  {label:34s} {seconds * 1e3:8.1f} ms  {duration / seconds:8.0f}x real time')
    print(f'  per model step in the loop kernel {1e6 * best["loop kernel (model + rules)"] / max(steps, 1):.2f} us; '
          f'plots (not counted) {plots:.2f} s')
    if not args.no_start_up:
        print(f'  offline command, 1 s bag, whole process: {warm:.2f} s with the kernel cache warm, {cold:.1f} s cold')
    speed = duration / best['offline (default: bag, no CSV)']
    model = duration / best['loop kernel (model + rules)']
    print(f'offline speed: {speed:.0f}x real time (target >= {TARGET:g}x: {"met" if speed >= TARGET else "not met"}), '
          f'{duration / best["offline --csv (bag + CSV)"]:.0f}x with --csv; model steps {model:.0f}x')
    if batches:
        print(f'batch of {args.bags} bags of {duration:.1f} s, no plots, median of {args.repeat} '
              f'(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores):')
        serial = batches['serial (one process)'][0]
        user, system = batches.pop('cpu per bag')
        print(f'  serial, CPU time per bag in this process: {1e3 * user:.1f} ms user, {1e3 * system:.1f} ms system')
        for label, (seconds, start_up) in batches.items():
            print(f'  {label:30s} {seconds:6.2f} s  {args.bags / seconds:6.1f} bags/s  '
                  f'{args.bags * duration / seconds:6.0f}x real time  {serial / seconds:4.2f}x serial  '
                  f'(worker start-up {max(start_up, 0.0):.1f} s)')
        parallel = serial / batches['--jobs 2 (local processes)'][0]
        print(f'  control: {args.bags} pure-Python tasks of {1e3 * per_bag:.0f} ms each, --jobs 2: '
              f'{control:4.2f}x serial (the ceiling this machine and the pool give two workers)')
        print(f'--jobs 2: {parallel:.2f}x one process (target >= {PARALLEL_TARGET}x: '
              f'{"met" if parallel >= PARALLEL_TARGET else "not met"}; {parallel / control:.2f} of the control)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
