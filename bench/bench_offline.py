"""Offline speed: bag seconds processed per wall second (× real time), both handles at 1 kHz.

    python bench/bench_offline.py [--seconds 10]

Writes a bag of the demo scenario's wrenches at 1 kHz per handle (mcap, in a temporary directory),
then times, in the same run:
- ``offline``: walker_dynamics.offline.run with the output bag written (the command's work, plots
  excepted);
- ``bag + decode``: reading the bag and deserializing every wrench with rclpy, nothing else;
- ``physics``: the same number of ModelRunner ticks with a held wrench, no bag at all.
The issue's target is ≥ 200× for ``offline``; the two baselines show which part sets the figure.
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

from walker_dynamics.bags import BagReader, BagWriter  # noqa: E402
from walker_dynamics.demo import DEFAULT_PARAMS  # noqa: E402
from walker_dynamics.engine import ModelRunner  # noqa: E402
from walker_dynamics.messages import WRENCH_TOPICS, array_to_wrench  # noqa: E402
from walker_dynamics.model import WalkerModel  # noqa: E402
from walker_dynamics.offline import load_settings, run  # noqa: E402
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


def time_decode(path: Path) -> float:
    started = time.perf_counter()
    with BagReader(path) as bag:
        for message in bag.messages({topic: WrenchStamped for topic in WRENCH_TOPICS.values()}):
            message.decode()
    return time.perf_counter() - started


def time_physics(settings, ticks: int) -> float:
    runner = ModelRunner(WalkerModel(settings.params), settings.runner)
    push = [0.0, 4.0, -20.0, 0.0, 0.0, 0.0]
    runner.on_wrench('left', 0.0, push)
    runner.on_wrench('right', 0.0, push)
    started = time.perf_counter()
    for k in range(ticks + 1):
        runner.tick(k * settings.runner.period)
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='bag length, s (default 10)')
    args = parser.parse_args()
    settings = load_settings([REPO / 'config' / name for name in DEFAULT_PARAMS])
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bench_bag'
        messages = write_bag(bag, args.seconds)
        started = time.perf_counter()
        with BagWriter(Path(tmp) / 'out', storage='mcap') as out:
            result = run(bag, settings, output_bag=out)
        offline = time.perf_counter() - started
        decode = time_decode(bag)
    ticks = len(result.table['t'])
    physics = time_physics(settings, ticks)
    duration = result.bag_duration
    print(f'bag: {duration:.2f} s, {messages} wrench messages (2 handles x 1 kHz), {ticks} ticks at '
          f'{settings.runner.rate_hz:g} Hz x {settings.runner.substeps} substeps')
    for label, seconds in (('offline (full run)', offline), ('bag + decode only', decode),
                           ('physics only', physics)):
        print(f'  {label:20s} {seconds:7.3f} s wall  {duration / seconds:8.1f}x real time')
    print(f'offline speed: {duration / offline:.1f}x real time (target >= {TARGET:g}x: '
          f'{"met" if duration / offline >= TARGET else "not met"}); the physics alone allows '
          f'{duration / physics:.1f}x, reading and decoding the bag alone {duration / decode:.1f}x')
    return 0


if __name__ == '__main__':
    sys.exit(main())
