"""Fast decoding of the CDR bytes of the high-rate input, ``geometry_msgs/msg/WrenchStamped`` (ROS-free).

The layout (OMG CDR as rmw_fastrtps/cyclonedds write it, alignment relative to the payload that
follows the 4-byte encapsulation header):

====== ========================================================================
offset field
====== ========================================================================
0      encapsulation id (big endian uint16): 0x0000 CDR big endian, 0x0001 CDR little endian; 2 option bytes
4      header.stamp.sec (int32), header.stamp.nanosec (uint32)
12     header.frame_id: uint32 length n including the terminating NUL, then n bytes
…      padding to a multiple of 8 from offset 4
…      wrench.force.x/y/z, wrench.torque.x/y/z: 6 float64
====== ========================================================================

:func:`unpack_wrench_stamped` returns None for anything it is not sure about (another
encapsulation, a string without its NUL or with an embedded one, invalid UTF-8, a frame_id longer
than 4 kB, too few bytes):
the caller then lets rclpy decide (``walker_dynamics.nodes.messages.wrench_sample``), so the fast path
never accepts bytes that rclpy would read differently.
"""
from __future__ import annotations

import struct
from typing import NamedTuple, Optional

import numpy as np

_BYTE_ORDER = {b'\x00\x01': '<', b'\x00\x00': '>'}  # CDR little / big endian encapsulation ids
_PAYLOAD = 4           # the encapsulation header precedes the CDR payload
_STRING_START = 16     # offset of the frame_id characters (after sec, nanosec, length)
_LENGTH = {kind: struct.Struct(order + 'I') for kind, order in _BYTE_ORDER.items()}
_LAYOUTS: dict[tuple[bytes, int], struct.Struct] = {}


class WrenchSample(NamedTuple):
    """One handle sample: header stamp (s), frame_id, (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m in that frame."""

    stamp: float
    frame_id: str
    wrench: tuple[float, float, float, float, float, float]


def stamp_seconds(sec: int, nanosec: int) -> float:
    """builtin_interfaces/Time fields → s."""
    return sec + nanosec * 1e-9


def stamp_parts(seconds: float) -> tuple[int, int]:
    """s → (sec, nanosec) of builtin_interfaces/Time, rounded to the nanosecond."""
    return divmod(int(round(seconds * 1e9)), 1_000_000_000)


def _layout(kind: bytes, length: int) -> struct.Struct:
    """sec, nanosec, string length, the string's bytes, padding, 6 float64: one Struct per frame_id length."""
    layout = _LAYOUTS.get((kind, length))
    if layout is None:
        pad = -(_STRING_START + length - _PAYLOAD) % 8
        layout = _LAYOUTS[kind, length] = struct.Struct(f'{_BYTE_ORDER[kind]}iII{length}s{pad}x6d')
    return layout


def unpack_wrench_stamped(data: bytes) -> Optional[WrenchSample]:
    """The sample in the CDR bytes of a WrenchStamped, or None if ``data`` is not plainly that layout."""
    kind = bytes(data[:2])  # hashable also when data is a bytearray or memoryview
    length_field = _LENGTH.get(kind)
    if length_field is None or len(data) < _STRING_START:
        return None
    (length,) = length_field.unpack_from(data, 12)
    if length == 0 or length > 4096:
        return None
    layout = _layout(kind, length)
    if len(data) < _PAYLOAD + layout.size:
        return None
    fields = layout.unpack_from(data, _PAYLOAD)
    text = fields[3]
    if text[-1] != 0 or b'\x00' in text[:-1]:
        return None
    try:
        frame_id = text[:-1].decode('utf-8')
    except UnicodeDecodeError:
        return None
    return WrenchSample(stamp_seconds(fields[0], fields[1]), frame_id, fields[4:])


def header_stamp_ns(data: bytes) -> int:
    """``header.stamp`` (ns) of a CDR-serialized message whose first field is a std_msgs/Header
    (``bulk.header_stamps_ns`` for one message)."""
    from walker_dynamics.bags.bulk import header_stamps_ns
    return int(header_stamps_ns(np.frombuffer(data, dtype=np.uint8), np.zeros(1, np.int64))[0])


LITTLE_ENDIAN_HEADER = b'\x00\x01\x00\x00'
"""The encapsulation header of little-endian CDR (what rclpy writes on x86 and ARM)."""


class CdrLayout:
    """A little-endian CDR message layout, compiled into one ``struct.Struct``.

    Fields are appended in message order; the alignment of each primitive to its size (relative to
    the payload after the 4-byte encapsulation header) is worked out once, so that encoding a
    message is one ``pack``. The packer's arguments are: the encapsulation header
    (LITTLE_ENDIAN_HEADER), then per field its value(s); a string is two arguments,
    ``cdr_string(text)``; a sequence is its uint32 length, then its elements.
    """

    def __init__(self) -> None:
        self._format = ['<4s']
        self._offset = 0

    def primitive(self, code: str, count: int = 1) -> CdrLayout:
        """``count`` values of a struct code: i/I (int32/uint32), d (float64), B (uint8)."""
        size = struct.calcsize(code)
        pad = -self._offset % size
        if pad:
            self._format.append(f'{pad}x')
        self._format.append(f'{count}{code}')
        self._offset += pad + size * count
        return self

    def string(self, text: str) -> CdrLayout:
        """A string field that will hold ``text`` (its length is part of the layout)."""
        length, _ = cdr_string(text)
        self.primitive('I')
        self._format.append(f'{length}s')
        self._offset += length
        return self

    def header(self, frame_id: str) -> CdrLayout:
        """A std_msgs/Header: stamp (int32 sec, uint32 nanosec) and frame_id."""
        return self.primitive('i').primitive('I').string(frame_id)

    def compile(self) -> struct.Struct:
        """The packer of messages of this layout."""
        return struct.Struct(''.join(self._format))


def cdr_string(text: str) -> tuple[int, bytes]:
    """The two packer arguments of a CDR string: length including the NUL, and the bytes."""
    data = text.encode('utf-8') + b'\x00'
    return len(data), data
