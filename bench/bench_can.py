"""Benchmark of the CAN layer; prints figures with a baseline measured in the same run (ratios).

1. Decoding layer: decoded samples/s of BusDecoder (two sensors) vs bare struct.unpack of the same
   frames (the floor of any Python decoder).
2. Driver at two sensors x 1 kHz for a few seconds per profile: CPU share of the CanDriverNode
   (receive thread + executor thread publishing) and dropped samples, vs python-can receiving the
   same frames in a thread and doing nothing (polls sent the same way for the polled profile).
   The emulator runs in its own thread in this process (its CPU is not counted on either side).
Run: ROS_DOMAIN_ID=<yours> ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST python bench/bench_can.py [--seconds 3]
"""
from __future__ import annotations

import argparse
import os
import struct
import threading
import time
from pathlib import Path

import can

from walker_dynamics.can import (BusDecoder, DeviceLoop, EmulatedDevice, Profile, SensorCommander, SensorDecoder,
                                 SensorEncoder)

CONFIG = Path(__file__).absolute().parent.parent / 'config'
PROFILES = {'sri': ('can_profile_sri_m8123b2.yaml', (0x000, 0x010)),
            'ati': ('can_profile_ati_netft_short.yaml', (0x020, 0x030))}
WRENCH = (12.0, -5.0, -20.0, 0.1, -0.2, 0.3)


def thread_cpu(thread: threading.Thread) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def bench_decoder(profile: Profile, bases, samples: int = 20000) -> tuple[float, float]:
    """(decoded samples/s, struct-only samples/s) over ``samples`` samples per sensor."""
    frames = []
    for n in range(samples):
        for base in bases:
            frames += SensorEncoder(profile, base).encode(WRENCH, sample_number=n)
    bus = BusDecoder([SensorDecoder(h, profile, b) for h, b in zip(('left', 'right'), bases)])
    feed = bus.feed
    t0 = time.perf_counter()
    for can_id, data in frames:
        feed(can_id, data, 0.0)
    decoded = 2 * samples / (time.perf_counter() - t0)
    codes = {'float32': 'f', 'int16': 'h', 'uint16': 'H'}
    codecs = {fr.offset + b: struct.Struct('<' + ''.join(codes[s.type] for s in fr.signals))
              for fr in profile.frames for b in bases}
    t0 = time.perf_counter()
    for can_id, data in frames:
        codecs[can_id].unpack(data)
    floor = 2 * samples / (time.perf_counter() - t0)
    return decoded, floor


def start_emulator(profile: Profile, bases, channel: str):
    device = EmulatedDevice(profile, dict(zip(('left', 'right'), bases)), lambda h, t: WRENCH)
    bus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    loop = DeviceLoop(device, bus)
    loop.start()
    return device, loop, bus


def run_baseline(profile: Profile, bases, seconds: float) -> tuple[float, int, int]:
    """(CPU share, frames received, samples emitted) of a do-nothing python-can receiver."""
    channel = f'bench_base_{profile.name}'
    device, loop, ebus = start_emulator(profile, bases, channel)
    bus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    commander = SensorCommander([SensorDecoder(h, profile, b) for h, b in zip(('left', 'right'), bases)],
                                profile.rate_hz)
    stop = threading.Event()
    count = [0]

    def receive():
        while not stop.is_set():
            if bus.recv(0.05) is not None:
                count[0] += 1

    thread = threading.Thread(target=receive)
    thread.start()
    commander.on_open(bus)
    time.sleep(0.2)
    cpu0, t0, n0 = thread_cpu(thread), time.monotonic(), count[0]
    emitted0 = sum(device.sample_numbers.values())
    time.sleep(seconds)
    share = (thread_cpu(thread) - cpu0) / (time.monotonic() - t0)
    frames, emitted = count[0] - n0, sum(device.sample_numbers.values()) - emitted0
    commander.shutdown()
    stop.set()
    thread.join()
    loop.stop()
    bus.shutdown()
    ebus.shutdown()
    return share, frames, emitted


def run_driver(profile_file: str, profile: Profile, bases, seconds: float) -> dict:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from walker_dynamics.nodes.can_driver_node import CanDriverNode

    channel = f'bench_drv_{profile.name}'
    device, loop, ebus = start_emulator(profile, bases, channel)
    driver = CanDriverNode(parameter_overrides=[
        Parameter('channel', value=channel), Parameter('profile', value=str(CONFIG / profile_file)),
        Parameter('left.base_id', value=bases[0]), Parameter('right.base_id', value=bases[1])])
    executor = SingleThreadedExecutor()
    executor.add_node(driver)

    def spin_for(duration):
        end = time.monotonic() + duration
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    spin_for(0.3)
    sensors = driver.sensors.values()
    samples0 = sum(s.counters.samples for s in sensors)

    def rejected_now():
        return sum(s.counters.drops + s.counters.errors for s in sensors) + driver.receiver.counters.queue_overflow

    drops0 = rejected_now()
    emitted0 = sum(device.sample_numbers.values())
    rx0, main0, t0 = driver.receiver.thread_cpu_time(), time.thread_time(), time.monotonic()
    spin_for(seconds)
    elapsed = time.monotonic() - t0
    rx_share = (driver.receiver.thread_cpu_time() - rx0) / elapsed
    exec_share = (time.thread_time() - main0) / elapsed
    decoded = sum(s.counters.samples for s in sensors) - samples0
    rejected = rejected_now() - drops0
    emitted = sum(device.sample_numbers.values()) - emitted0
    executor.remove_node(driver)
    driver.destroy_node()
    loop.stop()
    ebus.shutdown()
    return dict(rx_share=rx_share, exec_share=exec_share, decoded=decoded, rejected=rejected, emitted=emitted,
                elapsed=elapsed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--seconds', type=float, default=3.0, help='measuring time per driver run, s')
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print('decoding layer (two sensors, pure Python):')
    for key, (file, bases) in PROFILES.items():
        profile = Profile.from_yaml(CONFIG / file)
        decoded, floor = bench_decoder(profile, bases)
        print(f'  {profile.name:22s} {decoded:10.0f} samples/s   struct.unpack only {floor:10.0f} samples/s'
              f'   ratio {decoded / floor:.2f}')
    import rclpy
    rclpy.init()
    try:
        print(f'driver vs do-nothing python-can receiver, two sensors at 1 kHz, {args.seconds:g} s each:')
        for key, (file, bases) in PROFILES.items():
            profile = Profile.from_yaml(CONFIG / file)
            base_share, frames, base_emitted = run_baseline(profile, bases, args.seconds)
            r = run_driver(file, profile, bases, args.seconds)
            driver_share = r['rx_share'] + r['exec_share']
            missing = max(0, r['emitted'] - r['decoded'])
            print(f'  {profile.name:22s} driver CPU {driver_share:6.1%} (receive thread {r["rx_share"]:.1%}, '
                  f'executor {r["exec_share"]:.1%})  baseline {base_share:6.1%}  ratio {driver_share / base_share:.2f}')
            print(f'  {"":22s} samples emitted {r["emitted"]}, decoded {r["decoded"]} '
                  f'({r["decoded"] / r["elapsed"]:.0f}/s), not decoded {missing}, counted drops/rejects '
                  f'{r["rejected"]}; baseline frames {frames} for {base_emitted} samples')
    finally:
        rclpy.shutdown()


if __name__ == '__main__':
    main()
