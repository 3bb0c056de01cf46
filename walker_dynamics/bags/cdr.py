"""Fast decoding of the CDR bytes of the high-rate inputs, ``geometry_msgs/msg/WrenchStamped`` and
``nav_msgs/msg/Odometry`` (ROS-free).

The layout comes from the message definition (``bags.cdr_layout``; by default rosbags' Jazzy type
store, made at the first use; the nodes pass rclpy's own): header.stamp.sec (int32), .nanosec
(uint32), header.frame_id (uint32 length n including the NUL, n bytes), padding, wrench.force.x/y/z,
wrench.torque.x/y/z (6 float64), after the 4-byte encapsulation header (0x0000 CDR big endian, 0x0001
little endian, 2 option bytes). A WrenchDecoder refuses at its construction a definition that is not
this (LayoutError).

An Odometry is read the same way (``OdometryDecoder``: two strings, header.frame_id and child_frame_id,
then the pose, its covariance, the twist and its covariance as float64).

``WrenchDecoder.decode`` (and ``OdometryDecoder.decode``) returns None for anything it is not sure about
(another encapsulation, a string without its NUL or with an embedded one, invalid UTF-8, a frame_id longer
than 4 kB, too few bytes): the caller then lets rclpy decide (``walker_dynamics.interface.messages.wrench_sample``,
``odometry_measurement``), so the fast path never accepts bytes that rclpy would read differently.
"""
from __future__ import annotations

import functools
import struct
from typing import NamedTuple, Optional

import numpy as np

from walker_dynamics.bags.cdr_layout import Definitions, LayoutError, message_layout, typestore_definitions

WRENCH_STAMPED = 'geometry_msgs/msg/WrenchStamped'
WRENCH_FIELDS = ('encapsulation', 'header.stamp.sec', 'header.stamp.nanosec', 'header.frame_id',
                 *(f'wrench.{part}.{axis}' for part in ('force', 'torque') for axis in 'xyz'))
"""The leaves a WrenchDecoder reads, in the order of the definition."""
HEADER_FIELDS = ('encapsulation', 'stamp.sec', 'stamp.nanosec', 'frame_id')
"""The leaves of std_msgs/Header that ``header_stamps`` reads the stamp from."""
MAX_FRAME_ID = 4096
"""Bytes of a frame_id (with its NUL) beyond which the fast paths leave a message to rclpy."""
ODOMETRY = 'nav_msgs/msg/Odometry'
ODOMETRY_FIELDS = ('encapsulation', 'header.stamp.sec', 'header.stamp.nanosec', 'header.frame_id', 'child_frame_id',
                   *(f'pose.pose.position.{axis}' for axis in 'xyz'),
                   *(f'pose.pose.orientation.{axis}' for axis in 'xyzw'), 'pose.covariance',
                   *(f'twist.twist.{part}.{axis}' for part in ('linear', 'angular') for axis in 'xyz'),
                   'twist.covariance')
"""The leaves an OdometryDecoder reads, in the order of the definition."""
WRENCH_BYTES = 6 * struct.calcsize('<d')
"""Bytes of the wrench's 6 float64 (what WrenchDecoder checks the definition has)."""
_BYTE_ORDER = {b'\x00\x01': '<', b'\x00\x00': '>'}  # CDR little / big endian encapsulation ids
_LENGTH = {kind: struct.Struct(order + 'I') for kind, order in _BYTE_ORDER.items()}


class WrenchSample(NamedTuple):
    """One handle sample: header stamp (s), frame_id, (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m in that frame."""

    stamp: float
    frame_id: str
    wrench: tuple[float, float, float, float, float, float]


class WrenchOffsets(NamedTuple):
    """Where a serialized WrenchStamped holds its fields (bytes from the message's start): stamp sec
    and nanosec, the frame_id's length; the 6 float64 of the wrench follow the frame_id's bytes,
    aligned to ``wrench_align`` relative to the payload."""

    sec: int
    nanosec: int
    frame_id: int
    wrench_align: int


def stamp_seconds(sec: int, nanosec: int) -> float:
    """builtin_interfaces/Time fields → s."""
    return sec + nanosec * 1e-9


def stamp_parts(seconds: float) -> tuple[int, int]:
    """s → (sec, nanosec) of builtin_interfaces/Time, rounded to the nanosecond."""
    return divmod(int(round(seconds * 1e9)), 1_000_000_000)


def stamps_parts(seconds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s → (sec, nanosec) int64 arrays, element by element as ``stamp_parts``."""
    return np.divmod(np.rint(np.asarray(seconds, np.float64) * 1e9).astype(np.int64), 1_000_000_000)


@functools.lru_cache(maxsize=None)
def typestore_layouts() -> Definitions:
    """The definitions of rosbags' Jazzy type store (made once a process, at the first use)."""
    from walker_dynamics.bags.message_types import typestore
    return typestore_definitions(typestore())


class WrenchDecoder:
    """Decodes serialized WrenchStamped by the layout of ``definitions`` (LayoutError at construction
    if it is not WRENCH_FIELDS with a wrench of 6 float64)."""

    def __init__(self, definitions: Definitions):
        layout = message_layout(definitions, WRENCH_STAMPED).check(WRENCH_FIELDS)
        if any(layout.codes[name] != 'd' for name in WRENCH_FIELDS[4:]):
            raise LayoutError(f'{WRENCH_STAMPED}: the wrench is not 6 float64: {layout.format()}')
        self.definitions = definitions
        self.offsets = WrenchOffsets(*(layout.offsets[name] for name in WRENCH_FIELDS[1:4]), WRENCH_BYTES // 6)
        self._layouts: dict[tuple[bytes, int], struct.Struct] = {}

    def _layout(self, kind: bytes, length: int) -> struct.Struct:
        """The struct of messages whose frame_id has ``length`` bytes with its NUL (one per length)."""
        layout = self._layouts.get((kind, length))
        if layout is None:
            shape = {'header.frame_id': length - 1}
            layout = self._layouts[kind, length] = struct.Struct(
                message_layout(self.definitions, WRENCH_STAMPED, shape).format(_BYTE_ORDER[kind]))
        return layout

    def decode(self, data: bytes) -> Optional[WrenchSample]:
        """The sample in the CDR bytes of a WrenchStamped, or None if ``data`` is not plainly that layout."""
        kind = bytes(data[:2])  # hashable also when data is a bytearray or memoryview
        length_field = _LENGTH.get(kind)
        at = self.offsets.frame_id
        if length_field is None or len(data) < at + 4:
            return None
        (length,) = length_field.unpack_from(data, at)
        if length == 0 or length > MAX_FRAME_ID:
            return None
        layout = self._layout(kind, length)
        if len(data) < layout.size:
            return None
        fields = layout.unpack_from(data)
        text = fields[3]
        if text[-1] != 0 or b'\x00' in text[4:-1]:
            return None
        try:
            frame_id = text[4:-1].decode('utf-8')
        except UnicodeDecodeError:
            return None
        return WrenchSample(stamp_seconds(fields[1], fields[2]), frame_id, fields[4:])


class OdometryFields(NamedTuple):
    """The numbers of one nav_msgs/Odometry: header stamp (s), position (x, y, z) m, orientation quaternion
    (x, y, z, w), the pose covariance (36, row-major), twist (vx, vy, vz m/s, wx, wy, wz rad/s) and its
    covariance (36)."""

    stamp: float
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    pose_covariance: tuple[float, ...]
    twist: tuple[float, float, float, float, float, float]
    twist_covariance: tuple[float, ...]


class OdometryDecoder:
    """Decodes serialized nav_msgs/Odometry by the layout of ``definitions`` (LayoutError at construction if
    it is not ODOMETRY_FIELDS with float64 numbers and covariances of 36)."""

    def __init__(self, definitions: Definitions):
        layout = message_layout(definitions, ODOMETRY, {'header.frame_id': 0, 'child_frame_id': 0}
                                ).check(ODOMETRY_FIELDS)
        numbers = [layout.codes[name] for name in ODOMETRY_FIELDS[5:]]
        if numbers != ['d'] * 7 + ['36d'] + ['d'] * 6 + ['36d']:
            raise LayoutError(f'{ODOMETRY}: not float64 with covariances of 36: {layout.format()}')
        self.definitions = definitions
        self.frame_id = layout.offsets['header.frame_id']
        self._layouts: dict[tuple[bytes, int, int], struct.Struct] = {}

    def _layout(self, kind: bytes, frame: int, child: int) -> struct.Struct:
        """The struct of messages whose frame ids have ``frame`` and ``child`` bytes with their NULs."""
        layout = self._layouts.get((kind, frame, child))
        if layout is None:
            shape = {'header.frame_id': frame - 1, 'child_frame_id': child - 1}
            layout = self._layouts[kind, frame, child] = struct.Struct(
                message_layout(self.definitions, ODOMETRY, shape).format(_BYTE_ORDER[kind]))
        return layout

    def decode(self, data: bytes) -> Optional[OdometryFields]:
        """The numbers in the CDR bytes of an Odometry, or None if ``data`` is not plainly that layout."""
        kind = bytes(data[:2])
        length_field = _LENGTH.get(kind)
        at = self.frame_id
        if length_field is None or len(data) < at + 4:
            return None
        (frame,) = length_field.unpack_from(data, at)
        child_at = at + 4 + frame
        child_at += -child_at % 4
        if frame == 0 or frame > MAX_FRAME_ID or len(data) < child_at + 4:
            return None
        (child,) = length_field.unpack_from(data, child_at)
        if child == 0 or child > MAX_FRAME_ID:
            return None
        layout = self._layout(kind, frame, child)
        if len(data) < layout.size:
            return None
        fields = layout.unpack_from(data)
        for text in fields[3:5]:
            if text[-1] != 0 or b'\x00' in text[4:-1]:
                return None
            try:
                text[4:-1].decode('utf-8')
            except UnicodeDecodeError:
                return None
        return OdometryFields(stamp_seconds(fields[1], fields[2]), fields[5:8], fields[8:12], fields[12:48],
                              fields[48:54], fields[54:90])


@functools.lru_cache(maxsize=None)
def header_offsets(definitions: Definitions | None = None) -> tuple[int, int]:
    """Offsets (bytes from the message's start) of header.stamp.sec and .nanosec of a message whose
    first field is a std_msgs/Header (default definitions: ``typestore_layouts``)."""
    layout = message_layout(definitions or typestore_layouts(), 'std_msgs/msg/Header').check(HEADER_FIELDS)
    return layout.offsets['stamp.sec'], layout.offsets['stamp.nanosec']
