"""ROS 2 shell of the CAN layer: two handle load cells on one bus -> geometry_msgs/WrenchStamped.

Topics: ``<handle>.topic`` (default ``/walker/left_handle/wrench``, ``/walker/right_handle/wrench``),
sensor-data QoS, ``frame_id`` = ``<handle>.frame_id``, stamp = CAN receive time mapped onto the node
clock (walker_dynamics.can.clock). ``/diagnostics``: per-sensor rate, drops, errors, overload and
the bus state. Services ``~/tare``, ``~/tare_left``, ``~/tare_right`` (std_srvs/Trigger) average
``tare_samples`` samples into a bias; they answer once the samples are in, without holding up the
executor (``DeferredTrigger``). A dedicated receive thread decodes frames (never dies on an
exception, reopens the bus with backoff); a timer publishes the decoded samples. The tare services
are a ``TareServer`` (nodes.tare_server), the statuses a ``DriverDiagnostics`` (nodes.driver_diagnostics).
A managed (lifecycle) node: configure checks the parameters and opens the bus (a bus that cannot
open fails it), activate starts the sensors, the receive thread and publishing, deactivate stops
them. The sign, axis map, calibration and bias of a sensor, ``timeout`` and ``tare_samples`` change
at run time; the other parameters are read-only.
Parameters: interface.can_parameters.DRIVER_PARAMETERS (and docs/can_driver.md).
"""
from __future__ import annotations

import sys
import time
from typing import Any

import can
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from walker_dynamics.bags.cdr import stamp_parts
from walker_dynamics.can import (BusDecoder, CanProfileError, InvalidCanParameterError, LogReplayBus,
                                 Profile, Receiver, SensorCommander, SensorDecoder, mounting_matrix,
                                 resolve_config_path)
from walker_dynamics.interface.can_parameters import (
    DRIVER_PARAMETERS, SENSOR_KEYS, bus_kwargs, check_base_ids, checked, load_profile)
from walker_dynamics.nodes.driver_diagnostics import DriverDiagnostics
from walker_dynamics.nodes.node_main import ManagedNode, declare, parse_cli, plain_value, run_node
from walker_dynamics.nodes.tare_server import TARE_POLL_PERIOD, TareServer
from walker_dynamics.parameters import HANDLES

NODE_NAME = 'can_driver_node'
LIVE_PARAMETERS = frozenset(spec.name for spec in DRIVER_PARAMETERS if spec.live)
"""Driver parameters applied at run time; every other one is read-only."""


def set_stamp(stamp: Time, seconds: float) -> None:
    """Set a builtin_interfaces/Time in place from seconds (rounded to the nanosecond, clamped at 0)."""
    sec, nanosec = stamp_parts(seconds)
    stamp.sec, stamp.nanosec = (sec, nanosec) if sec >= 0 else (0, 0)


class CanDriverNode(ManagedNode):
    """Reads the handle load cells over CAN (or a log file) and publishes their wrenches."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.receiver: Receiver | None = None
        self._first_bus: can.BusABC | None = None
        self._timers_of_activation: list = []
        try:
            self._values = declare(self, DRIVER_PARAMETERS)
        except ValueError:
            self.destroy_node()
            raise
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.autostart()

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Check the parameters, build the decoding pipeline and open the bus (FAILURE if it cannot)."""
        try:
            self._configure(self._values)
        except ValueError as error:  # InvalidCanParameterError, or a value python-can refuses
            self._release_bus()
            return self.configure_failed(error)
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start the sensors, the receive thread and the publishing and diagnostics timers."""
        self.receiver.start()
        self._timers_of_activation = [self.create_timer(self._publish_period, self.publish_samples),
                                      self.create_timer(self._diagnostics_period, self.publish_diagnostics)]
        self.get_logger().info(
            f"{self.profile.name} on {self._bus_label}: "
            + ', '.join(f'{h} base {s.base_id:#x} -> {self._topics[h]}' for h, s in self.sensors.items()))
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop the sensors and the receive thread (the bus is closed; activate reopens it)."""
        self._stop_receiving()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Destroy publishers and services: back to unconfigured."""
        self._unconfigure()
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """From any state: stop receiving, close the bus, destroy what configure made."""
        self._stop_receiving()
        self._unconfigure()
        return super().on_shutdown(state)

    def _stop_receiving(self) -> None:
        for timer in self._timers_of_activation:
            self.destroy_timer(timer)
        self._timers_of_activation = []
        if self.receiver is not None and self.receiver.state != 'stopped':
            self.commander.shutdown()
            self.receiver.stop()

    def _unconfigure(self) -> None:
        self._release_bus()
        if self.receiver is None:
            return
        for publisher in (*self._wrench_publishers.values(), self._diagnostics_publisher):
            self.destroy_lifecycle_publisher(publisher)
        self.destroy_timer(self._tare_timer)
        self._tare_server.destroy()
        self.receiver = None

    def _release_bus(self) -> None:
        """Close the bus configure opened if no activation took it over."""
        bus, self._first_bus = self._first_bus, None
        if bus is not None:
            bus.shutdown()

    def _open_bus(self, kwargs: dict[str, Any]) -> can.BusABC:
        """The bus configure opened (first activation), else a new one (reopen, next activation)."""
        bus, self._first_bus = self._first_bus, None
        return can.Bus(**kwargs) if bus is None else bus

    def _configure(self, values: dict[str, Any]) -> None:
        """Validate the parameters and build the decoding pipeline; raises InvalidCanParameterError."""
        values = checked(DRIVER_PARAMETERS, values)
        self.profile = profile = load_profile(values)
        handles = [h for h in HANDLES if values[f'{h}.enabled']]
        if not handles:
            raise InvalidCanParameterError('left.enabled', 'no sensor is enabled')
        base_ids = check_base_ids(values, profile, handles)
        self.timeout, self.tare_samples = values['timeout'], values['tare_samples']
        rate_hz = values['rate_hz'] or profile.rate_hz
        self.sensors: dict[str, SensorDecoder] = {}
        for handle in handles:
            self.sensors[handle] = self._sensor(handle, values, profile, base_ids[handle], rate_hz)
        try:
            decoder = BusDecoder(self.sensors.values())
        except CanProfileError as exc:
            raise InvalidCanParameterError(exc.name, exc.reason) from exc
        backoff = (values['reopen_backoff_min'], values['reopen_backoff_max'])
        log_file = values['log_file']
        self.commander = SensorCommander(list(self.sensors.values()), rate_hz, restart_after=self.timeout)
        if log_file:
            path = resolve_config_path(log_file)
            if not path.is_file():
                raise InvalidCanParameterError('log_file', f'{log_file} does not exist')
            realtime = values['log_realtime']
            self._bus_label = f'log {path}'
            open_bus, on_open, on_tick = (lambda: LogReplayBus(str(path), realtime)), None, None
        else:
            kwargs = bus_kwargs(values)
            self._bus_label = f"{kwargs['interface']}:{kwargs['channel']}"
            try:
                self._first_bus = can.Bus(**kwargs)
            except Exception as exc:  # noqa: BLE001 - python-can raises anything for a bus that cannot open
                raise InvalidCanParameterError('interface', f'cannot open {self._bus_label}: {exc}') from exc
            open_bus, on_open, on_tick = ((lambda: self._open_bus(kwargs)), self.commander.on_open,
                                          self.commander.watchdog)
        self.receiver = Receiver(open_bus, decoder, self._now_seconds, on_open=on_open, on_tick=on_tick,
                                 backoff_min=backoff[0], backoff_max=max(backoff))
        self._topics = {h: values[f'{h}.topic'] for h in handles}
        self._frame_ids = {h: values[f'{h}.frame_id'] for h in handles}
        self._wrench_publishers = {h: self.create_lifecycle_publisher(WrenchStamped, self._topics[h],
                                                                      qos_profile_sensor_data)
                                   for h in handles}
        self._messages = {h: WrenchStamped() for h in handles}
        self._diagnostics_publisher = self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10)
        self.diagnostics = DriverDiagnostics(self.get_name(), self._bus_label, self.sensors, self.receiver,
                                             self.commander)
        self._tare_server = TareServer(self, handles, self.get_logger().info)
        self._tare_timer = self.create_timer(TARE_POLL_PERIOD, self._serve_tares)
        if values['tare_on_start']:
            for sensor in self.sensors.values():
                sensor.request_tare(self.tare_samples)
        self._publish_period = values['publish_period']
        self._diagnostics_period = values['diagnostics_period']

    @staticmethod
    def _sensor(handle: str, values: dict[str, Any], profile: Profile, base_id: int, rate_hz: float) -> SensorDecoder:
        calibration = values[f'{handle}.calibration']
        calibration = profile.calibration if calibration is None else calibration
        try:
            matrix = mounting_matrix([int(s) for s in values[f'{handle}.sign']],
                                     [int(a) for a in values[f'{handle}.axis_map']], calibration)
        except CanProfileError as exc:
            raise InvalidCanParameterError(f'{handle}.{exc.name}', exc.reason) from exc
        sensor = SensorDecoder(handle, profile, base_id, matrix, rate_hz)
        sensor.set_bias(values[f'{handle}.bias'])
        return sensor

    def _now_seconds(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def publish_samples(self) -> int:
        """Publish every sample the receive thread has decoded; returns how many."""
        samples = self.receiver.samples
        last_seen, published = self.diagnostics.last_seen, self.diagnostics.published
        count = 0
        now = time.monotonic()
        while samples:
            sample, stamp = samples.popleft()
            msg = self._messages[sample.handle]  # reused: publish serializes at once
            set_stamp(msg.header.stamp, stamp)
            msg.header.frame_id = self._frame_ids[sample.handle]
            w = sample.wrench
            msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = w[0], w[1], w[2]
            msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = w[3], w[4], w[5]
            self._wrench_publishers[sample.handle].publish(msg)
            last_seen[sample.handle] = now
            published[sample.handle] += 1
            count += 1
        return count

    def _serve_tares(self) -> None:
        self._tare_server.serve(self.sensors, self.tare_samples, self.timeout, self.commander.rate_hz)

    def publish_diagnostics(self) -> None:
        """Publish the per-sensor and bus statuses on /diagnostics (rates over the last period, Hz)."""
        self.publish_samples()
        self._diagnostics_publisher.publish(self.diagnostics.build(
            self.get_clock().now().to_msg(), self.timeout,
            {'parameter_changes': self.parameter_changes, 'last_parameter_change': self.last_parameter_change}))

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Refuse a live change that the configure checks reject, with the reason."""
        if self.receiver is None:  # unconfigured: configure checks them
            return SetParametersResult(successful=True)
        try:
            values = checked(DRIVER_PARAMETERS, {**self._values, **{p.name: plain_value(p.value) for p in parameters}})
            for name in {p.name for p in parameters} & LIVE_PARAMETERS:
                handle = name.partition('.')[0]
                if handle in self.sensors:
                    self._sensor(handle, values, self.profile, self.sensors[handle].base_id, self.commander.rate_hz)
        except (TypeError, ValueError) as error:  # InvalidCanParameterError is a ValueError
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Use accepted changes for the next sample: a sensor's new matrix, bias; timeout, tare_samples."""
        self._values, changes = self.apply_changes(self._values, parameters)
        if self.receiver is None or not changes:
            return
        values = checked(DRIVER_PARAMETERS, self._values)
        self.timeout, self.tare_samples = values['timeout'], values['tare_samples']
        for handle in {name.partition('.')[0] for name in changes} & set(self.sensors):
            old_sensor = self.sensors[handle]
            if changes.keys() & {f'{handle}.{key}' for key in SENSOR_KEYS[:3]}:
                sensor = self._sensor(handle, values, self.profile, old_sensor.base_id, self.commander.rate_hz)
                sensor.counters = old_sensor.counters
                self.sensors[handle] = sensor
                decoder = BusDecoder(self.sensors.values())
                decoder.counters = self.receiver.decoder.counters
                self.receiver.decoder = decoder  # the receive thread takes it with its next frame
            else:
                old_sensor.set_bias(values[f'{handle}.bias'])

    def destroy_node(self) -> None:
        """Stop polling and the receive thread, close the bus, then destroy the node."""
        self._stop_receiving()
        self._release_bus()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics can_driver_node``."""
    ros_args = parse_cli(NODE_NAME, __doc__.split('\n\n')[0], argv, DRIVER_PARAMETERS,
                         epilog='Example: can_driver_node --ros-args --params-file config/can_driver.yaml\n'
                                'See docs/can_driver.md.')
    return run_node(CanDriverNode, NODE_NAME, ros_args)


if __name__ == '__main__':
    sys.exit(main())
