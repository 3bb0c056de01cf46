"""Load-cell CAN protocol profiles: the wire protocol as data (YAML, optionally a DBC via cantools).

A profile describes one sensor relative to its base CAN ID: the frames of one sample (in the order
the device sends them; the last frame closes a sample), the signals in each frame, which signals are
the six axes, an optional status field, an optional sample counter, an optional 6x6 calibration
matrix (raw gauges -> wrench) and the commands (start/stop streaming, poll request).
Values are physical after ``raw * scale / divisor + offset`` (N, N·m, or gauge units before the
calibration matrix).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from . import profile_keys as keys
from .errors import InvalidProfileKeyError
from .profile_keys import AXIS_COUNT

#: signal type name -> (struct code, size in bytes, is_float)
SIGNAL_TYPES: dict[str, tuple[str, int, bool]] = {
    'int8': ('b', 1, False), 'uint8': ('B', 1, False),
    'int16': ('h', 2, False), 'uint16': ('H', 2, False),
    'int32': ('i', 4, False), 'uint32': ('I', 4, False),
    'float32': ('f', 4, True), 'float64': ('d', 8, True),
}
BYTE_ORDERS = {'little_endian': '<', 'big_endian': '>'}
MODES = ('stream', 'poll')
MAX_STANDARD_ID = 0x7FF        # 11-bit CAN IDs
MAX_EXTENDED_ID = 0x1FFFFFFF   # 29-bit CAN IDs
TOP_LEVEL_KEYS = ('name', 'source', 'mode', 'rate_hz', 'bitrate', 'constants', 'dbc', 'frames', 'axes', 'status',
                  'sample_counter', 'calibration', 'full_scale', 'commands', 'extended_ids', 'assembly_window')


@dataclass(frozen=True)
class SignalSpec:
    """One byte-aligned signal: ``value = raw * scale / divisor + offset``."""

    name: str
    start: int          # first byte in the payload
    type: str           # a key of SIGNAL_TYPES
    byte_order: str     # 'little_endian' | 'big_endian'
    scale: float = 1.0
    divisor: float = 1.0
    offset: float = 0.0

    @property
    def codec(self) -> struct.Struct:
        """The struct that packs/unpacks the raw value."""
        return struct.Struct(BYTE_ORDERS[self.byte_order] + SIGNAL_TYPES[self.type][0])

    @property
    def is_float(self) -> bool:
        return SIGNAL_TYPES[self.type][2]

    @property
    def resolution(self) -> float:
        """Smallest step of the physical value (0 for floats: relative float32 rounding applies)."""
        return 0.0 if self.is_float else abs(self.scale / self.divisor)

    @property
    def end(self) -> int:
        return self.start + SIGNAL_TYPES[self.type][1]


@dataclass(frozen=True)
class FrameSpec:
    """One CAN frame of a sample, at ``base_id + offset``."""

    offset: int
    dlc: int
    signals: tuple[SignalSpec, ...]


@dataclass(frozen=True)
class CommandSpec:
    """A command frame the host sends, at ``base_id + offset``."""

    offset: int
    data: bytes


@dataclass(frozen=True)
class Profile:
    """A validated protocol profile (see module docstring)."""

    name: str
    mode: str
    rate_hz: float
    bitrate: int
    frames: tuple[FrameSpec, ...]
    axes: tuple[str, ...]
    commands: Mapping[str, CommandSpec]
    status_signal: str | None = None
    overload_mask: int = 0
    error_mask: int = 0
    counter_signal: str | None = None
    counter_modulus: int = 0
    counter_resync: int = 3              # consecutive out-of-order samples that resynchronise the counter
    calibration: tuple[tuple[float, ...], ...] | None = None
    full_scale: tuple[float, ...] | None = None
    extended_ids: bool = False           # frames and commands use 29-bit IDs
    assembly_window: float = 0.5         # sample periods: receive times of one sample's frames may span this
    source: str = ''
    signals: Mapping[str, SignalSpec] = field(default_factory=dict)

    @classmethod
    def from_yaml(cls, path: str | Path) -> 'Profile':
        """Read a profile file; a ``dbc`` entry is resolved relative to the file."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise InvalidProfileKeyError('profile', f'cannot read {path}: {exc}') from exc
        return cls.from_mapping(data, base_dir=path.parent)

    @classmethod
    def from_mapping(cls, data: Any, base_dir: Path | None = None) -> 'Profile':
        """Validate a profile mapping (as read from YAML); raises InvalidProfileKeyError naming the key.

        Every key is type-checked (an unknown key is a typo); no other exception escapes.
        """
        data = keys.mapping('profile', data, TOP_LEVEL_KEYS)
        extended = keys.boolean('extended_ids', data.get('extended_ids', False))
        max_id = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
        constants = keys.constants(data.get('constants', {}))
        dbc = _load_dbc(keys.text('dbc', data['dbc']), base_dir) if data.get('dbc') is not None else None
        frames = tuple(_frame(f'frames[{i}]', f, constants, dbc, max_id)
                       for i, f in enumerate(keys.list_of('frames', data.get('frames'))))
        if not frames:
            raise InvalidProfileKeyError('frames', 'at least one frame is required')
        offsets = [f.offset for f in frames]
        if len(set(offsets)) != len(offsets):
            raise InvalidProfileKeyError('frames', 'two frames share an offset')
        signals: dict[str, SignalSpec] = {}
        for i, frame in enumerate(frames):
            for j, sig in enumerate(frame.signals):
                if sig.name in signals:
                    raise InvalidProfileKeyError(f'frames[{i}].signals[{j}].name', f'duplicate signal {sig.name!r}')
                signals[sig.name] = sig
        status = keys.mapping('status', keys.or_empty(data.get('status')), ('signal', 'overload_mask', 'error_mask'))
        status_signal = _role_signal('status', status, signals)
        overload_mask = keys.integer('status.overload_mask', status.get('overload_mask', 0), 0)
        error_mask = keys.integer('status.error_mask', status.get('error_mask', 0), 0)
        if overload_mask & error_mask:
            raise InvalidProfileKeyError('status.error_mask', 'shares bits with overload_mask')
        counter = keys.mapping('sample_counter', keys.or_empty(data.get('sample_counter')),
                               ('signal', 'modulus', 'resync_after'))
        counter_signal = _role_signal('sample_counter', counter, signals)
        modulus = keys.integer('sample_counter.modulus', counter.get('modulus', 0), 0)
        if counter_signal is not None and modulus < 2:
            raise InvalidProfileKeyError('sample_counter.modulus', f'must be >= 2, got {modulus}')
        if counter_signal is not None and counter_signal == status_signal:
            raise InvalidProfileKeyError('sample_counter.signal', 'is the status signal')
        axes = _axes(data.get('axes'), signals, {status_signal, counter_signal} - {None})
        mode = keys.choice('mode', data.get('mode'), MODES)
        commands_data = keys.mapping('commands', keys.or_empty(data.get('commands')), None)
        commands = {name: _command(f'commands.{name}', value, max_id) for name, value in commands_data.items()}
        required = ('request',) if mode == 'poll' else ('start', 'stop')
        for key in required:
            if key not in commands:
                raise InvalidProfileKeyError(f'commands.{key}', f'required in mode {mode!r}')
        calibration = data.get('calibration')
        full_scale = data.get('full_scale')
        return cls(
            name=keys.text('name', data.get('name', 'unnamed')), mode=mode,
            rate_hz=keys.positive('rate_hz', data.get('rate_hz')),
            bitrate=keys.integer('bitrate', data.get('bitrate', 1_000_000), 1), frames=frames, axes=axes,
            commands=commands, status_signal=status_signal, overload_mask=overload_mask, error_mask=error_mask,
            counter_signal=counter_signal, counter_modulus=modulus,
            counter_resync=keys.integer('sample_counter.resync_after', counter.get('resync_after', 3), 1),
            calibration=None if calibration is None else validate_matrix('calibration', calibration),
            full_scale=None if full_scale is None else keys.six_positive('full_scale', full_scale),
            extended_ids=extended,
            assembly_window=keys.fraction('assembly_window', data.get('assembly_window', 0.5)),
            source=keys.text('source', data.get('source', '')), signals=signals)

    def ids(self, base_id: int) -> set[int]:
        """Every CAN ID this sensor uses (frames and commands) at ``base_id``."""
        return {base_id + f.offset for f in self.frames} | {base_id + c.offset for c in self.commands.values()}

    def axis_resolution(self) -> tuple[float, ...]:
        """Quantisation step of each axis as sent (N, N·m or gauge units; 0 for floats)."""
        return tuple(self.signals[a].resolution for a in self.axes)


def validate_matrix(name: str, rows: Any) -> tuple[tuple[float, ...], ...]:
    """A non-singular 6x6 matrix of finite numbers, given as 6 rows of 6 or as 36 numbers row-major."""
    if isinstance(rows, (str, bytes, Mapping)) or keys.has_bool(rows):
        raise InvalidProfileKeyError(name, 'not a matrix of numbers')
    try:
        flat = np.asarray(rows, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise InvalidProfileKeyError(name, f'not a matrix of numbers: {exc}') from exc
    if flat.size != AXIS_COUNT * AXIS_COUNT:
        raise InvalidProfileKeyError(name, f'needs 36 numbers (6x6 row-major), got {flat.size}')
    if not np.all(np.isfinite(flat)):
        raise InvalidProfileKeyError(name, 'contains a non-finite number')
    matrix = flat.reshape(AXIS_COUNT, AXIS_COUNT)
    if np.linalg.matrix_rank(matrix) < AXIS_COUNT:
        raise InvalidProfileKeyError(name, 'is singular (an axis would be lost)')
    return tuple(tuple(float(v) for v in row) for row in matrix)


def _axes(value: Any, signals: Mapping[str, SignalSpec], reserved: set[str]) -> tuple[str, ...]:
    """Six distinct data signals in wrench order (not the status or counter field)."""
    axes = tuple(keys.text(f'axes[{i}]', a) for i, a in enumerate(keys.list_of('axes', value)))
    if len(axes) != AXIS_COUNT:
        raise InvalidProfileKeyError('axes', f'needs {AXIS_COUNT} signal names, got {len(axes)}')
    for i, axis in enumerate(axes):
        if axis not in signals:
            raise InvalidProfileKeyError(f'axes[{i}]', f'unknown signal {axis!r}')
        if axis in reserved:
            raise InvalidProfileKeyError(f'axes[{i}]', f'{axis!r} is the status or sample counter field')
        if axis in axes[:i]:
            raise InvalidProfileKeyError(f'axes[{i}]', f'{axis!r} appears twice')
    return axes


def _role_signal(key: str, data: Mapping, signals: Mapping[str, SignalSpec]) -> str | None:
    """The integer signal named by ``<key>.signal`` (status, sample counter), or None."""
    name = data.get('signal')
    if name is None:
        return None
    name = keys.text(f'{key}.signal', name)
    if name not in signals:
        raise InvalidProfileKeyError(f'{key}.signal', f'unknown signal {name!r}')
    if signals[name].is_float:
        raise InvalidProfileKeyError(f'{key}.signal', f'{name!r} must be an integer signal')
    return name


def _command(key: str, data: Any, max_id: int) -> CommandSpec:
    data = keys.mapping(key, data, ('offset', 'data'))
    if 'offset' not in data or 'data' not in data:
        raise InvalidProfileKeyError(key, 'needs offset and data')
    payload = bytes(keys.integer(f'{key}.data[{i}]', b, 0, 255)
                    for i, b in enumerate(keys.list_of(f'{key}.data', data['data'])))
    if len(payload) > 8:
        raise InvalidProfileKeyError(f'{key}.data', 'more than 8 data bytes')
    return CommandSpec(offset=keys.integer(f'{key}.offset', data['offset'], 0, max_id), data=payload)


def _frame(name: str, data: Any, constants: Mapping[str, float], dbc: Any, max_id: int) -> FrameSpec:
    data = keys.mapping(name, data, ('offset', 'dlc', 'signals', 'message'))
    if 'offset' not in data:
        raise InvalidProfileKeyError(f'{name}.offset', 'required')
    offset = keys.integer(f'{name}.offset', data['offset'], 0, max_id)
    if 'message' in data:
        if dbc is None:
            raise InvalidProfileKeyError(f'{name}.message', 'the profile has no dbc')
        for key in ('dlc', 'signals'):
            if key in data:
                raise InvalidProfileKeyError(f'{name}.{key}', 'not allowed with message (the DBC defines it)')
        return _frame_from_dbc(name, offset, keys.text(f'{name}.message', data['message']), dbc)
    if 'signals' not in data:
        raise InvalidProfileKeyError(f'{name}.signals', 'required (or a message of the dbc)')
    signals = [_signal(f'{name}.signals[{j}]', sig, constants)
               for j, sig in enumerate(keys.list_of(f'{name}.signals', data['signals']))]
    dlc = data.get('dlc', max((s.end for s in signals), default=0))
    return _checked_frame(name, offset, keys.integer(f'{name}.dlc', dlc, 1, 8), signals)


def _signal(name: str, data: Any, constants: Mapping[str, float]) -> SignalSpec:
    data = keys.mapping(name, data, ('name', 'start', 'type', 'byte_order', 'scale', 'divisor', 'offset'))
    kind = keys.choice(f'{name}.type', data.get('type'), SIGNAL_TYPES)
    order = keys.choice(f'{name}.byte_order', data.get('byte_order', 'little_endian'), BYTE_ORDERS)
    scale = keys.number(f'{name}.scale', data.get('scale', 1.0), constants)
    divisor = keys.number(f'{name}.divisor', data.get('divisor', 1.0), constants)
    for key, value in (('scale', scale), ('divisor', divisor)):
        if value == 0:
            raise InvalidProfileKeyError(f'{name}.{key}', 'must be non-zero')
    if not (math.isfinite(scale / divisor) and scale / divisor != 0):
        raise InvalidProfileKeyError(f'{name}.scale', f'scale / divisor = {scale / divisor} is not a usable factor')
    label = keys.text(f'{name}.name', data.get('name'))
    if not label:
        raise InvalidProfileKeyError(f'{name}.name', 'must not be empty')
    return SignalSpec(name=label, start=keys.integer(f'{name}.start', data.get('start'), 0, 7), type=kind,
                      byte_order=order, scale=scale, divisor=divisor,
                      offset=keys.number(f'{name}.offset', data.get('offset', 0.0), constants))


def _checked_frame(name: str, offset: int, dlc: int, signals: list[SignalSpec]) -> FrameSpec:
    if not signals:
        raise InvalidProfileKeyError(f'{name}.signals', 'at least one signal is required')
    used: set[int] = set()
    for j, sig in enumerate(signals):
        if sig.end > dlc:
            raise InvalidProfileKeyError(f'{name}.signals[{j}].start',
                                         f'bytes {sig.start}..{sig.end} outside dlc {dlc}')
        span = set(range(sig.start, sig.end))
        if span & used:
            raise InvalidProfileKeyError(f'{name}.signals[{j}].start', f'{sig.name!r} overlaps another signal')
        used |= span
    return FrameSpec(offset=offset, dlc=dlc, signals=tuple(signals))


def _load_dbc(filename: str, base_dir: Path | None) -> Any:
    import cantools
    path = Path(filename)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    try:
        return cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise InvalidProfileKeyError('dbc', f'cannot load {path}: {exc}') from exc


def _frame_from_dbc(name: str, offset: int, message: str, dbc: Any) -> FrameSpec:
    """Compile a DBC message (cantools) into byte-aligned struct signals for the hot path."""
    try:
        msg = dbc.get_message_by_name(message)
    except KeyError as exc:
        raise InvalidProfileKeyError(f'{name}.message', f'{message!r} not in the DBC') from exc
    signals = []
    for sig in msg.signals:
        if sig.byte_order == 'little_endian':
            aligned, start = sig.start % 8 == 0, sig.start // 8
        else:
            aligned, start = sig.start % 8 == 7, sig.start // 8
        kind = ('float' if sig.is_float else ('int' if sig.is_signed else 'uint')) + str(sig.length)
        if not aligned or kind not in SIGNAL_TYPES:
            raise InvalidProfileKeyError(f'{name}.message.{sig.name}',
                                         'only byte-aligned 8/16/32/64-bit signals are supported')
        signals.append(SignalSpec(name=sig.name, start=start, type=kind, byte_order=sig.byte_order,
                                  scale=float(sig.scale), offset=float(sig.offset)))
    return _checked_frame(name, offset, msg.length, signals)
