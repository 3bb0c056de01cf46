"""The shared ``main()`` of the ROS nodes (model_node, can_driver_node, loadcell_emulator).

- ``parse_cli``: argparse before rclpy.init; ``--help`` lists the node's parameters from their Specs
  (walker_dynamics.parameters: name, unit, description, range, default); ``--executor {events,single}``
  picks the executor; ``--ros-args ...`` pass through to rclpy.
- ``declare``: declare a node's parameters from their Specs (read-only unless live); a parameter given
  to a node that the node does not declare is a typo: ``UnknownParameterError`` names it.
- ``ManagedNode``: the lifecycle base of model_node and can_driver_node (``autostart``, configure
  errors, parameter changes logged and counted, the heap frozen once configured).
- ``run_node``: rclpy.init, build the node (a managed one with ``autostart`` configures and
  activates itself), spin rclpy's EventsExecutor (default) or SingleThreadedExecutor. A bad parameter is
  one FATAL line naming it and exit code 2. Ctrl-C (SIGINT) or SIGTERM, at any moment after
  ``run_node`` started, only sets a flag: the executor finishes the callback it is in, the loop
  ends, a managed node is shut down, the node is destroyed, rclpy shuts down and the exit code is
  0. rclpy's own signal handler is not installed: it invalidates the context from another thread
  while a callback may be publishing ("publisher's context is invalid", "failed to initialize wait set").
"""
from __future__ import annotations

import argparse
import array
import gc
import os
import signal
import sys
from typing import Any, Callable, Iterable

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from walker_dynamics.exit_codes import EXIT_INVALID, EXIT_OK
from walker_dynamics.processes import STOP_SIGNALS
from walker_dynamics.parameters import (
    AUTOSTART, PARAMETER_PREFIXES_OF_ROS, Spec, UnknownParameterError, help_table, spec_text)

SPIN_TIMEOUT = 0.1
"""s, longest wait of one executor round: a stop request is seen at the latest this late."""

EXECUTORS: dict[str, Callable[[], Executor]] = {'events': EventsExecutor, 'single': SingleThreadedExecutor}
"""rclpy executors selectable with ``--executor`` (or WALKER_EXECUTOR); never the MultiThreadedExecutor
(it stalls timers, rclpy#1223)."""
EXECUTOR_ENV = 'WALKER_EXECUTOR'
DEFAULT_EXECUTOR = 'events'
PARAMETER_TYPES = {'float': Parameter.Type.DOUBLE, 'int': Parameter.Type.INTEGER, 'bool': Parameter.Type.BOOL,
                   'str': Parameter.Type.STRING, 'floats': Parameter.Type.DOUBLE_ARRAY,
                   'ints': Parameter.Type.INTEGER_ARRAY}
"""The rclpy type a Spec's kind is declared with when it has no default."""


def parse_cli(prog: str, description: str, argv: list[str] | None, parameters: Iterable[Spec],
              defaults: dict[str, Any] | None = None, epilog: str = '') -> list[str]:
    """argparse before rclpy.init: ``--help`` lists ``parameters`` (``defaults``: the values shown for
    those without a default); returns the args for rclpy. ``argv`` excludes the program name
    (``sys.argv[1:]`` when None).
    """
    table = help_table(list(parameters), defaults)
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[_executor_parser()],
        epilog='ROS parameters (--ros-args -p name:=value, or --params-file FILE):\n' + table
               + (f'\n\n{epilog}' if epilog else ''))
    args = [prog, *(sys.argv[1:] if argv is None else argv)]
    try:
        known, _ = parser.parse_known_args(remove_ros_args(args)[1:])
    except rclpy_implementation.RCLInvalidROSArgsError as error:
        parser.exit(EXIT_INVALID, f'{prog}: invalid --ros-args: {error}\n')
    if known.executor not in EXECUTORS:
        parser.error(f'${EXECUTOR_ENV}={known.executor!r} is not one of {", ".join(sorted(EXECUTORS))}')
    return args


def _executor_parser() -> argparse.ArgumentParser:
    """The ``--executor`` option, shared by parse_cli (help, checking) and run_node (the choice)."""
    default = os.environ.get(EXECUTOR_ENV, DEFAULT_EXECUTOR)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument('--executor', choices=sorted(EXECUTORS), default=default,
                        help=f'rclpy executor: events (rclpy.experimental.EventsExecutor, less CPU) or '
                             f'single (SingleThreadedExecutor); default {DEFAULT_EXECUTOR}, or ${EXECUTOR_ENV}')
    return parser


def executor_name(args: list[str]) -> str:
    """The executor chosen by ``--executor`` in ``args`` (program name first), else its default."""
    return _executor_parser().parse_known_args(remove_ros_args(args)[1:])[0].executor


def reject_undeclared(node: Node) -> None:
    """Raise UnknownParameterError for the first given parameter that ``node`` has not declared.

    Call it after the node declared all its parameters.
    """
    for name in node._parameter_overrides:  # noqa: SLF001 (rclpy keeps the given values only here)
        if not node.has_parameter(name) and not name.startswith(PARAMETER_PREFIXES_OF_ROS):
            raise UnknownParameterError(name, node.get_name())


def plain_value(value: Any) -> Any:
    """A parameter value with an array as a list (rclpy gives array.array or list, depending on the source)."""
    return list(value) if isinstance(value, array.array) else value


def declare(node: Node, specs: Iterable[Spec], defaults: dict[str, Any] | None = None,
            dynamic_typing: bool = False) -> dict[str, Any]:
    """Declare the parameters of ``specs`` on ``node`` (read-only unless live; the descriptor's text is
    unit, description, range; ``defaults`` override the specs' ones), then reject a given one that is not
    declared (UnknownParameterError); returns name -> value (None when unset)."""
    defaults = defaults or {}
    values = {}
    for spec in specs:
        default = defaults.get(spec.name, spec.default)
        if default is None and not dynamic_typing:
            default = PARAMETER_TYPES[spec.kind]
        described = ParameterDescriptor(description=spec_text(spec), read_only=not spec.live,
                                        dynamic_typing=dynamic_typing)
        values[spec.name] = plain_value(node.declare_parameter(spec.name, default, described).value)
    reject_undeclared(node)
    return values


class ManagedNode(LifecycleNode):
    """Lifecycle base of the managed nodes: parameters are declared at construction, checked in
    ``on_configure``; a configure that fails (invalid parameter, bus that does not open) answers
    FAILURE and the node stays unconfigured. With ``autostart`` the constructor configures and
    activates (``autostart()``), so constructing one gives a running node as a plain Node would.
    Applied parameter changes are logged (name old → new) and counted for /diagnostics. A configure
    that succeeds ends with ``freeze_heap``; cleanup and shutdown give the frozen objects back to the
    collector (``gc.unfreeze``), so that what the node held is freed."""

    def __init__(self, node_name: str, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.parameter_changes = 0
        self.last_parameter_change = ''
        self._starting = False
        self._configure_error: Exception | None = None
        service = self._service_change_state
        service.callback = self._refusing_invalid_transitions(service.callback)

    def _refusing_invalid_transitions(self, change_state: Callable) -> Callable:
        """``~/change_state`` answers ``success: false`` to a transition the current state does not have
        (e.g. configure asked twice): rclpy's own handler raises RCLError, which ended the process
        (ros2/rclpy#1209; fixed upstream by ros2/rclpy#1319, not in the jazzy rclpy installed here). rclpy has
        no public hook for it, so the service's callback (``_service_change_state``) is wrapped; where rclpy
        answers the refusal itself, the wrapper passes its answer through (test_lifecycle)."""
        def on_change_state(request, response):
            try:
                return change_state(request, response)
            except rclpy_implementation.RCLError as error:
                self.get_logger().warning(f'refused lifecycle transition {request.transition.id}: {error}')
                response.success = False
                return response
        return on_change_state

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """What a subclass's ``on_configure`` returns once it has built everything: SUCCESS, the heap frozen."""
        freeze_heap()
        return super().on_configure(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """What a subclass's ``on_cleanup`` returns once it has released everything: SUCCESS, the heap unfrozen."""
        gc.unfreeze()
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """What a subclass's ``on_shutdown`` returns once it has released everything: SUCCESS, the heap unfrozen."""
        gc.unfreeze()
        return super().on_shutdown(state)

    def configure_failed(self, error: Exception) -> TransitionCallbackReturn:
        """What ``on_configure`` returns for ``error``: FAILURE, the error logged (raised by autostart)."""
        self._configure_error = error
        if not self._starting:
            self.get_logger().error(f'configure failed: {error}')
        return TransitionCallbackReturn.FAILURE

    def autostart(self) -> None:
        """Call at the end of the constructor: with the ``autostart`` parameter true, configure and
        activate; a failed configure destroys the node and raises its error (a ValueError)."""
        if not self.get_parameter(AUTOSTART.name).value:
            return
        self._starting = True
        try:
            configured = self.trigger_configure() == TransitionCallbackReturn.SUCCESS
            error = None if configured else self._configure_error or ValueError('configure failed')
            if configured and self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                error = ValueError(f'{self.get_name()}: activate failed')
        finally:
            self._starting = False
        if error is not None:
            self.stop()
            self.destroy_node()
            raise error

    def stop(self) -> None:
        """The shutdown transition from whatever primary state the node is in (not from finalized)."""
        if self._state_machine.current_state[1] != 'finalized':  # noqa: SLF001 (rclpy has no getter)
            self.trigger_shutdown()

    def apply_changes(self, values: dict[str, Any], parameters: list[Parameter]) -> tuple[dict[str, Any], dict]:
        """(``values`` updated by those ``parameters`` that it holds, the entries that changed); each
        change is logged as one info line, name old → new, and counted for /diagnostics."""
        new = {**values, **{p.name: plain_value(p.value) for p in parameters if p.name in values}}
        changes = {name: value for name, value in new.items() if value != values[name]}
        for name, value in changes.items():
            self.parameter_changes += 1
            self.last_parameter_change = f'{name}: {values[name]!r} → {value!r}'
            self.get_logger().info(f'parameter {self.last_parameter_change}')
        return new, changes


def freeze_heap() -> None:
    """Collect the garbage now and leave every object that survives (modules, compiled kernels, the model)
    out of the collector's later passes (``gc.freeze``): a full pass while the node ticks then walks only
    what was made since. Unfrozen, such a pass walks the ~150,000 objects of numba's kernels and holds
    the ticks and the look-ahead up for tens of periods."""
    gc.collect()
    gc.freeze()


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


def run_node(node_factory: Callable[[], Node | list[Node]], logger_name: str, ros_args: list[str]) -> int:
    """rclpy.init, build the node (or nodes, one process, one executor), spin until Ctrl-C/SIGTERM
    (then managed nodes are shut down); returns the exit code (0 or 2)."""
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
            built = node_factory()
        except (ValueError, ParameterException) as error:
            logger.fatal(str(error))
            return EXIT_INVALID
        nodes = built if isinstance(built, list) else [built]
        executor = EXECUTORS[executor_name(ros_args)]()
        for node in nodes:
            executor.add_node(node)
        try:
            while not stop.requested:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        except ExternalShutdownException:
            pass
        finally:
            for node in reversed(nodes):
                executor.remove_node(node)
                if isinstance(node, ManagedNode):
                    node.stop()
                node.destroy_node()
            executor.shutdown()
        return EXIT_OK
    finally:
        rclpy.try_shutdown()
