"""ROS 2 shell of the CAN layer: two handle load cells on one bus -> geometry_msgs/WrenchStamped.

Topics: ``<handle>.topic`` (default ``/walker/left_handle/wrench``, ``/walker/right_handle/wrench``),
sensor-data QoS, ``frame_id`` = ``<handle>.frame_id``, stamp = CAN receive time mapped onto the node
clock (walker_dynamics.can.clock). ``/diagnostics``: per-sensor rate, drops, errors, overload and
the bus state. Services ``~/tare``, ``~/tare_left``, ``~/tare_right`` (std_srvs/Trigger) average
``tare_samples`` samples into a bias. A dedicated receive thread decodes frames (never dies on an
exception, reopens the bus with backoff); a timer publishes the decoded samples.
Parameters: see PARAMETERS below and docs/can_driver.md.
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
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from std_srvs.srv import Trigger

from walker_dynamics.can import (BusDecoder, CanProfileError, InvalidCanParameterError, LogReplayBus,
                                 Profile, Receiver, SensorCommander, SensorDecoder, mounting_matrix,
                                 resolve_config_path)
from walker_dynamics.can.profile import MAX_EXTENDED_ID, MAX_STANDARD_ID
from walker_dynamics.cdr import stamp_parts
from walker_dynamics.node_main import parse_cli, reject_undeclared, run_node

HANDLES = ('left', 'right')
NODE_NAME = 'can_driver_node'

#: bus parameters shared with the load-cell emulator: name -> (default, description)
BUS_PARAMETERS: dict[str, tuple[Any, str]] = {
    'interface': ('virtual', "python-can interface ('virtual', 'socketcan', 'pcan', ...)"),
    'channel': ('walker_can', "python-can channel ('can0', or a virtual bus name)"),
    'bitrate': (1000000, 'bit/s, passed to python-can (ignored by virtual/socketcan)'),
    'profile': ('can_profile_sri_m8123b2.yaml', 'protocol profile file (absolute, or under config/)'),
    'left.base_id': (0, 'base CAN ID of the left sensor (profile IDs are offsets from it)'),
    'right.base_id': (16, 'base CAN ID of the right sensor'),
}

#: driver-only parameters: name -> (default or rclpy type when it has no default, description)
PARAMETERS: dict[str, tuple[Any, str]] = {
    **BUS_PARAMETERS,
    'log_file': ('', 'replay this python-can log (.asc/.blf/.log/...) instead of a live bus'),
    'log_realtime': (True, 'replay the log at recorded speed (false: as fast as possible)'),
    'rate_hz': (0.0, 'sample rate, Hz: the poll rate of polled profiles; the frames of one sample must arrive '
                     'within assembly_window / rate_hz s (0: the profile rate)'),
    'timeout': (0.5, 's without a valid sample before a sensor is reported ERROR'),
    'tare_samples': (100, 'samples averaged by the tare services'),
    'tare_on_start': (False, 'tare both sensors with the first tare_samples samples'),
    'publish_period': (0.002, 's between publishing timer runs'),
    'diagnostics_period': (0.25, 's between /diagnostics messages'),
    'reopen_backoff_min': (0.1, 's before the first reopen attempt of a failed bus'),
    'reopen_backoff_max': (2.0, 's, upper bound of the doubling reopen backoff'),
    **{f'{h}.{key}': value for h in HANDLES for key, value in {
        'enabled': (True, 'decode and publish this sensor'),
        'frame_id': (f'{h}_load_cell', 'frame_id of the WrenchStamped'),
        'topic': (f'/walker/{h}_handle/wrench', 'WrenchStamped topic'),
        'sign': ([1.0] * 6, 'sign per output axis (Fx, Fy, Fz, Tx, Ty, Tz), +1 or -1'),
        'axis_map': ([0, 1, 2, 3, 4, 5], 'output axis i = sensor axis axis_map[i]'),
        'calibration': (Parameter.Type.DOUBLE_ARRAY,
                        '36 numbers, row-major 6x6 raw -> wrench (unset: the profile matrix or identity)'),
        'bias': ([0.0] * 6, 'initial bias subtracted from the wrench (N, N*m)'),
    }.items()},
}


def declare_parameters(node: Node, spec: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare every parameter of ``spec`` on ``node``; returns name -> value (None when unset)."""
    values = {}
    for name, (default, description) in spec.items():
        param = node.declare_parameter(name, default, ParameterDescriptor(description=description))
        values[name] = param.value
    return values


def load_profile(values: dict[str, Any]) -> Profile:
    """The profile named by the ``profile`` parameter; InvalidCanParameterError names what is wrong."""
    path = resolve_config_path(str(values['profile']))
    try:
        return Profile.from_yaml(path)
    except CanProfileError as exc:
        raise InvalidCanParameterError('profile', exc.reason if exc.name == 'profile' else f'{path}: {exc}') from exc


def check_base_ids(values: dict[str, Any], profile: Profile,
                   handles: tuple[str, ...] | list[str] = HANDLES) -> dict[str, int]:
    """Base IDs per handle: in range for the profile's IDs (11-bit, or 29-bit extended) and not overlapping."""
    base_ids: dict[str, int] = {}
    used: set[int] = set()
    for handle in handles:
        name = f'{handle}.base_id'
        base = int(values[name])
        ids = profile.ids(base)
        max_id = MAX_EXTENDED_ID if profile.extended_ids else MAX_STANDARD_ID
        if base < 0 or max(ids) > max_id:
            raise InvalidCanParameterError(name, f'{base} puts IDs outside 0..{max_id:#x}')
        if ids & used:
            raise InvalidCanParameterError(name, f'IDs {sorted(hex(i) for i in ids & used)} overlap another sensor')
        used |= ids
        base_ids[handle] = base
    return base_ids


def bus_kwargs(values: dict[str, Any]) -> dict[str, Any]:
    """``can.Bus`` arguments from the bus parameters; an interface python-can does not know, or a
    bitrate <= 0, raises InvalidCanParameterError (a typo is a start-up error, not a bus to reopen)."""
    interface = str(values['interface'])
    if interface not in can.interfaces.VALID_INTERFACES:
        raise InvalidCanParameterError(
            'interface', f'{interface!r} is not a python-can interface (one of '
                         f'{", ".join(sorted(can.interfaces.VALID_INTERFACES))})')
    bitrate = int(values['bitrate'])
    if bitrate <= 0:
        raise InvalidCanParameterError('bitrate', f'must be > 0 bit/s, got {bitrate}')
    return dict(interface=interface, channel=str(values['channel']), bitrate=bitrate,
                receive_own_messages=False)


def _positive(values: dict[str, Any], name: str) -> float:
    value = float(values[name])
    if not (math.isfinite(value) and value > 0):
        raise InvalidCanParameterError(name, f'must be > 0, got {value}')
    return value


def stamp_from_seconds(seconds: float) -> Time:
    """builtin_interfaces/Time from seconds (rounded to the nanosecond, clamped at 0)."""
    sec, nanosec = stamp_parts(seconds)
    return Time(sec=sec, nanosec=nanosec) if sec >= 0 else Time()


class CanDriverNode(Node):
    """Reads the handle load cells over CAN (or a log file) and publishes their wrenches."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = declare_parameters(self, PARAMETERS)
        reject_undeclared(self)
        self._configure(values)
        self.receiver.start()
        self.get_logger().info(
            f"{self.profile.name} on {self._bus_label}: "
            + ', '.join(f'{h} base {s.base_id:#x} -> {self._topics[h]}' for h, s in self.sensors.items()))

    def _configure(self, values: dict[str, Any]) -> None:
        """Validate the parameters and build the decoding pipeline; raises InvalidCanParameterError."""
        self.profile = profile = load_profile(values)
        handles = [h for h in HANDLES if values[f'{h}.enabled']]
        if not handles:
            raise InvalidCanParameterError('left.enabled', 'no sensor is enabled')
        base_ids = check_base_ids(values, profile, handles)
        self.timeout = _positive(values, 'timeout')
        self.tare_samples = int(values['tare_samples'])
        if self.tare_samples < 1:
            raise InvalidCanParameterError('tare_samples', f'must be >= 1, got {self.tare_samples}')
        rate_hz = float(values['rate_hz']) or profile.rate_hz
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InvalidCanParameterError('rate_hz', f'must be >= 0, got {values["rate_hz"]}')
        self.sensors: dict[str, SensorDecoder] = {}
        for handle in handles:
            self.sensors[handle] = self._sensor(handle, values, profile, base_ids[handle], rate_hz)
        try:
            decoder = BusDecoder(self.sensors.values())
        except CanProfileError as exc:
            raise InvalidCanParameterError(exc.name, exc.reason) from exc
        backoff = (_positive(values, 'reopen_backoff_min'), _positive(values, 'reopen_backoff_max'))
        log_file = str(values['log_file'])
        self.commander = SensorCommander(list(self.sensors.values()), rate_hz, restart_after=self.timeout)
        if log_file:
            path = resolve_config_path(log_file)
            if not path.is_file():
                raise InvalidCanParameterError('log_file', f'{log_file} does not exist')
            realtime = bool(values['log_realtime'])
            self._bus_label = f'log {path}'
            open_bus, on_open, on_tick = (lambda: LogReplayBus(str(path), realtime)), None, None
        else:
            kwargs = bus_kwargs(values)
            self._bus_label = f"{kwargs['interface']}:{kwargs['channel']}"
            open_bus, on_open, on_tick = (lambda: can.Bus(**kwargs)), self.commander.on_open, self.commander.watchdog
        self.receiver = Receiver(open_bus, decoder, self._now_seconds, on_open=on_open, on_tick=on_tick,
                                 backoff_min=backoff[0], backoff_max=max(backoff))
        self._topics = {h: str(values[f'{h}.topic']) for h in handles}
        self._frame_ids = {h: str(values[f'{h}.frame_id']) for h in handles}
        self._wrench_publishers = {h: self.create_publisher(WrenchStamped, self._topics[h],
                                                            qos_profile_sensor_data)
                                   for h in handles}
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._last_seen: dict[str, float | None] = {h: None for h in handles}
        self._published = {h: 0 for h in handles}
        self._rate_window = (time.monotonic(), dict(self._published), self.receiver.thread_cpu_time())
        self._rates = {h: 0.0 for h in handles}
        self._cpu_share = 0.0
        self._reported = {h: (0, 0) for h in handles}
        for handle in handles:
            self.create_service(Trigger, f'~/tare_{handle}', lambda req, resp, h=handle: self._tare(resp, [h]))
        self.create_service(Trigger, '~/tare', lambda req, resp: self._tare(resp, list(self.sensors)))
        if values['tare_on_start']:
            for sensor in self.sensors.values():
                sensor.request_tare(self.tare_samples)
        self.create_timer(_positive(values, 'publish_period'), self.publish_samples)
        self.create_timer(_positive(values, 'diagnostics_period'), self.publish_diagnostics)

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
        bias = [float(b) for b in values[f'{handle}.bias']]
        if len(bias) != 6 or not all(math.isfinite(b) for b in bias):
            raise InvalidCanParameterError(f'{handle}.bias', 'needs 6 finite numbers')
        sensor.set_bias(bias)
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
            msg = WrenchStamped()
            msg.header.stamp = stamp_from_seconds(stamp)
            msg.header.frame_id = self._frame_ids[sample.handle]
            w = sample.wrench
            msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = w[0], w[1], w[2]
            msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = w[3], w[4], w[5]
            self._wrench_publishers[sample.handle].publish(msg)
            self._last_seen[sample.handle] = now
            self._published[sample.handle] += 1
            count += 1
        return count

    def _tare(self, response: Trigger.Response, handles: list[str]) -> Trigger.Response:
        """Average the next tare_samples samples of ``handles`` into their bias (publishing meanwhile)."""
        sensors = [self.sensors[h] for h in handles]
        for sensor in sensors:
            sensor.request_tare(self.tare_samples)
        deadline = time.monotonic() + self.tare_samples / self.commander.rate_hz * 2.0 + self.timeout
        while any(s.tare_pending for s in sensors) and time.monotonic() < deadline:
            self.publish_samples()
            time.sleep(0.001)
        failed = [s.handle for s in sensors if s.tare_pending]
        for sensor in sensors:
            if sensor.tare_pending:
                sensor.cancel_tare()
        response.success = not failed
        if failed:
            response.message = f'tare failed: no {self.tare_samples} valid samples from {", ".join(failed)}'
        else:
            response.message = '; '.join(
                f'{s.handle} bias ' + ' '.join(f'{b:.4g}' for b in s.bias) for s in sensors)
        self.get_logger().info(response.message)
        return response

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
                  'clock_offset_resets': receiver.clock.resets}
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

    def destroy_node(self) -> None:
        """Stop polling and the receive thread, close the bus, then destroy the node."""
        self.commander.shutdown()
        self.receiver.stop()
        super().destroy_node()


def _key_values(values: dict[str, Any]) -> list[KeyValue]:
    """Diagnostic values as KeyValue entries (values as text)."""
    return [KeyValue(key=k, value=str(v)) for k, v in values.items()]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics can_driver_node``."""
    ros_args = parse_cli(NODE_NAME, __doc__.split('\n\n')[0], argv, PARAMETERS,
                         epilog='Example: can_driver_node --ros-args --params-file config/can_driver.yaml\n'
                                'See docs/can_driver.md.')
    return run_node(CanDriverNode, NODE_NAME, ros_args)


if __name__ == '__main__':
    sys.exit(main())
