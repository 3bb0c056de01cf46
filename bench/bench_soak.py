"""Soak run: emulated load cells -> can_driver_node -> model_node for minutes, with faults on a schedule.

Everything runs in this process on one SingleThreadedExecutor over python-can's ``virtual`` bus (it
only links buses inside one process): the emulator (two sensors at ``--rate`` Hz each, its own
thread), the CAN driver and model_node. Every ``--fault-every`` s one fault is injected, in turn:

- ``bad_frames``: a burst of garbage (wrong DLC and NaN payloads on the sensors' IDs, 29-bit frames
  with the sensors' IDs, random IDs) from another node on the bus;
- ``power_cycle``: the left sensor is switched off for ``--power-off`` s and on again (a rebooted
  SRI board is silent until started: the driver must start it again);
- ``bus_error``: the driver's bus is shut down under it (the receive loop must reopen it);
- ``bad_stamps``: frames of both sensors with NaN/Inf/backwards receive times.

For each fault the time to recover is printed: from the fault (from power-on for a power cycle) to
the next published wrench of every affected handle. At the end: frames, samples received /
published / dropped (driver and model_node), late ticks of model_node, RSS at start and end.
Figures are printed, never asserted.

Run: ROS_DOMAIN_ID=<yours> ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST python bench/bench_soak.py --minutes 1
"""
from __future__ import annotations

import argparse
import math
import os
import random
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

CONFIG = Path(__file__).absolute().parent.parent / 'config'
PROFILES = {'sri': ('can_profile_sri_m8123b2.yaml', (0x000, 0x010)),
            'ati': ('can_profile_ati_netft_short.yaml', (0x020, 0x030))}
FAULTS = ('bad_frames', 'power_cycle', 'bus_error', 'bad_stamps')
CHANNEL = 'bench_soak'
HANDLES = ('left', 'right')


def rss_mib() -> float:
    """Resident set size of this process, MiB (Linux /proc)."""
    for line in Path('/proc/self/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return math.nan


@dataclass
class Fault:
    """One injected fault: its kind, when it was (s, monotonic), and the published counts to beat."""

    kind: str
    start: float
    handles: tuple[str, ...]
    baseline: dict[str, int] = field(default_factory=dict)
    armed: float | None = None        # recovery is timed from here (power-on for a power cycle)
    recovered: float | None = None


class Soak:
    """The graph, the fault injector and the bookkeeping of one soak run."""

    def __init__(self, args: argparse.Namespace) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter

        from walker_dynamics.nodes.can_driver_node import CanDriverNode
        from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
        from walker_dynamics.nodes.model_node import ModelNode
        from walker_dynamics.scenario import Scenario

        self.args = args
        profile_file, bases = PROFILES[args.profile]
        self.bases = dict(zip(HANDLES, bases))
        common = [Parameter('channel', value=CHANNEL), Parameter('profile', value=profile_file),
                  Parameter('left.base_id', value=bases[0]), Parameter('right.base_id', value=bases[1])]
        push = {'segments': [{'until': 1e6, 'left': [0.0, 6.0, -20.0, 0.0, 0.0, 0.0],
                              'right': [0.0, 6.0, -20.0, 0.0, 0.0, 0.0]}],
                'noise': {'force': 0.3, 'torque': 0.01, 'seed': 1}, 'faults': []}
        self.emulator = LoadCellEmulatorNode(scenario=Scenario.from_mapping(push), parameter_overrides=common + [
            Parameter('rate_hz', value=args.rate)])
        self.driver = CanDriverNode(parameter_overrides=common + [Parameter('rate_hz', value=args.rate)])
        self.model = ModelNode(parameter_overrides=[Parameter('rate_hz', value=args.model_rate)])
        self.probe = rclpy.create_node('bench_soak_probe')      # reads model_node's /diagnostics
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)
        self.model_diag: dict[str, dict[str, str]] = {}
        self.nodes = (self.emulator, self.driver, self.model, self.probe)
        self.executor = SingleThreadedExecutor()
        for node in self.nodes:
            self.executor.add_node(node)
        self.rng = random.Random(7)
        self.faults: list[Fault] = []

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith('model_node'):
                self.model_diag[status.name] = {kv.key: kv.value for kv in status.values}

    def published(self) -> dict[str, int]:
        return dict(self.driver.diagnostics.published)  # the driver's own count of published wrenches

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)
            self._check_recoveries()

    def _check_recoveries(self) -> None:
        now = time.monotonic()
        published = self.published()
        for fault in self.faults:
            if fault.recovered is None and fault.armed is not None and all(
                    published[h] > fault.baseline[h] for h in fault.handles):
                fault.recovered = now

    def _arm(self, fault: Fault) -> None:
        """Time the recovery from now: the next wrench beyond those published or already decoded."""
        fault.armed = time.monotonic()
        fault.baseline = self.published()
        for sample, _ in list(self.driver.receiver.samples):
            fault.baseline[sample.handle] += 1

    def inject(self, kind: str) -> None:
        fault = Fault(kind, time.monotonic(), ('left',) if kind == 'power_cycle' else HANDLES)
        self.faults.append(fault)
        profile = self.driver.profile
        injector = can.Bus(interface='virtual', channel=CHANNEL, preserve_timestamps=True)  # per fault: its
        try:                                                                                # queue is never read
            self._inject(kind, fault, profile, injector)
        finally:
            injector.shutdown()

    def _inject(self, kind: str, fault: Fault, profile, injector: can.BusABC) -> None:
        if kind == 'bad_frames':
            self._arm(fault)
            for _ in range(50):
                handle = self.rng.choice(HANDLES)
                frame = profile.frames[self.rng.randrange(len(profile.frames))]
                can_id = self.bases[handle] + frame.offset
                for msg in (can.Message(arbitration_id=can_id, data=bytes(frame.dlc - 1), is_extended_id=False),
                            can.Message(arbitration_id=can_id, data=struct.pack('<ff', math.nan, math.inf),
                                        is_extended_id=False),
                            can.Message(arbitration_id=can_id, data=bytes(frame.dlc), is_extended_id=True),
                            can.Message(arbitration_id=self.rng.randrange(0x800), is_extended_id=False,
                                        data=bytes(self.rng.randrange(256) for _ in range(8)))):
                    msg.timestamp = time.time()
                    injector.send(msg)
        elif kind == 'power_cycle':
            self.emulator.device.power('left', False)
            self.spin_for(self.args.power_off)
            self.emulator.device.power('left', True)
            self._arm(fault)
        elif kind == 'bus_error':
            self._arm(fault)
            bus = self.driver.receiver.bus
            if bus is not None:
                bus.shutdown()
        else:
            self._arm(fault)
            for k, stamp in enumerate((math.nan, math.inf, -math.inf, time.time() - 5.0) * 10):
                handle = HANDLES[k % 2]
                frame = profile.frames[k % len(profile.frames)]
                injector.send(can.Message(arbitration_id=self.bases[handle] + frame.offset, timestamp=stamp,
                                          data=bytes(frame.dlc), is_extended_id=False))

    def close(self) -> None:
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


def report(soak: Soak, elapsed: float, rss: tuple[float, float]) -> None:
    driver = soak.driver
    bus = driver.receiver
    print(f'\nsoak: {elapsed:.1f} s, profile {driver.profile.name}, {soak.args.rate:g} Hz per handle, '
          f'model_node at {soak.args.model_rate:g} Hz, {len(soak.faults)} faults')
    print(f'  emulator frames sent {soak.emulator.loop.frames_sent}; driver frames {bus.decoder.counters.frames}, '
          f'unknown_id {bus.decoder.counters.unknown_id}, recv_errors {bus.counters.recv_errors}, '
          f'reopens {bus.counters.reopens}, open_failures {bus.counters.open_failures}, '
          f'queue_overflow {bus.counters.queue_overflow}, decode_errors {bus.counters.decode_errors}')
    for handle, sensor in driver.sensors.items():
        c = sensor.counters
        print(f'  driver {handle:5s}: decoded {c.samples}, published {driver.diagnostics.published[handle]}, '
              f'dropped {c.drops} (incomplete {c.incomplete}, missed {c.missed}), rejected {c.errors} '
              f'(bad_dlc {c.bad_dlc}, nonfinite {c.nonfinite}, bad_stamp {c.bad_stamp}, '
              f'out_of_order {c.out_of_order}), resyncs {c.resyncs}, restarts {driver.commander.restarts[handle]}')
    for name, values in sorted(soak.model_diag.items()):
        if 'handle' in name:
            print(f'  {name}: received {values["received"]}, accepted {values["accepted"]}, '
                  f'dropped {values["dropped"]}')
        else:
            print(f'  {name}: ticks {values["ticks"]}, late ticks (overruns) {values["overruns"]}, '
                  f'skipped periods {values["skipped_periods"]}, step max {values["step_time_max_ms"]} ms')
    print(f'  RSS start {rss[0]:.1f} MiB, end {rss[1]:.1f} MiB ({rss[1] - rss[0]:+.1f})')
    print('  recovery per fault (s from the fault, from power-on for power_cycle, to the next published '
          'wrench of each affected handle):')
    by_kind: dict[str, list[float]] = {}
    for fault in soak.faults:
        value = math.inf if fault.recovered is None else fault.recovered - fault.armed
        by_kind.setdefault(fault.kind, []).append(value)
    for kind, values in by_kind.items():
        text = ', '.join('not recovered' if math.isinf(v) else f'{v:.3f}' for v in values)
        print(f'    {kind:12s} max {max(values):.3f}  [{text}]')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--minutes', type=float, default=10.0, help='length of the run, min (default 10)')
    parser.add_argument('--profile', choices=sorted(PROFILES), default='sri', help='emulated load cells (default sri)')
    parser.add_argument('--rate', type=float, default=1000.0, help='sample rate per handle, Hz (default 1000)')
    parser.add_argument('--model-rate', type=float, default=200.0, help='model_node rate_hz (default 200)')
    parser.add_argument('--fault-every', type=float, default=5.0, help='s between faults (default 5)')
    parser.add_argument('--power-off', type=float, default=1.0, help='s the sensor stays off (default 1)')
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))
    import rclpy
    rclpy.init()
    soak = Soak(args)
    try:
        soak.spin_for(2.0)                                   # start-up: sensors started, model_node running
        rss_start = rss_mib()
        start = time.monotonic()
        end = start + 60.0 * args.minutes
        next_fault, index = start + args.fault_every, 0
        while time.monotonic() < end:
            soak.spin_for(max(0.0, min(next_fault, end) - time.monotonic()))
            if time.monotonic() >= next_fault and next_fault + 1.0 < end:
                soak.inject(FAULTS[index % len(FAULTS)])
                index += 1
                next_fault += args.fault_every
        soak.spin_for(0.5)                                   # the last diagnostics
        report(soak, time.monotonic() - start, (rss_start, rss_mib()))
    finally:
        soak.close()
        rclpy.shutdown()


if __name__ == '__main__':
    main()
