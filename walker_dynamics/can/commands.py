"""Host-side commands from the profile: start/stop streaming, or poll at a rate (send_periodic)."""
from __future__ import annotations

from typing import Sequence

import can

from .decoder import SensorDecoder


def command_message(sensor: SensorDecoder, name: str) -> can.Message:
    """The profile's command ``name`` (start/stop/request/...) addressed to ``sensor``."""
    command = sensor.profile.commands[name]
    return can.Message(arbitration_id=sensor.base_id + command.offset, data=command.data,
                       is_extended_id=False)


class SensorCommander:
    """Starts the sensors on a (re)opened bus and stops them again.

    Streaming profiles get their ``start`` command once per open; polled profiles get their
    ``request`` sent every ``1 / rate_hz`` s by python-can's periodic sender (one task per sensor).
    """

    def __init__(self, sensors: Sequence[SensorDecoder], rate_hz: float) -> None:
        self.sensors = list(sensors)
        self.rate_hz = rate_hz
        self._tasks: list = []
        self._bus: can.BusABC | None = None

    def on_open(self, bus: can.BusABC) -> None:
        """Receiver callback: bring every sensor to life on ``bus``."""
        self._bus = bus
        self._tasks = []
        for sensor in self.sensors:
            if sensor.profile.mode == 'poll':
                self._tasks.append(bus.send_periodic(command_message(sensor, 'request'), 1.0 / self.rate_hz))
            else:
                bus.send(command_message(sensor, 'start'))

    def shutdown(self) -> None:
        """Stop polling and send ``stop`` to streaming sensors (best effort, the bus may be gone)."""
        for task in self._tasks:
            try:
                task.stop()
            except Exception:  # noqa: BLE001 - a closed bus may raise anything
                pass
        self._tasks = []
        bus, self._bus = self._bus, None
        for sensor in self.sensors:
            if bus is not None and 'stop' in sensor.profile.commands:
                try:
                    bus.send(command_message(sensor, 'stop'))
                except Exception:  # noqa: BLE001
                    pass
