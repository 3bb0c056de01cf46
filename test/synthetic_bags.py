"""synthetic_bags: bags for identification from known parameters, for the tests and ``bench/bench_identify.py``:
a scenario's noisy handle wrenches and the odometry of the model they drive, with Gaussian noise."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from walker_dynamics.bags import BagWriter
from walker_dynamics.bags.cdr import WRENCH_FIELDS, WRENCH_STAMPED
from walker_dynamics.bags.cdr_layout import message_layout
from walker_dynamics.engine import HANDLES, RunnerConfig
from walker_dynamics.engine.loop import run_loop
from walker_dynamics.interface.message_definitions import rclpy_definitions
from walker_dynamics.interface.messages import STAMP, WRENCH_TOPICS, OutputConfig, TickEncoder
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.model.frames import TICK_VALUES, yaw_quaternion
from walker_dynamics.scenario import Scenario
from walker_dynamics.tools.offline.ticks import Ticks


@dataclass(frozen=True)
class TruthNoise:
    """Gaussian noise of a synthetic truth: position (m), yaw (rad), speeds (m/s and rad/s)."""

    position: float = 0.002
    yaw: float = 0.005
    speed: float = 0.01


def scenario_samples(scenario: Scenario, start_s: float = 1000.0) -> tuple[np.ndarray, ...]:
    """A scenario's noisy handle wrenches (``noisy_wrench_at`` at its rate) as ``run_loop``'s arrays:
    receive time (ns), handle, header stamp (s), wrench; both handles sampled at the same instants."""
    rng = scenario.rng()
    times = np.arange(0.0, scenario.duration, 1.0 / scenario.rate_hz)
    wrenches = np.array([w for t in times for w in scenario.noisy_wrench_at(t, rng)]).reshape(2 * len(times), 6)
    stamps = np.repeat(start_s + times, 2)
    return np.rint(stamps * 1e9).astype(np.int64), np.tile([0, 1], len(times)), stamps, wrenches


def write_synthetic_bag(path: str | Path, samples: tuple[np.ndarray, ...], params: WalkerParams,
                        runner: RunnerConfig, *, truth_rate: float = 50.0, noise: TruthNoise = TruthNoise(),
                        seed: int = 0, truth_topic: str = '/walker/truth_odom') -> None:
    """A bag of the wrench samples (``run_loop``'s arrays) and the odometry of the model with ``params``
    driven by them (``run_loop``), every ``rate_hz/truth_rate``-th published tick, plus Gaussian noise:
    what ``identify`` needs, from known parameters."""
    times_ns, handles, stamps, wrenches = samples
    loop = run_loop(WalkerModel(params), runner, times_ns, handles, stamps, wrenches)
    ticks = Ticks.of(loop, 0.0)
    every = max(1, int(round(runner.rate_hz / truth_rate)))
    values = ticks.values[::every].copy()
    noise_rng = np.random.default_rng(seed)
    column = {name: index for index, name in enumerate(TICK_VALUES)}
    for name, sigma in (('x', noise.position), ('y', noise.position), ('yaw', noise.yaw), ('v_forward', noise.speed),
                        ('v_left', noise.speed), ('yaw_rate', noise.speed)):
        values[:, column[name]] += sigma * noise_rng.standard_normal(len(values))
    values[:, [column['qz'], column['qw']]] = [yaw_quaternion(yaw) for yaw in values[:, column['yaw']].tolist()]
    sec, nanosec = np.divmod(ticks.stamp_ns[::every], 1_000_000_000)
    odometry = TickEncoder(OutputConfig()).encode_many(sec, nanosec, values)[0]
    received = loop.clock_ns[ticks.published[::every]].tolist()
    write_wrenches_and_odometry(path, samples, truth_topic, list(zip(received, odometry)))


def write_wrenches_and_odometry(path: str | Path, samples: tuple[np.ndarray, ...], odometry_topic: str,
                                odometry: list[tuple[int, bytes]]) -> None:
    """An mcap bag of the wrench samples (``run_loop``'s arrays) and ``odometry`` ((receive time ns,
    nav_msgs/Odometry CDR bytes)) on ``odometry_topic``, in receive order."""
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    messages = wrench_messages(samples) + [(t, odometry_topic, data) for t, data in odometry]
    messages.sort(key=lambda m: m[0])
    with BagWriter(path, storage='mcap') as writer:
        for topic in WRENCH_TOPICS.values():
            writer.add_topic(topic, WrenchStamped)
        writer.add_topic(odometry_topic, Odometry)
        writer.write_many([m[1] for m in messages], [m[0] for m in messages], [m[2] for m in messages])


def wrench_messages(samples: tuple[np.ndarray, ...]) -> list[tuple[int, str, bytes]]:
    """(receive time ns, topic, CDR bytes) of every wrench sample of ``run_loop``'s arrays."""
    times_ns, handles, stamps, wrenches = samples
    messages = []
    for handle, name in enumerate(HANDLES):
        rows = np.flatnonzero(handles == handle)
        frame = f'{name}_load_cell'
        sec, nanosec = np.divmod(np.rint(stamps[rows] * 1e9).astype(np.int64), 1_000_000_000)
        packer = message_layout(rclpy_definitions, WRENCH_STAMPED, {'header.frame_id': frame}).packer(
            (*STAMP, *WRENCH_FIELDS[4:]))
        datas = [row.tobytes() for row in packer.pack_rows((sec, nanosec, *wrenches[rows].T))]
        messages += [(int(t), WRENCH_TOPICS[name], d) for t, d in zip(times_ns[rows], datas)]
    return messages
