"""Pure decoding of load-cell CAN frames into wrenches (bytes in, numbers out; no ROS, no I/O).

``SensorDecoder`` assembles the frames of one sensor into samples, checks them, applies the
calibration matrix, axis remap, sign and tare bias; ``BusDecoder`` routes the frames of one bus to
the sensors by arbitration ID (standard and extended IDs apart) and counts what belongs to none.
Wrench order everywhere: (Fx, Fy, Fz, Tx, Ty, Tz) in N and N·m, sensor axes after remap/sign.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Iterable, Mapping, NamedTuple, Sequence

from .errors import CanProfileError
from .profile import AXIS_COUNT, Profile, validate_matrix

_DISCARDING = -1   # next-frame index while waiting for a sample's first frame after a rejection
EXTENDED_FLAG = 1 << 31   # routing key of a 29-bit ID: id | flag (as SocketCAN's CAN_EFF_FLAG)
IDENTITY = tuple(tuple(1.0 if r == c else 0.0 for c in range(AXIS_COUNT)) for r in range(AXIS_COUNT))


class Sample(NamedTuple):
    """One decoded, checked wrench sample."""

    handle: str
    wrench: tuple[float, ...]       # (Fx, Fy, Fz, Tx, Ty, Tz) N, N·m, bias removed
    timestamp: float                # receive time of the frame that closed the sample (bus clock, s)
    sample_number: int | None       # device sample counter, when the profile has one


@dataclass
class SensorCounters:
    """What happened to the frames of one sensor since start-up (monotonic counts)."""

    frames: int = 0
    samples: int = 0          # samples handed on (published unless the host drops them)
    incomplete: int = 0       # samples lost because a frame of them was missing or out of order
    missed: int = 0           # gaps in the device sample counter
    bad_dlc: int = 0
    nonfinite: int = 0        # non-finite values on the wire, or a non-finite wrench after calibration/bias
    bad_stamp: int = 0        # frames with a non-finite receive time (dropped before assembly and stamping)
    out_of_order: int = 0     # sample counter repeated or went backwards
    resyncs: int = 0          # counter accepted anew after resync_after consecutive out-of-order samples
    overload: int = 0         # samples flagged overloaded (status bit or beyond full scale)
    status_error: int = 0     # samples with the device's error bit set

    @property
    def drops(self) -> int:
        """Samples the device sent (or should have) that were not handed on as valid."""
        return self.incomplete + self.missed

    @property
    def errors(self) -> int:
        """Frames or samples rejected as invalid."""
        return self.bad_dlc + self.nonfinite + self.bad_stamp + self.out_of_order + self.status_error

    def as_dict(self) -> dict[str, int]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out.update(drops=self.drops, errors=self.errors)
        return out


def mounting_matrix(sign: Sequence[float], axis_map: Sequence[int],
                    calibration: Sequence[Sequence[float]] | None) -> tuple[tuple[float, ...], ...]:
    """The 6x6 matrix M with ``wrench = M @ raw``: out[i] = sign[i] * (C @ raw)[axis_map[i]].

    ``sign`` holds +1/-1 per output axis, ``axis_map`` is a permutation of 0..5, ``calibration``
    (C) is the 6x6 raw-gauge -> wrench matrix or None for identity.
    """
    if len(sign) != AXIS_COUNT or any(s not in (1, -1) for s in sign):
        raise CanProfileError('sign', 'needs 6 entries of +1 or -1')
    if sorted(int(a) for a in axis_map) != list(range(AXIS_COUNT)) or len(axis_map) != AXIS_COUNT:
        raise CanProfileError('axis_map', 'must be a permutation of 0..5')
    cal = IDENTITY if calibration is None else validate_matrix('calibration', calibration)
    return tuple(tuple(float(sign[i]) * v for v in cal[int(axis_map[i])]) for i in range(AXIS_COUNT))


def _counter_step(last: int, number: int, modulus: int) -> int:
    """Forward step from ``last`` to ``number`` modulo ``modulus``; 0 for a repeat or a step backwards."""
    step = (number - last) % modulus
    return 0 if step > modulus // 2 else step


class _TareAccumulator:
    """Averages the next ``count`` wrenches (before bias) into a new bias."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.means = [0.0] * AXIS_COUNT
        self.seen = 0

    def add(self, wrench: Sequence[float]) -> tuple[float, ...] | None:
        """Sum of w / count (stays finite for finite wrenches); the mean once ``count`` were added."""
        for i, v in enumerate(wrench):
            self.means[i] += v / self.count
        self.seen += 1
        return tuple(self.means) if self.seen >= self.count else None


class SensorDecoder:
    """Frames of one sensor (at ``base_id``) -> checked samples; counts every rejection.

    ``rate_hz`` is the sample rate (0 or None: the profile's); the frames of one sample must have
    receive times within ``profile.assembly_window / rate_hz`` s of its first frame.
    """

    def __init__(self, handle: str, profile: Profile, base_id: int, matrix=IDENTITY,
                 rate_hz: float | None = None) -> None:
        self.handle = handle
        self.profile = profile
        self.base_id = base_id
        self.counters = SensorCounters()
        self.bias: tuple[float, ...] = (0.0,) * AXIS_COUNT
        self.overload_active = False
        self.last_status: int | None = None
        self._matrix = None if matrix == IDENTITY else tuple(tuple(r) for r in matrix)
        self._tare: _TareAccumulator | None = None
        self._frames = [(f.dlc, tuple((s.name, s.codec.unpack_from, s.start, s.scale / s.divisor, s.offset)
                                      for s in f.signals))
                        for f in profile.frames]
        self._last_index = len(profile.frames) - 1
        self.window = profile.assembly_window / (rate_hz or profile.rate_hz)
        self._partial: dict[str, float] = {}
        self._next_index = 0
        self._first_time = 0.0
        self._last_counter: int | None = None
        self._run: tuple[int, int] | None = None   # (last counter, length) of consecutive out-of-order samples

    @property
    def frame_ids(self) -> list[int]:
        """CAN ID of each frame of a sample, in profile order."""
        return [self.base_id + f.offset for f in self.profile.frames]

    @property
    def tare_pending(self) -> bool:
        return self._tare is not None

    def request_tare(self, samples: int) -> None:
        """Average the next ``samples`` valid samples (bias removed first) and use them as bias."""
        if samples < 1:
            raise ValueError('tare needs at least one sample')
        self._tare = _TareAccumulator(samples)

    def cancel_tare(self) -> None:
        self._tare = None

    def set_bias(self, bias: Sequence[float]) -> None:
        self.bias = tuple(float(b) for b in bias)

    def feed(self, index: int, data: bytes, timestamp: float) -> Sample | None:
        """Feed frame number ``index`` (in profile order) of this sensor; a Sample when one closes."""
        counters = self.counters
        counters.frames += 1
        if not math.isfinite(timestamp):
            counters.bad_stamp += 1
            self._discard()
            return None
        dlc, signals = self._frames[index]
        if len(data) != dlc:
            counters.bad_dlc += 1
            self._discard()
            return None
        if index > 0 and index == self._next_index and not 0.0 <= timestamp - self._first_time <= self.window:
            counters.incomplete += 1          # the partial sample: its later frames were lost
            self._next_index = 0              # and this frame belongs to another sample (joined mid-way below)
        if index != self._next_index:
            if index != 0:
                if self._next_index != _DISCARDING:
                    counters.incomplete += 1
                self._discard()
                return None
            if self._next_index > 0:
                counters.incomplete += 1
            self._reset()
        if index == 0:
            self._first_time = timestamp
        partial = self._partial
        for name, unpack, start, factor, offset in signals:
            value = unpack(data, start)[0] * factor + offset
            if not math.isfinite(value):
                counters.nonfinite += 1
                self._discard()
                return None
            partial[name] = value
        if index != self._last_index:
            self._next_index = index + 1
            return None
        self._reset()
        return self._close(partial, timestamp)

    def _reset(self) -> None:
        self._partial = {}
        self._next_index = 0

    def _discard(self) -> None:
        """Drop the partial sample; frames until the next first frame are ignored (counted once)."""
        self._partial = {}
        self._next_index = _DISCARDING

    def _close(self, values: Mapping[str, float], timestamp: float) -> Sample | None:
        profile, counters = self.profile, self.counters
        number = None
        if profile.counter_signal is not None:
            number = int(values[profile.counter_signal])
            if self._last_counter is not None:
                step = _counter_step(self._last_counter, number, profile.counter_modulus)
                if step > 0:
                    counters.missed += step - 1
                    self._run = None
                elif self._resynchronised(number):
                    counters.resyncs += 1
                else:
                    counters.out_of_order += 1
                    return None
            self._last_counter = number
        if profile.status_signal is not None:
            status = int(values[profile.status_signal])
            self.last_status = status
            if status & profile.error_mask:
                counters.status_error += 1
                return None
            if status & profile.overload_mask:
                return self._overloaded()
        raw = [values[a] for a in profile.axes]
        if profile.full_scale is not None and any(abs(v) > fs for v, fs in zip(raw, profile.full_scale)):
            return self._overloaded()
        self.overload_active = False
        wrench = raw if self._matrix is None else [sum(m * v for m, v in zip(row, raw)) for row in self._matrix]
        if not all(map(math.isfinite, wrench)):
            counters.nonfinite += 1
            return None
        if self._tare is not None:
            done = self._tare.add(wrench)
            if done is not None:
                self.bias = done
                self._tare = None
        out = tuple(w - b for w, b in zip(wrench, self.bias))
        if not all(map(math.isfinite, out)):
            counters.nonfinite += 1
            return None
        counters.samples += 1
        return Sample(self.handle, out, timestamp, number)

    def _resynchronised(self, number: int) -> bool:
        """Count an out-of-order sample into the current run; True when the run reaches
        ``profile.counter_resync`` samples that advance among themselves (a rebooted device)."""
        modulus = self.profile.counter_modulus
        run = self._run
        length = run[1] + 1 if run is not None and _counter_step(run[0], number, modulus) > 0 else 1
        if length >= self.profile.counter_resync:
            self._run = None
            return True
        self._run = (number, length)
        return False

    def _overloaded(self) -> None:
        self.counters.overload += 1
        self.overload_active = True
        return None


@dataclass
class BusCounters:
    """Frames of the bus that belong to no sensor, and bus-level events."""

    frames: int = 0
    unknown_id: int = 0
    error_frames: int = 0
    commands_seen: int = 0      # host commands (start/stop/request) seen on the bus, e.g. in a log


class BusDecoder:
    """Routes the frames of one bus to the sensor decoders by arbitration ID."""

    def __init__(self, sensors: Iterable[SensorDecoder]) -> None:
        self.sensors = {s.handle: s for s in sensors}
        self.counters = BusCounters()
        self._routes: dict[int, tuple[SensorDecoder, int]] = {}
        self._commands: set[int] = set()
        for sensor in self.sensors.values():
            flag = EXTENDED_FLAG if sensor.profile.extended_ids else 0
            for index, can_id in enumerate(sensor.frame_ids):
                self._claim(can_id | flag, sensor)
                self._routes[can_id | flag] = (sensor, index)
            for command in sensor.profile.commands.values():
                self._commands.add((sensor.base_id + command.offset) | flag)
        clash = self._commands & set(self._routes)
        if clash:
            raise CanProfileError('base_id', f'command IDs {sorted(hex(i & ~EXTENDED_FLAG) for i in clash)} '
                                             'collide with data frames')

    def _claim(self, can_id: int, sensor: SensorDecoder) -> None:
        if can_id in self._routes:
            other = self._routes[can_id][0].handle
            raise CanProfileError(f'{sensor.handle}.base_id',
                                  f'CAN ID {can_id & ~EXTENDED_FLAG:#x} is already used by {other}')

    def feed(self, arbitration_id: int, data: bytes, timestamp: float, is_error_frame: bool = False,
             is_remote_frame: bool = False, is_extended_id: bool = False) -> Sample | None:
        """One received frame (receive time in s) -> a Sample when it closes one, else None (counted).

        A frame reaches only sensors whose profile uses its kind of ID (11-bit, or 29-bit extended).
        """
        counters = self.counters
        counters.frames += 1
        if is_error_frame:
            counters.error_frames += 1
            return None
        key = arbitration_id | EXTENDED_FLAG if is_extended_id else arbitration_id
        route = None if is_remote_frame else self._routes.get(key)
        if route is None:
            if key in self._commands:
                counters.commands_seen += 1
            else:
                counters.unknown_id += 1
            return None
        return route[0].feed(route[1], data, timestamp)

    def feed_message(self, msg) -> Sample | None:
        """Same as feed() for a python-can ``can.Message``."""
        return self.feed(msg.arbitration_id, msg.data, msg.timestamp, msg.is_error_frame, msg.is_remote_frame,
                         msg.is_extended_id)
