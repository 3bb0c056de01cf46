"""Host-side commands from the profile: start/stop streaming, or poll at a rate (send_periodic).

A streaming sensor that sends no frame for ``restart_after`` s (it power-cycled: a restarted SRI
board is silent until started again) gets its ``start`` command again, then again after a doubling
backoff (``RESTART_BACKOFF``, s) while it stays silent; every re-sent start is counted in ``restarts``.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import can

from .decoder import SensorDecoder

RESTART_BACKOFF = (0.1, 0.5)   # s, first and longest gap between re-sent start commands of a silent sensor
WATCH_PERIOD = 0.05            # s between two looks at the streaming sensors' frame counters


def command_message(sensor: SensorDecoder, name: str) -> can.Message:
    """The profile's command ``name`` (start/stop/request/...) addressed to ``sensor``."""
    command = sensor.profile.commands[name]
    return can.Message(arbitration_id=sensor.base_id + command.offset, data=command.data,
                       is_extended_id=sensor.profile.extended_ids)


class _Watch:
    """Liveness of one streaming sensor: frames seen so far, time of the next restart (monotonic s)."""

    def __init__(self, frames: int, now: float, restart_after: float) -> None:
        self.frames = frames
        self.next_restart = now + restart_after
        self.backoff = RESTART_BACKOFF[0]


class SensorCommander:
    """Starts the sensors on a (re)opened bus, restarts silent streaming sensors, stops them again.

    Streaming profiles get their ``start`` command once per open and again while they are silent;
    polled profiles get their ``request`` sent every ``1 / rate_hz`` s by python-can's periodic
    sender (one task per sensor).
    """

    def __init__(self, sensors: Sequence[SensorDecoder], rate_hz: float, restart_after: float = 0.5,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sensors = list(sensors)
        self.rate_hz = rate_hz
        self.restart_after = restart_after
        self.restarts = {s.handle: 0 for s in self.sensors}
        self._clock = clock
        self._tasks: list = []
        self._bus: can.BusABC | None = None
        self._watches: dict[str, _Watch] = {}
        self._next_look = 0.0

    def on_open(self, bus: can.BusABC) -> None:
        """Receiver callback: bring every sensor to life on ``bus``."""
        self._bus = bus
        self._tasks = []
        now = self._clock()
        for sensor in self.sensors:
            if sensor.profile.mode == 'poll':
                self._tasks.append(bus.send_periodic(command_message(sensor, 'request'), 1.0 / self.rate_hz))
            else:
                bus.send(command_message(sensor, 'start'))
                self._watches[sensor.handle] = _Watch(sensor.counters.frames, now, self.restart_after)

    def watchdog(self, bus: can.BusABC) -> None:
        """Receiver callback after every recv: re-send ``start`` to streaming sensors that fell silent."""
        now = self._clock()
        if now < self._next_look:
            return
        self._next_look = now + WATCH_PERIOD
        for sensor in self.sensors:
            watch = self._watches.get(sensor.handle)
            if watch is None:
                continue
            if sensor.counters.frames != watch.frames:
                self._watches[sensor.handle] = _Watch(sensor.counters.frames, now, self.restart_after)
            elif now >= watch.next_restart:
                bus.send(command_message(sensor, 'start'))
                self.restarts[sensor.handle] += 1
                watch.next_restart = now + watch.backoff
                watch.backoff = min(2.0 * watch.backoff, RESTART_BACKOFF[1])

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
