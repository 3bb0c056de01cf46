"""can_driver_with_emulator: the load-cell emulator and the CAN driver in one process.

python-can's ``virtual`` bus links buses only within one process, so the hardware-free chain (the
demo's, and ``walker.launch.py use_emulator:=true``) needs both nodes here, on one executor. The
emulator is built first (it listens before the driver sends its start command). Parameters: each
node's own (``--params-file config/can_driver.yaml`` has a section for each); ``-p`` ones reach both.
"""
from __future__ import annotations

import sys

from rclpy.node import Node

from walker_dynamics.interface.can_parameters import DRIVER_PARAMETERS, EMULATOR_PARAMETERS
from walker_dynamics.nodes.can_driver_node import CanDriverNode
from walker_dynamics.nodes.loadcell_emulator import LoadCellEmulatorNode
from walker_dynamics.nodes.node_main import parse_cli, run_node

NAME = 'can_driver_with_emulator'


def build_nodes() -> list[Node]:
    """Emulator, then driver; a driver that fails takes the emulator down with it."""
    emulator = LoadCellEmulatorNode()
    try:
        return [emulator, CanDriverNode()]
    except BaseException:
        emulator.destroy_node()
        raise


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics can_driver_with_emulator``."""
    both = {spec.name: spec for spec in (*EMULATOR_PARAMETERS, *DRIVER_PARAMETERS)}   # the driver's rate_hz
    ros_args = parse_cli(NAME, __doc__.splitlines()[0], argv, both.values(),
                         epilog='Example: can_driver_with_emulator --ros-args --params-file config/can_driver.yaml\n'
                                'See docs/can_driver.md and launch/walker.launch.py.')
    return run_node(build_nodes, NAME, ros_args)


if __name__ == '__main__':
    sys.exit(main())
