"""The shared ``main()`` of the ROS nodes (model_node, can_driver_node, loadcell_emulator).

- ``parse_cli``: argparse before rclpy.init; ``--help`` lists the node's parameter table (name,
  description with units, default); ``--ros-args ...`` pass through to rclpy.
- ``reject_undeclared``: a parameter given to a node that the node does not declare is a typo:
  ``UnknownParameterError`` names it.
- ``run_node``: rclpy.init, build the node, spin a single-threaded executor. A bad parameter is one
  FATAL line naming it and exit code 2. Ctrl-C (SIGINT) or SIGTERM, at any moment after ``run_node``
  started, only sets a flag: the executor finishes the callback it is in, the loop ends, the node is
  destroyed, rclpy shuts down and the exit code is 0. rclpy's own signal handler is not installed:
  it invalidates the context from another thread while a callback may be publishing
  ("publisher's context is invalid", "failed to initialize wait set").
"""
from __future__ import annotations

import argparse
import signal
import sys
from typing import Any, Callable, Mapping

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from walker_dynamics.exit_codes import EXIT_INVALID, EXIT_OK

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPIN_TIMEOUT = 0.1
"""s, longest wait of one executor round: a stop request is seen at the latest this late."""
PARAMETER_PREFIXES_OF_ROS = ('qos_overrides.',)
"""Parameters rclpy reads itself (QoS overrides), not declared by the node."""

#: name -> (default, description with units); a default of None or a ``Parameter.Type`` means unset
ParameterTable = Mapping[str, tuple[Any, str]]


class UnknownParameterError(ValueError):
    """A parameter was given (params file, ``-p``, overrides) that the node does not declare."""

    def __init__(self, name: str, node_name: str):
        super().__init__(f'invalid parameter {name!r}: unknown parameter of {node_name} (a typo?)')
        self.name = name


def parse_cli(prog: str, description: str, argv: list[str] | None, parameters: ParameterTable,
              epilog: str = '') -> list[str]:
    """argparse before rclpy.init: ``--help`` lists ``parameters``; returns the args for rclpy.

    ``argv`` excludes the program name (``sys.argv[1:]`` when None).
    """
    width = max(len(name) for name in parameters)
    table = '\n'.join(f'  {name:{width}s}  {text} (default: {_default_text(default)})'
                      for name, (default, text) in parameters.items())
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog='ROS parameters (--ros-args -p name:=value, or --params-file FILE):\n' + table
               + (f'\n\n{epilog}' if epilog else ''))
    args = [prog, *(sys.argv[1:] if argv is None else argv)]
    try:
        parser.parse_known_args(remove_ros_args(args)[1:])
    except rclpy_implementation.RCLInvalidROSArgsError as error:
        parser.exit(EXIT_INVALID, f'{prog}: invalid --ros-args: {error}\n')
    return args


def _default_text(default: Any) -> str:
    return 'unset' if default is None or isinstance(default, Parameter.Type) else repr(default)


def reject_undeclared(node: Node) -> None:
    """Raise UnknownParameterError for the first given parameter that ``node`` has not declared.

    Call it after the node declared all its parameters.
    """
    for name in node._parameter_overrides:  # noqa: SLF001 (rclpy keeps the given values only here)
        if not node.has_parameter(name) and not name.startswith(PARAMETER_PREFIXES_OF_ROS):
            raise UnknownParameterError(name, node.get_name())


class StopRequest:
    """SIGINT/SIGTERM handler that only records the request (no KeyboardInterrupt mid-callback)."""

    def __init__(self) -> None:
        self.requested = False

    def install(self) -> None:
        """Handle the stop signals in this (the main) thread from now on."""
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.requested = True


def run_node(node_factory: Callable[[], Node], logger_name: str, ros_args: list[str]) -> int:
    """rclpy.init, build the node, spin until Ctrl-C/SIGTERM; returns the exit code (0 or 2)."""
    stop = StopRequest()
    stop.install()
    logger = rclpy.logging.get_logger(logger_name)
    try:
        rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLInvalidROSArgsError as error:
        logger.fatal(f'invalid --ros-args: {error}')
        return EXIT_INVALID
    try:
        try:
            node = node_factory()
        except (ValueError, ParameterException) as error:
            logger.fatal(str(error))
            return EXIT_INVALID
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            while not stop.requested:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        except ExternalShutdownException:
            pass
        finally:
            executor.remove_node(node)
            node.destroy_node()
            executor.shutdown()
        return EXIT_OK
    finally:
        rclpy.try_shutdown()
