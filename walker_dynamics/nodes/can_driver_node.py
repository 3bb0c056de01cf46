"""ROS 2 shell of the CAN layer: two handle load cells on one bus -> geometry_msgs/WrenchStamped.

Topics: ``<handle>.topic`` (default ``/walker/left_handle/wrench``, ``/walker/right_handle/wrench``),
sensor-data QoS, ``frame_id`` = ``<handle>.frame_id``, stamp = CAN receive time mapped onto the node
clock (walker_dynamics.can.clock). ``/diagnostics``: per-sensor rate, drops, errors, overload and
the bus state. Services ``~/tare``, ``~/tare_left``, ``~/tare_right`` (std_srvs/Trigger) average
``tare_samples`` samples into a bias; they answer once the samples are in, without holding up the
executor (``DeferredTrigger``). A dedicated receive thread decodes frames (never dies on an
exception, reopens the bus with backoff); a timer publishes the decoded samples.
A managed (lifecycle) node: configure checks the parameters and opens the bus (a bus that cannot
open fails it), activate starts the sensors, the receive thread and publishing, deactivate stops
them. The sign, axis map, calibration and bias of a sensor, ``timeout`` and ``tare_samples`` change
at run time; the other parameters are read-only.
Parameters: nodes.can_parameters.DRIVER_PARAMETERS (and docs/can_driver.md).
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any

import can
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.qos import qos_profile_sensor_data, qos_profile_services_default
from rclpy.service import Service
from rclpy.type_support import check_is_valid_srv_type
from std_srvs.srv import Trigger

from walker_dynamics.can import (BusDecoder, CanProfileError, InvalidCanParameterError, LogReplayBus,
                                 Profile, Receiver, SensorCommander, SensorDecoder, mounting_matrix,
                                 resolve_config_path)
from walker_dynamics.bags.cdr import stamp_parts
from walker_dynamics.nodes.can_parameters import (
    DRIVER_PARAMETERS, SENSOR_KEYS, bus_kwargs, check_base_ids, checked, load_profile)
from walker_dynamics.nodes.node_main import ManagedNode, declare, parse_cli, plain_value, run_node
from walker_dynamics.parameters import HANDLES

NODE_NAME = 'can_driver_node'
LIVE_PARAMETERS = frozenset(spec.name for spec in DRIVER_PARAMETERS if spec.live)
"""Driver parameters applied at run time; every other one is read-only."""


def set_stamp(stamp: Time, seconds: float) -> None:
    """Set a builtin_interfaces/Time in place from seconds (rounded to the nanosecond, clamped at 0)."""
    sec, nanosec = stamp_parts(seconds)
    stamp.sec, stamp.nanosec = (sec, nanosec) if sec >= 0 else (0, 0)


TARE_POLL_PERIOD = 0.05
"""s between two looks of the tare services for requests and for tares that are done."""


class DeferredTrigger:
    """A std_srvs/Trigger service that the node serves from a timer, not from an executor callback:
    ``take`` returns the header of a waiting request (None: none), ``answer`` responds to it at any
    later time. So a request that needs time (a tare) never holds up the executor. It is made as
    ``Node.create_service`` makes one, but not handed to the node, so no executor takes its requests.
    Not a coroutine service callback awaiting the tare: rclpy Jazzy's EventsExecutor (the nodes' default)
    sends the coroutine itself as the response (TypeError in ``send_response``), and SingleThreadedExecutor,
    which awaits it, resumed the pending task at every spin and ran a 20 ms timer once in 5 s meanwhile."""

    def __init__(self, node: Node, name: str):
        check_is_valid_srv_type(Trigger)   # loads the type support
        with node.handle:
            handle = rclpy_implementation.Service(node.handle, Trigger, name,
                                                  qos_profile_services_default.get_c_qos_profile())
        self._service = Service(handle, Trigger, name, None, None, qos_profile_services_default)

    def take(self) -> Any:
        """The header of the next request waiting (None when there is none)."""
        with self._service.handle:
            taken = self._service.handle.service_take_request(Trigger.Request)
        return None if taken is None or taken[0] is None else taken[1]

    def answer(self, header: Any, success: bool, message: str) -> None:
        """Send the response to the request of ``header``."""
        self._service.send_response(Trigger.Response(success=success, message=message), header)

    def destroy(self) -> None:
        """Destroy the service (requests not answered are dropped)."""
        self._service.destroy()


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
        for publisher in (*self._wrench_publishers.values(), self._diagnostics):
            self.destroy_lifecycle_publisher(publisher)
        self.destroy_timer(self._tare_timer)
        for service, _ in self._tare_services:
            service.destroy()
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
        self._diagnostics = self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10)
        self._last_seen: dict[str, float | None] = {h: None for h in handles}
        self._published = {h: 0 for h in handles}
        self._rate_window = (time.monotonic(), dict(self._published), self.receiver.thread_cpu_time())
        self._rates = {h: 0.0 for h in handles}
        self._cpu_share = 0.0
        self._reported = {h: (0, 0) for h in handles}
        self._tare_services = [(DeferredTrigger(self, f'~/tare_{handle}'), [handle]) for handle in handles]
        self._tare_services.append((DeferredTrigger(self, '~/tare'), list(handles)))
        self._tares: list[tuple[DeferredTrigger, Any, list[str], float]] = []   # (service, header, handles, deadline)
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
            self._last_seen[sample.handle] = now
            self._published[sample.handle] += 1
            count += 1
        return count

    def _serve_tares(self) -> None:
        """Start a tare for each new request (the next tare_samples samples of its sensors), answer
        those whose samples are in, and fail those past their deadline (2·tare_samples/rate + timeout s)."""
        for service, handles in self._tare_services:
            header = service.take()
            if header is not None:
                for handle in handles:
                    self.sensors[handle].request_tare(self.tare_samples)
                deadline = time.monotonic() + self.tare_samples / self.commander.rate_hz * 2.0 + self.timeout
                self._tares.append((service, header, handles, deadline))
        waiting = []
        for service, header, handles, deadline in self._tares:
            sensors = [self.sensors[h] for h in handles]
            if any(s.tare_pending for s in sensors) and time.monotonic() < deadline:
                waiting.append((service, header, handles, deadline))
                continue
            failed = [s.handle for s in sensors if s.tare_pending]
            for sensor in sensors:
                if sensor.tare_pending:
                    sensor.cancel_tare()
            if failed:
                message = f'tare failed: no {self.tare_samples} valid samples from {", ".join(failed)}'
            else:
                message = '; '.join(f'{s.handle} bias ' + ' '.join(f'{b:.4g}' for b in s.bias) for s in sensors)
            service.answer(header, not failed, message)
            self.get_logger().info(message)
        self._tares = waiting

    def sensor_status(self, handle: str, now: float) -> DiagnosticStatus:
        """Diagnostics of one sensor: ERROR when stale (> timeout), WARN on overload or new rejects."""
        sensor = self.sensors[handle]
        counters = sensor.counters
        last = self._last_seen[handle]
        age = math.inf if last is None else now - last
        reported = self._reported[handle]
        self._reported[handle] = (counters.drops, counters.errors)
        if age > self.timeout:
            level, message = DiagnosticStatus.ERROR, (
                'no valid sample yet' if last is None else f'no valid sample for {age:.2f} s')
        elif sensor.overload_active:
            level, message = DiagnosticStatus.WARN, 'overload'
        elif (counters.drops, counters.errors) != reported:
            level, message = DiagnosticStatus.WARN, 'dropped or rejected samples'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        values = {'rate_hz': f'{self._rates[handle]:.1f}', 'published': self._published[handle],
                  **counters.as_dict(), 'restarts': self.commander.restarts[handle],
                  'overload_active': sensor.overload_active,
                  'last_status': sensor.last_status, 'age_s': f'{age:.3f}',
                  'bias': ' '.join(f'{b:.6g}' for b in sensor.bias), 'bus_state': self.receiver.state}
        return DiagnosticStatus(
            level=level, name=f'{self.get_name()}: {handle} load cell', message=message,
            hardware_id=f'{self._bus_label} base {sensor.base_id:#x}',
            values=_key_values(values))

    def bus_status(self) -> DiagnosticStatus:
        """Diagnostics of the bus and the receive loop."""
        receiver = self.receiver
        state = receiver.state
        level = DiagnosticStatus.OK if state in ('open', 'finished') else DiagnosticStatus.ERROR
        values = {'state': state, **vars(receiver.counters), **vars(receiver.decoder.counters),
                  'receive_thread_cpu_share': f'{self._cpu_share:.3f}', 'last_error': receiver.last_error,
                  'clock_offset_resets': receiver.clock.resets, 'parameter_changes': self.parameter_changes,
                  'last_parameter_change': self.last_parameter_change}
        return DiagnosticStatus(level=level, name=f'{self.get_name()}: CAN bus', message=state,
                                hardware_id=self._bus_label,
                                values=_key_values(values))

    def publish_diagnostics(self) -> None:
        """Publish the per-sensor and bus statuses on /diagnostics (rates over the last period, Hz)."""
        self.publish_samples()
        now = time.monotonic()
        start, published, cpu = self._rate_window
        cpu_now = self.receiver.thread_cpu_time()
        if now > start:
            self._rates = {h: (self._published[h] - published[h]) / (now - start) for h in self._published}
            self._cpu_share = max(0.0, cpu_now - cpu) / (now - start)
        self._rate_window = (now, dict(self._published), cpu_now)
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [self.sensor_status(h, now) for h in self.sensors] + [self.bus_status()]
        self._diagnostics.publish(msg)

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


def _key_values(values: dict[str, Any]) -> list[KeyValue]:
    """Diagnostic values as KeyValue entries (values as text)."""
    return [KeyValue(key=k, value=str(v)) for k, v in values.items()]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics can_driver_node``."""
    ros_args = parse_cli(NODE_NAME, __doc__.split('\n\n')[0], argv, DRIVER_PARAMETERS,
                         epilog='Example: can_driver_node --ros-args --params-file config/can_driver.yaml\n'
                                'See docs/can_driver.md.')
    return run_node(CanDriverNode, NODE_NAME, ros_args)


if __name__ == '__main__':
    sys.exit(main())
