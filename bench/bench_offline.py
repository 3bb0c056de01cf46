"""Offline speed: bag seconds processed per wall second (× real time), both handles at 1 kHz.

    python bench/bench_offline.py [--seconds 10] [--repeat 3]

Writes a bag of the demo scenario's wrenches at 1 kHz per handle (mcap, in a temporary directory),
then times, in the same run (best of ``--repeat``):
- ``offline``: walker_dynamics.offline.run with the output bag written (the command's work, CSV and
  plots excepted; they are timed separately below);
- ``model steps only``: the WalkerModel.step calls of that run (same wrenches, same dt), nothing else:
  the bound that offline approaches;
- ``runner only``: the same ModelRunner.on_wrench/tick calls as the run, with no bag and no outputs;
- ``shell only``: offline.run with WalkerModel.step replaced by a no-op (the state stays at rest),
  everything else as in ``offline``: what a run would cost with an infinitely fast model;
- ``bag + fast decode``: reading the bag and decoding every wrench with messages.wrench_sample, the
  bound set by the input side; and with rclpy's deserialize_message, for comparison.
Ratios to the model-only bound show what the shell around the model still costs. The issue's target
is ≥ 200× for ``offline``.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402

from walker_dynamics import offline  # noqa: E402
from walker_dynamics.bags import BagReader, BagWriter  # noqa: E402
from walker_dynamics.demo import DEFAULT_PARAMS  # noqa: E402
from walker_dynamics.engine import ModelRunner  # noqa: E402
from walker_dynamics.messages import WRENCH_TOPICS, array_to_wrench, wrench_sample  # noqa: E402
from walker_dynamics.model import WalkerModel  # noqa: E402
from walker_dynamics.scenario import Scenario  # noqa: E402

TARGET = 200.0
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


class RecordingRunner(ModelRunner):
    """A ModelRunner that logs its calls and the model steps they make (for the bounds)."""

    calls: list = []
    steps: list = []

    def on_wrench(self, handle, stamp, wrench, arrival=None):
        RecordingRunner.calls.append(('wrench', handle, stamp, wrench, arrival))
        return super().on_wrench(handle, stamp, wrench, arrival)

    def tick(self, now):
        RecordingRunner.calls.append(('tick', now))
        result = super().tick(now)
        if result.steps:
            RecordingRunner.steps.append((*self.used_wrenches(result.stale), result.steps))
        return result


def record(bag: Path, settings) -> None:
    """One untimed offline run with RecordingRunner in place of ModelRunner."""
    offline.ModelRunner = RecordingRunner
    try:
        offline.run(bag, settings)
    finally:
        offline.ModelRunner = ModelRunner


class NoStepModel(WalkerModel):
    """A model whose step costs nothing: the state stays as it is."""

    def step(self, state, wrench_left, wrench_right, dt):
        return state


def time_offline(bag: Path, out: Path, settings):
    started = time.perf_counter()
    with BagWriter(out, storage='mcap') as writer:
        result = offline.run(bag, settings, output_bag=writer)
    return time.perf_counter() - started, result


def time_shell(bag: Path, out: Path, settings) -> float:
    offline.WalkerModel = NoStepModel
    try:
        return time_offline(bag, out, settings)[0]
    finally:
        offline.WalkerModel = WalkerModel


def time_model_steps(settings) -> float:
    model = WalkerModel(settings.params)
    state = ModelRunner(model, settings.runner).state
    step, dt = model.step, settings.runner.dt
    started = time.perf_counter()
    for left, right, steps in RecordingRunner.steps:
        for _ in range(steps):
            state = step(state, left, right, dt)
    return time.perf_counter() - started


def time_runner(settings) -> float:
    runner = ModelRunner(WalkerModel(settings.params), settings.runner)
    on_wrench, tick = runner.on_wrench, runner.tick
    started = time.perf_counter()
    for call in RecordingRunner.calls:
        if call[0] == 'tick':
            tick(call[1])
        else:
            on_wrench(*call[1:])
    return time.perf_counter() - started


def time_decode(path: Path, decoder) -> float:
    started = time.perf_counter()
    with BagReader(path) as bag:
        for message in bag.messages({topic: WrenchStamped for topic in WRENCH_TOPICS.values()}):
            message.decode(decoder)
    return time.perf_counter() - started


def time_files(result, settings, out: Path) -> tuple[float, float]:
    started = time.perf_counter()
    offline.write_csv(result.table, out / 'model_output.csv')
    csv = time.perf_counter() - started
    from walker_dynamics.plots import plot_all
    started = time.perf_counter()
    plot_all(result.table, settings.params, out, period=settings.runner.period)
    return csv, time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='bag length, s (default 10)')
    parser.add_argument('--repeat', type=int, default=3, help='timed runs, best kept (default 3)')
    args = parser.parse_args()
    settings = offline.load_settings([REPO / 'config' / name for name in DEFAULT_PARAMS])
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bench_bag'
        messages = write_bag(bag, args.seconds)
        record(bag, settings)
        times = {'offline': [], 'model': [], 'runner': [], 'shell': [], 'decode': [], 'rclpy': []}
        for k in range(args.repeat):  # interleaved, so that a load change hits every part alike
            seconds, result = time_offline(bag, Path(tmp) / f'out{k}', settings)
            times['offline'].append(seconds)
            times['model'].append(time_model_steps(settings))
            times['runner'].append(time_runner(settings))
            times['shell'].append(time_shell(bag, Path(tmp) / f'shell{k}', settings))
            times['decode'].append(time_decode(bag, wrench_sample))
            times['rclpy'].append(time_decode(bag, None))
        csv, plots = time_files(result, settings, Path(tmp))
    best = {name: min(values) for name, values in times.items()}
    duration = result.bag_duration
    steps = sum(n for *_, n in RecordingRunner.steps)
    ticks = len(result.table['t'])
    print(f'bag: {duration:.2f} s, {messages} wrench messages (2 handles x 1 kHz), {ticks} ticks at '
          f'{settings.runner.rate_hz:g} Hz x {settings.runner.substeps} substeps; best of {args.repeat}')
    rows = (('offline.run (output bag written)', best['offline']),
            ('model steps only (same inputs, no I/O)', best['model']),
            ('runner only (on_wrench + tick, no I/O)', best['runner']),
            ('shell only (offline.run, no-op model step)', best['shell']),
            ('bag + fast decode only', best['decode']),
            ('bag + rclpy deserialize only', best['rclpy']))
    for label, seconds in rows:
        print(f'  {label:43s} {seconds:7.3f} s wall  {duration / seconds:7.1f}x real time  '
              f'({seconds / best["model"]:5.2f} x model time)')
    print(f'  per model step {1e6 * best["model"] / max(steps, 1):.1f} us; not counted above: CSV '
          f'{csv:.3f} s, plots {plots:.3f} s')
    speed = duration / best['offline']
    print(f'offline speed: {speed:.1f}x real time (target >= {TARGET:g}x: '
          f'{"met" if speed >= TARGET else "not met"}) = {best["model"] / best["offline"]:.0%} of the '
          f'model-only bound {duration / best["model"]:.1f}x; shell-only bound '
          f'{duration / best["shell"]:.1f}x, decode-only bound {duration / best["decode"]:.1f}x')
    return 0


if __name__ == '__main__':
    sys.exit(main())
