"""Load-cell emulator: speaks a CAN profile on a python-can bus as the real sensors would.

Streaming profiles (SRI) stay silent until the host's start command; polled profiles (ATI) answer
each request. Wrenches come from a scenario file (walker_dynamics.scenario, frame-1 axes = load-cell
axes with the identity mounting) at the scenario time since the host first started (or polled) a sensor, plus the
scenario's noise and faults (garbage frames, drop-outs, overload) when enabled.
"""
from __future__ import annotations

import sys
from typing import Any

import can
from rclpy.node import Node

from walker_dynamics.can import DeviceLoop, EmulatedDevice, InvalidCanParameterError, resolve_config_path
from walker_dynamics.can.device import SENT_LINE, SKIPPED_LINE
from walker_dynamics.interface.can_parameters import (
    EMULATOR_PARAMETERS, bus_kwargs, check_base_ids, checked, load_profile)
from walker_dynamics.nodes.node_main import declare, parse_cli, run_node
from walker_dynamics.parameters import HANDLES
from walker_dynamics.scenario import Scenario, ScenarioError

NODE_NAME = 'loadcell_emulator'


class LoadCellEmulatorNode(Node):
    """Owns the emulated device thread; ``scenario`` may be given in-process instead of the file."""

    def __init__(self, scenario: Any | None = None, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = checked(EMULATOR_PARAMETERS, declare(self, EMULATOR_PARAMETERS))
        profile = load_profile(values)
        base_ids = check_base_ids(values, profile)
        if scenario is None:
            path = resolve_config_path(values['scenario'])
            try:
                scenario = Scenario.from_yaml(path)
            except (OSError, ScenarioError) as exc:
                raise InvalidCanParameterError('scenario', f'{path}: {exc}') from exc
        self.scenario = scenario
        rate_hz = values['rate_hz'] or float(getattr(scenario, 'rate_hz', profile.rate_hz))
        noise = scenario.noise if values['noise'] else {}
        self._loop = values['loop']
        self.device = EmulatedDevice(
            profile, base_ids, self._wrench, rate_hz=rate_hz,
            noise_std=(float(noise.get('force', 0.0)), float(noise.get('torque', 0.0))),
            seed=int(noise.get('seed', 0)),
            faults_at=(lambda handle, t: scenario.faults_at(self._scenario_time(t), handle))
            if values['faults'] else None)
        kwargs = bus_kwargs(values)
        if kwargs['interface'] == 'virtual':
            kwargs['preserve_timestamps'] = True      # the frames' wire times (DeviceLoop), as a kernel stamps them
        try:
            self.bus = can.Bus(**kwargs)
        except (can.CanError, OSError) as exc:
            raise InvalidCanParameterError(
                'channel', f"cannot open {kwargs['interface']}:{kwargs['channel']}: {exc}") from exc
        self.loop = DeviceLoop(self.device, self.bus)
        self.loop.start()
        self.get_logger().info(
            f"emulating {profile.name} ({profile.mode}, {rate_hz:g} Hz) on {values['interface']}:{values['channel']}, "
            + ', '.join(f'{h} base {b:#x}' for h, b in base_ids.items()))

    def _scenario_time(self, t: float) -> float:
        duration = self.scenario.duration
        return t % duration if self._loop and duration > 0 else min(t, duration)

    def _wrench(self, handle: str, t: float):
        left, right = self.scenario.wrench_at(self._scenario_time(t))
        return left if handle == HANDLES[0] else right

    def destroy_node(self) -> None:
        """Stop the device thread and close the bus, log the samples sent (SENT_LINE), destroy the node."""
        self.loop.stop()
        self.bus.shutdown()
        self.get_logger().info(SENT_LINE + ', '.join(f'{h} {n}' for h, n in self.device.sample_numbers.items()))
        self.get_logger().info(f'{SKIPPED_LINE}{self.loop.skipped}')
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics loadcell_emulator``."""
    ros_args = parse_cli(NODE_NAME, __doc__.split('\n\n')[0], argv, EMULATOR_PARAMETERS,
                         epilog='Example: loadcell_emulator --ros-args --params-file config/can_driver.yaml\n'
                                'See docs/can_driver.md.')
    return run_node(LoadCellEmulatorNode, NODE_NAME, ros_args)


if __name__ == '__main__':
    sys.exit(main())
