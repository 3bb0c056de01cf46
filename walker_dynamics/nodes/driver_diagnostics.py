"""The CAN driver's /diagnostics: one status per load cell and one for the bus and its receive loop."""
from __future__ import annotations

import math
import time
from typing import Any, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from walker_dynamics.can import Receiver, SensorCommander, SensorDecoder


class DriverDiagnostics:
    """Counts the published samples of each handle and builds the DiagnosticArray: rates (Hz) and the
    receive thread's CPU share over the window since the last array.

    Levels of a sensor: ERROR when no sample was published for ``timeout`` s, WARN on overload or new
    drops or rejects, OK otherwise; the bus: ERROR unless it is open (or a log has finished).
    """

    def __init__(self, name: str, bus_label: str, sensors: Mapping[str, SensorDecoder], receiver: Receiver,
                 commander: SensorCommander):
        self._name, self._bus_label = name, bus_label
        self._sensors, self._receiver, self._commander = sensors, receiver, commander
        handles = list(sensors)
        self.last_seen: dict[str, float | None] = {h: None for h in handles}
        """monotonic s of each handle's last published sample (None: none yet)"""
        self.published = {h: 0 for h in handles}
        """samples published per handle"""
        self._window = (time.monotonic(), dict(self.published), receiver.thread_cpu_time())
        self._rates = {h: 0.0 for h in handles}
        self._cpu_share = 0.0
        self._reported = {h: (0, 0) for h in handles}

    def build(self, stamp: Any, timeout: float, node_values: Mapping[str, Any]) -> DiagnosticArray:
        """The statuses of the window that ends now, stamped ``stamp`` (builtin_interfaces/Time); starts a new
        window. ``node_values`` go into the bus status (the node's parameter changes)."""
        now = time.monotonic()
        start, published, cpu = self._window
        cpu_now = self._receiver.thread_cpu_time()
        if now > start:
            self._rates = {h: (self.published[h] - published[h]) / (now - start) for h in self.published}
            self._cpu_share = max(0.0, cpu_now - cpu) / (now - start)
        self._window = (now, dict(self.published), cpu_now)
        msg = DiagnosticArray()
        msg.header.stamp = stamp
        msg.status = [self.sensor_status(h, now, timeout) for h in self._sensors] + [self.bus_status(node_values)]
        return msg

    def sensor_status(self, handle: str, now: float, timeout: float) -> DiagnosticStatus:
        """The status of one load cell at ``now`` (monotonic s)."""
        sensor = self._sensors[handle]
        counters = sensor.counters
        last = self.last_seen[handle]
        age = math.inf if last is None else now - last
        reported = self._reported[handle]
        self._reported[handle] = (counters.drops, counters.errors)
        if age > timeout:
            level, message = DiagnosticStatus.ERROR, (
                'no valid sample yet' if last is None else f'no valid sample for {age:.2f} s')
        elif sensor.overload_active:
            level, message = DiagnosticStatus.WARN, 'overload'
        elif (counters.drops, counters.errors) != reported:
            level, message = DiagnosticStatus.WARN, 'dropped or rejected samples'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        values = {'rate_hz': f'{self._rates[handle]:.1f}', 'published': self.published[handle],
                  **counters.as_dict(), 'restarts': self._commander.restarts[handle],
                  'overload_active': sensor.overload_active,
                  'last_status': sensor.last_status, 'age_s': f'{age:.3f}',
                  'bias': ' '.join(f'{b:.6g}' for b in sensor.bias), 'bus_state': self._receiver.state}
        return DiagnosticStatus(
            level=level, name=f'{self._name}: {handle} load cell', message=message,
            hardware_id=f'{self._bus_label} base {sensor.base_id:#x}', values=_key_values(values))

    def bus_status(self, node_values: Mapping[str, Any]) -> DiagnosticStatus:
        """The status of the bus and the receive loop."""
        receiver = self._receiver
        state = receiver.state
        level = DiagnosticStatus.OK if state in ('open', 'finished') else DiagnosticStatus.ERROR
        values = {'state': state, **vars(receiver.counters), **vars(receiver.decoder.counters),
                  'receive_thread_cpu_share': f'{self._cpu_share:.3f}', 'last_error': receiver.last_error,
                  'clock_offset_resets': receiver.clock.resets, **node_values}
        return DiagnosticStatus(level=level, name=f'{self._name}: CAN bus', message=state,
                                hardware_id=self._bus_label, values=_key_values(values))


def _key_values(values: Mapping[str, Any]) -> list[KeyValue]:
    """Diagnostic values as KeyValue entries (values as text)."""
    return [KeyValue(key=k, value=str(v)) for k, v in values.items()]
