"""Emulated load cells: several sensors of one profile on one bus, behaving as the hardware does.

Streaming sensors send nothing until their ``start`` command and stop on ``stop``; polled sensors
answer each ``request`` with one sample. Forces come from ``wrench_source(handle, t)``, t in s since the
host's first ``start`` or ``request`` (``stream_origin``: a scenario plays from when the host begins to
read it, however late); ``faults_at(handle, t)`` names the active faults, on the same clock: ``dropout`` (silence),
``overload`` (status bit, or 1.5x full scale for profiles without a status field), ``garbage`` (a
wrong-DLC frame, a NaN frame for float profiles and a frame on an unknown ID before each sample).
``power(handle, on)`` switches a sensor off (silent, deaf) and on again as a reboot: a streaming
sensor is silent until started again, the sample counter restarts at 0.
``DeviceLoop`` runs a device on a bus in its own thread. It stamps the frames of one reply as the
wire would deliver them, back to back (``frame_time``); a bus that keeps the sender's timestamps
(python-can virtual with ``preserve_timestamps=True``) passes them on, so a thread switch in this
process between two frames does not look like a gap on the wire.
"""
from __future__ import annotations

import math
import struct
import threading
import time
from typing import Callable, Iterable, Mapping, Sequence

import can
import numpy as np

from .encoder import SensorEncoder
from .profile import Profile

WrenchSource = Callable[[str, float], Sequence[float]]
FaultsAt = Callable[[str, float], Iterable[str]]   # (handle, t) -> kinds of the active faults
GARBAGE_ID = 0x7EF


def frame_time(dlc: int, bitrate: float) -> float:
    """s one classic CAN frame of ``dlc`` bytes occupies the bus (47 overhead bits, ~20 % stuffing)."""
    return (47 + 8 * dlc) * 1.2 / bitrate


class EmulatedDevice:
    """Pure state machine of the sensors: commands in, frames out (no threads, no bus)."""

    def __init__(self, profile: Profile, base_ids: Mapping[str, int], wrench_source: WrenchSource,
                 rate_hz: float | None = None, noise_std: tuple[float, float] = (0.0, 0.0),
                 seed: int = 0, faults_at: FaultsAt | None = None) -> None:
        self.profile = profile
        self.rate_hz = rate_hz or profile.rate_hz
        self.encoders = {h: SensorEncoder(profile, b) for h, b in base_ids.items()}
        self.streaming = {h: False for h in base_ids}
        self.powered = {h: True for h in base_ids}
        self.sample_numbers = {h: 0 for h in base_ids}
        self.wrench_source = wrench_source
        self.noise_std = noise_std
        self.faults_at = faults_at or (lambda handle, t: ())
        self._rng = np.random.default_rng(seed)
        self.stream_origin: float | None = None
        """Device time (s) of the host's first start or request; None until then."""
        self._commands: dict[tuple[int, bytes], tuple[str, str]] = {}
        for handle, base in base_ids.items():
            for name, command in profile.commands.items():
                self._commands[(base + command.offset, command.data)] = (handle, name)

    def power(self, handle: str, on: bool) -> None:
        """Switch the sensor ``handle`` off, or on again (a reboot: not streaming, counter at 0)."""
        self.streaming[handle] = False
        self.sample_numbers[handle] = 0
        self.powered[handle] = on

    def on_frame(self, can_id: int, data: bytes, t: float, is_extended_id: bool = False) -> list[tuple[int, bytes]]:
        """A frame from the host; returns the frames to send in reply (possibly none)."""
        if is_extended_id != self.profile.extended_ids:
            return []
        entry = self._commands.get((can_id, bytes(data)))
        if entry is None or not self.powered[entry[0]]:
            return []
        handle, name = entry
        if name in ('start', 'request') and self.stream_origin is None:
            self.stream_origin = t
        if name == 'start':
            self.streaming[handle] = True
        elif name == 'stop':
            self.streaming[handle] = False
        elif name == 'request':
            return self.sample(handle, t)
        return []

    def streaming_frames(self, t: float) -> list[tuple[int, bytes]]:
        """One sample of every started streaming sensor (call at the sample rate)."""
        out = []
        for handle, on in self.streaming.items():
            if on:
                out += self.sample(handle, t)
        return out

    def sample(self, handle: str, t: float) -> list[tuple[int, bytes]]:
        """The frames of the next sample of ``handle`` at device time ``t`` (faults applied)."""
        if not self.powered[handle]:
            return []
        t = 0.0 if self.stream_origin is None else max(0.0, t - self.stream_origin)   # 0 before any command
        number = self.sample_numbers[handle]
        self.sample_numbers[handle] = number + 1
        faults = set(self.faults_at(handle, t))
        if 'dropout' in faults:
            return []
        wrench = np.asarray(self.wrench_source(handle, t), dtype=float)
        force_std, torque_std = self.noise_std
        if force_std or torque_std:
            wrench = wrench + self._rng.normal(0.0, 1.0, 6) * np.repeat([force_std, torque_std], 3)
        status = 0
        if 'overload' in faults:
            if self.profile.overload_mask:
                status = self.profile.overload_mask
            elif self.profile.full_scale is not None:
                wrench = 1.5 * np.asarray(self.profile.full_scale)
        encoder = self.encoders[handle]
        frames = encoder.encode(wrench, status=status, sample_number=number)
        if 'garbage' in faults:
            frames = self._garbage(frames) + frames
        return frames

    def _garbage(self, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        first_id, first = frames[0]
        noise = bytes(self._rng.integers(0, 256, 8, dtype=np.uint8))
        junk = [(first_id, first[:-1] or b'\x00\x00'), (GARBAGE_ID, noise)]
        sig = self.profile.frames[0].signals[0]
        if sig.is_float:
            nan = bytearray(first)
            nan[sig.start:sig.end] = sig.codec.pack(math.nan)
            junk.append((first_id, bytes(nan)))
        return junk


SENT_LINE = 'samples sent: '
"""How the emulator's log line of ``EmulatedDevice.sample_numbers`` starts (then ``handle count`` per sensor;
the demo reads it)."""
SKIPPED_LINE = 'sample times skipped: '
"""How the emulator's log line of ``DeviceLoop.skipped`` starts (the due times a sensor skipped because its
thread was not scheduled for more than MAX_CATCH_UP_S, so the scenario lacks them; the demo reads it)."""

MAX_CATCH_UP_S = 0.5
"""s of samples a stalled DeviceLoop still sends, each at its own due time (the older ones are skipped): less
than the driver's ClockMapper jump_threshold, so their latency does not look like a clock jump."""


class DeviceLoop:
    """Runs an EmulatedDevice on a python-can bus in a thread: answers commands, streams at rate.

    A streamed sample is taken at its due time on the device's clock and stamped with it, as a sensor
    samples on its own clock whatever the host does: a thread that was not scheduled for a while (a
    loaded machine) sends the samples it owes back to back, each with its own time and wrench, up to
    MAX_CATCH_UP_S; older ones are skipped and counted (``skipped``).
    """

    def __init__(self, device: EmulatedDevice, bus: can.BusABC, clock: Callable[[], float] = time.monotonic) -> None:
        self.device = device
        self.bus = bus
        self.frames_sent = 0
        self.send_errors = 0
        self.skipped = 0
        self._clock = clock
        self._t0 = clock()
        self._wall0 = time.time()     # wall time (s) at device time 0: the frames' stamps
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='loadcell-emulator', daemon=True)

    def elapsed(self) -> float:
        return self._clock() - self._t0

    def start(self) -> None:
        self._t0, self._wall0 = self._clock(), time.time()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _send(self, frames: list[tuple[int, bytes]], t: float) -> None:
        """Send ``frames`` stamped back to back from device time ``t`` (s) on the wall clock."""
        profile = self.device.profile
        stamp = self._wall0 + t
        for can_id, data in frames:
            stamp += frame_time(len(data), profile.bitrate)
            try:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=profile.extended_ids,
                                          timestamp=stamp))
                self.frames_sent += 1
            except Exception:  # noqa: BLE001 - the emulator keeps running whatever the bus does
                self.send_errors += 1

    def _run(self) -> None:
        period = 1.0 / self.device.rate_hz
        next_due = self.elapsed()
        while not self._stop.is_set():
            now = self.elapsed()
            try:
                msg = self.bus.recv(timeout=max(0.0, min(next_due - now, 0.05)))
            except (can.CanError, struct.error, ValueError):
                self.send_errors += 1
                self._stop.wait(0.05)
                continue
            now = self.elapsed()
            if msg is not None:
                self._send(self.device.on_frame(msg.arbitration_id, msg.data, now, msg.is_extended_id), now)
            if now - next_due > MAX_CATCH_UP_S:
                skip = int((now - next_due - MAX_CATCH_UP_S) / period)
                self.skipped += skip
                next_due += skip * period
            while now >= next_due and not self._stop.is_set():
                self._send(self.device.streaming_frames(next_due), next_due)
                next_due += period
