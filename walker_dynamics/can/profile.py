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

from .errors import CanProfileError

#: signal type name -> (struct code, size in bytes, is_float)
SIGNAL_TYPES: dict[str, tuple[str, int, bool]] = {
    'int8': ('b', 1, False), 'uint8': ('B', 1, False),
    'int16': ('h', 2, False), 'uint16': ('H', 2, False),
    'int32': ('i', 4, False), 'uint32': ('I', 4, False),
    'float32': ('f', 4, True), 'float64': ('d', 8, True),
}
BYTE_ORDERS = {'little_endian': '<', 'big_endian': '>'}
MODES = ('stream', 'poll')
AXIS_COUNT = 6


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
    calibration: tuple[tuple[float, ...], ...] | None = None
    full_scale: tuple[float, ...] | None = None
    source: str = ''
    signals: Mapping[str, SignalSpec] = field(default_factory=dict)

    @classmethod
    def from_yaml(cls, path: str | Path) -> 'Profile':
        """Read a profile file; a ``dbc`` entry is resolved relative to the file."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise CanProfileError('profile', f'cannot read {path}: {exc}') from exc
        return cls.from_mapping(data, base_dir=path.parent)

    @classmethod
    def from_mapping(cls, data: Any, base_dir: Path | None = None) -> 'Profile':
        """Validate a profile mapping (as read from YAML); raises CanProfileError naming the key."""
        if not isinstance(data, Mapping):
            raise CanProfileError('profile', 'must be a mapping')
        constants = _constants(data.get('constants', {}))
        dbc = _load_dbc(data['dbc'], base_dir) if data.get('dbc') else None
        frames = tuple(_frame(i, f, constants, dbc) for i, f in enumerate(_list(data, 'frames')))
        if not frames:
            raise CanProfileError('frames', 'at least one frame is required')
        offsets = [f.offset for f in frames]
        if len(set(offsets)) != len(offsets):
            raise CanProfileError('frames', 'two frames share an offset')
        signals: dict[str, SignalSpec] = {}
        for i, frame in enumerate(frames):
            for sig in frame.signals:
                if sig.name in signals:
                    raise CanProfileError(f'frames[{i}].signals', f'duplicate signal {sig.name!r}')
                signals[sig.name] = sig
        axes = tuple(str(a) for a in _list(data, 'axes'))
        if len(axes) != AXIS_COUNT:
            raise CanProfileError('axes', f'needs {AXIS_COUNT} signal names, got {len(axes)}')
        for axis in axes:
            if axis not in signals:
                raise CanProfileError('axes', f'unknown signal {axis!r}')
        mode = str(data.get('mode', ''))
        if mode not in MODES:
            raise CanProfileError('mode', f'must be one of {MODES}, got {mode!r}')
        rate_hz = _positive(data, 'rate_hz')
        commands = {str(k): _command(f'commands.{k}', v) for k, v in dict(data.get('commands') or {}).items()}
        required = ('request',) if mode == 'poll' else ('start', 'stop')
        for key in required:
            if key not in commands:
                raise CanProfileError(f'commands.{key}', f'required in mode {mode!r}')
        status = data.get('status') or {}
        status_signal = status.get('signal')
        if status_signal is not None and status_signal not in signals:
            raise CanProfileError('status.signal', f'unknown signal {status_signal!r}')
        counter = data.get('sample_counter') or {}
        counter_signal = counter.get('signal')
        if counter_signal is not None and counter_signal not in signals:
            raise CanProfileError('sample_counter.signal', f'unknown signal {counter_signal!r}')
        modulus = int(counter.get('modulus', 0))
        if counter_signal is not None and modulus < 2:
            raise CanProfileError('sample_counter.modulus', 'must be >= 2')
        calibration = data.get('calibration')
        full_scale = data.get('full_scale')
        return cls(
            name=str(data.get('name', 'unnamed')), mode=mode, rate_hz=rate_hz,
            bitrate=int(data.get('bitrate', 1_000_000)), frames=frames, axes=axes,
            commands=commands, status_signal=status_signal,
            overload_mask=int(status.get('overload_mask', 0)),
            error_mask=int(status.get('error_mask', 0)),
            counter_signal=counter_signal, counter_modulus=modulus,
            calibration=None if calibration is None else validate_matrix('calibration', calibration),
            full_scale=None if full_scale is None else _six_positive('full_scale', full_scale),
            source=str(data.get('source', '')), signals=signals)

    def ids(self, base_id: int) -> set[int]:
        """Every CAN ID this sensor uses (frames and commands) at ``base_id``."""
        return {base_id + f.offset for f in self.frames} | {base_id + c.offset for c in self.commands.values()}

    def axis_resolution(self) -> tuple[float, ...]:
        """Quantisation step of each axis as sent (N, N·m or gauge units; 0 for floats)."""
        return tuple(self.signals[a].resolution for a in self.axes)


def validate_matrix(name: str, rows: Any) -> tuple[tuple[float, ...], ...]:
    """A 6x6 matrix of finite numbers, given as 6 rows of 6 or as 36 numbers row-major."""
    try:
        flat = np.asarray(rows, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise CanProfileError(name, f'not a matrix of numbers: {exc}') from exc
    if flat.size != AXIS_COUNT * AXIS_COUNT:
        raise CanProfileError(name, f'needs 36 numbers (6x6 row-major), got {flat.size}')
    if not np.all(np.isfinite(flat)):
        raise CanProfileError(name, 'contains a non-finite number')
    return tuple(tuple(float(v) for v in flat[r * 6:(r + 1) * 6]) for r in range(6))


def _six_positive(name: str, values: Any) -> tuple[float, ...]:
    vals = tuple(float(v) for v in values)
    if len(vals) != AXIS_COUNT or not all(math.isfinite(v) and v > 0 for v in vals):
        raise CanProfileError(name, 'needs 6 positive finite numbers')
    return vals


def _list(data: Mapping, key: str) -> list:
    value = data.get(key)
    if not isinstance(value, list):
        raise CanProfileError(key, 'must be a list')
    return value


def _positive(data: Mapping, key: str) -> float:
    try:
        value = float(data.get(key))
    except (TypeError, ValueError) as exc:
        raise CanProfileError(key, 'must be a number') from exc
    if not (math.isfinite(value) and value > 0):
        raise CanProfileError(key, f'must be > 0, got {value}')
    return value


def _constants(data: Any) -> dict[str, float]:
    if not isinstance(data, Mapping):
        raise CanProfileError('constants', 'must be a mapping of name -> number')
    out = {}
    for key, value in data.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value == 0:
            raise CanProfileError(f'constants.{key}', 'must be a finite non-zero number')
        out[str(key)] = float(value)
    return out


def _number(name: str, value: Any, constants: Mapping[str, float]) -> float:
    """A number, or the name of an entry of ``constants``."""
    if isinstance(value, str):
        if value not in constants:
            raise CanProfileError(name, f'unknown constant {value!r}')
        return constants[value]
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CanProfileError(name, f'must be a finite number or a constant name, got {value!r}')
    return float(value)


def _command(name: str, data: Any) -> CommandSpec:
    try:
        payload = bytes(int(b) for b in data['data'])
        offset = int(data['offset'])
    except (KeyError, TypeError, ValueError) as exc:
        raise CanProfileError(name, f'needs offset and data bytes: {exc}') from exc
    if len(payload) > 8:
        raise CanProfileError(name, 'more than 8 data bytes')
    return CommandSpec(offset=offset, data=payload)


def _frame(i: int, data: Any, constants: Mapping[str, float], dbc: Any) -> FrameSpec:
    name = f'frames[{i}]'
    if not isinstance(data, Mapping) or 'offset' not in data:
        raise CanProfileError(name, 'needs an offset')
    if 'message' in data:
        if dbc is None:
            raise CanProfileError(f'{name}.message', 'the profile has no dbc')
        return _frame_from_dbc(name, int(data['offset']), str(data['message']), dbc)
    signals = []
    for j, sig in enumerate(data.get('signals') or []):
        sname = f'{name}.signals[{j}]'
        if sig.get('type') not in SIGNAL_TYPES:
            raise CanProfileError(f'{sname}.type', f'must be one of {sorted(SIGNAL_TYPES)}')
        order = sig.get('byte_order', 'little_endian')
        if order not in BYTE_ORDERS:
            raise CanProfileError(f'{sname}.byte_order', f'must be one of {sorted(BYTE_ORDERS)}')
        signals.append(SignalSpec(
            name=str(sig.get('name', '')), start=int(sig.get('start', -1)), type=sig['type'],
            byte_order=order, scale=_number(f'{sname}.scale', sig.get('scale', 1.0), constants),
            divisor=_number(f'{sname}.divisor', sig.get('divisor', 1.0), constants),
            offset=_number(f'{sname}.offset', sig.get('offset', 0.0), constants)))
    dlc = int(data.get('dlc', max((s.end for s in signals), default=0)))
    return _checked_frame(name, int(data['offset']), dlc, signals)


def _checked_frame(name: str, offset: int, dlc: int, signals: list[SignalSpec]) -> FrameSpec:
    if not signals:
        raise CanProfileError(f'{name}.signals', 'at least one signal is required')
    if not 0 < dlc <= 8:
        raise CanProfileError(f'{name}.dlc', f'must be 1..8, got {dlc}')
    used: set[int] = set()
    for sig in signals:
        if not sig.name:
            raise CanProfileError(f'{name}.signals', 'a signal has no name')
        if sig.start < 0 or sig.end > dlc:
            raise CanProfileError(f'{name}.signals.{sig.name}', f'bytes {sig.start}..{sig.end} outside dlc {dlc}')
        span = set(range(sig.start, sig.end))
        if span & used:
            raise CanProfileError(f'{name}.signals.{sig.name}', 'overlaps another signal')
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
        raise CanProfileError('dbc', f'cannot load {path}: {exc}') from exc


def _frame_from_dbc(name: str, offset: int, message: str, dbc: Any) -> FrameSpec:
    """Compile a DBC message (cantools) into byte-aligned struct signals for the hot path."""
    try:
        msg = dbc.get_message_by_name(message)
    except KeyError as exc:
        raise CanProfileError(f'{name}.message', f'{message!r} not in the DBC') from exc
    signals = []
    for sig in msg.signals:
        if sig.byte_order == 'little_endian':
            aligned, start = sig.start % 8 == 0, sig.start // 8
        else:
            aligned, start = sig.start % 8 == 7, sig.start // 8
        kind = ('float' if sig.is_float else ('int' if sig.is_signed else 'uint')) + str(sig.length)
        if not aligned or kind not in SIGNAL_TYPES:
            raise CanProfileError(f'{name}.message.{sig.name}',
                                  'only byte-aligned 8/16/32/64-bit signals are supported')
        signals.append(SignalSpec(name=sig.name, start=start, type=kind, byte_order=sig.byte_order,
                                  scale=float(sig.scale), offset=float(sig.offset)))
    return _checked_frame(name, offset, msg.length, signals)
