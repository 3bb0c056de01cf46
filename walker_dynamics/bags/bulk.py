"""Bags in bulk (ROS-free): whole storage files read, and the fixed-layout CDR messages decoded and encoded,
as arrays, for batch runs that must not pay a Python call per message.

- ``scan_mcap``: the messages of an mcap file chunk by chunk (chunks decompressed and checked by
  rosbags' own ``decompress``; the records inside are indexed by a compiled kernel);
- ``read_sqlite``: the messages of a rosbag2 sqlite3 file in one query;
- ``decode_wrench_stamped``: header stamps and wrenches of many ``geometry_msgs/WrenchStamped`` at
  once, with a per-message verdict: a message that is not plainly the little-endian layout with
  its topic's frame_id (``cdr.unpack_wrench_stamped`` decides those) is left to the caller's checked
  per-message fallback, so the bulk path never reads bytes differently from rclpy;
- ``pack_rows``: many messages of one fixed CDR layout encoded at once (``cdr.CdrLayout``);
- ``message_records``: the mcap message records of many messages at once (``mcap_writer``).

A ``RawMessages`` holds every message of a bag: its connection index, receive time (ns) and where
its bytes lie in one buffer.
"""
from __future__ import annotations

import functools
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import ReaderError
from rosbags.rosbag2.storage_mcap import decompress

from walker_dynamics.model.jit import kernel

MCAP_MAGIC = b'\x89MCAP0\r\n'
_HEADER, _CHANNEL, _MESSAGE, _CHUNK, _DATA_END = 0x01, 0x04, 0x05, 0x06, 0x0F
_FOOTER_START = b'\x02\x14' + bytes(7)
"""A footer record's opcode and length (20 bytes), 37 bytes before the end of the file."""
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_CHUNK_HEADER = struct.Struct('<QQQI')


class BulkReadError(ValueError):
    """The storage file is not plainly readable in bulk (damaged, unusual): read it message by message."""


@dataclass(frozen=True)
class RawMessages:
    """Messages in bag order: ``topics[connection[i]]`` is the topic of message i, ``time_ns[i]`` its
    receive time, ``buffer[offset[i]:offset[i] + length[i]]`` its serialized bytes."""

    topics: tuple[str, ...]
    connection: np.ndarray
    time_ns: np.ndarray
    buffer: np.ndarray
    offset: np.ndarray
    length: np.ndarray

    def data(self, i: int) -> bytes:
        """The bytes of message i."""
        return self.buffer[self.offset[i]:self.offset[i] + self.length[i]].tobytes()

    def in_time_order(self) -> 'RawMessages':
        """The same messages sorted by receive time (stable: equal times keep file order)."""
        if np.all(self.time_ns[1:] >= self.time_ns[:-1]):
            return self
        order = np.argsort(self.time_ns, kind='stable')
        return RawMessages(self.topics, self.connection[order], self.time_ns[order], self.buffer,
                           self.offset[order], self.length[order])


def scan_mcap(path: str | Path) -> RawMessages:
    """Every message of an mcap file, in time order; BulkReadError if the file is not intact (header
    with the ros2 profile, data end, footer and end magic: what rosbags' reader checks at its open).

    Uncompressed chunks are indexed where they lie in the file (no copy); compressed ones are
    decompressed and checked by rosbags' own ``decompress``."""
    data = Path(path).read_bytes()
    if data[:8] != MCAP_MAGIC or data[-8:] != MCAP_MAGIC or data[-37:-28] != _FOOTER_START:
        raise BulkReadError(f'{path}: not an intact mcap file (magic, footer)')
    view = memoryview(data)
    whole = np.frombuffer(data, dtype=np.uint8)
    channels: dict[int, str] = {}
    regions: list[tuple[np.ndarray, int, int]] = []     # (buffer, start, end) of records, in file order
    position, ended = 8, False
    try:
        if data[position] != _HEADER or _string(view, position + 9) != 'ros2':
            raise BulkReadError(f'{path}: not a ros2 mcap file')
        while position + 9 <= len(data):
            opcode = data[position]
            (length,) = _U64.unpack_from(data, position + 1)
            start, end = position + 9, position + 9 + length
            if end > len(data):
                raise BulkReadError(f'{path}: truncated record at byte {position}')
            if opcode == _CHUNK:
                regions.append(_chunk_records(view, whole, start, end))
            elif opcode in (_CHANNEL, _MESSAGE):
                regions.append((whole, position, end))
            elif opcode == _DATA_END:
                ended = True
                break
            position = end
    except (struct.error, IndexError, ValueError, ReaderError) as error:
        raise BulkReadError(f'{path}: {error}') from None
    if not ended:
        raise BulkReadError(f'{path}: no data-end record (truncated?)')
    in_file = all(buffer is whole for buffer, _, _ in regions)
    parts, base = [], 0
    try:
        for buffer, start, end in regions:
            found = _index_records(buffer, start, end, start if in_file else base)
            for at in found[found[:, 0] == _CHANNEL, 1]:
                at = int(at) if in_file else int(at) - base + start    # at: the record's content
                channel, topic = _channel(buffer, at)
                channels[channel] = topic
            parts.append(found[found[:, 0] == _MESSAGE])
            base += end - start
    except (struct.error, IndexError, ValueError) as error:
        raise BulkReadError(f'{path}: {error}') from None
    found = np.concatenate(parts) if parts else np.zeros((0, 5), np.int64)
    ids = sorted(channels)
    if not set(np.unique(found[:, 2]).tolist()) <= set(ids):
        raise BulkReadError(f'{path}: a message of an unknown channel')
    connection = np.searchsorted(np.array(ids, dtype=np.int64), found[:, 2])
    if in_file:
        buffer = whole
    else:
        buffer = np.concatenate([b[start:end] for b, start, end in regions]) if regions else np.zeros(0, np.uint8)
    raw = RawMessages(tuple(channels[i] for i in ids), connection, found[:, 3].copy(), buffer,
                      found[:, 1] + 22, found[:, 4])
    return raw.in_time_order()


def _chunk_records(view: memoryview, whole: np.ndarray, start: int, end: int) -> tuple[np.ndarray, int, int]:
    """(buffer, start, end) of the records of the chunk record whose content is view[start:end]:
    in the file if uncompressed, else decompressed (and checked) into a new buffer."""
    _, _, size, crc = _CHUNK_HEADER.unpack_from(view, start)
    at = start + _CHUNK_HEADER.size
    compression = _string(view, at)
    at += 4 + len(compression)
    (records_length,) = _U64.unpack_from(view, at)
    if at + 8 + records_length > end:
        raise BulkReadError('chunk records overrun the chunk')
    if not compression:
        return whole, at + 8, at + 8 + records_length
    records = decompress(view[at + 8:at + 8 + records_length], compression, size, crc)
    return np.frombuffer(records, dtype=np.uint8), 0, len(records)


def _string(view: memoryview, at: int) -> str:
    """The mcap string (uint32 length, UTF-8 bytes) at ``view[at]``."""
    (length,) = _U32.unpack_from(view, at)
    return bytes(view[at + 4:at + 4 + length]).decode('utf-8')


def _channel(buffer: np.ndarray, at: int) -> tuple[int, str]:
    """(id, topic) of the channel record whose content starts at ``buffer[at]``."""
    (channel,) = _U16.unpack_from(buffer, at)
    return channel, _string(memoryview(buffer), at + 4)   # after id and schema id (uint16 each)


@kernel
def _index_records(buffer, start: int, end: int, base: int):
    """Rows (opcode, offset, channel, log time, data length) of the message and channel records in
    ``buffer[start:end]``; offset: of the record's content, ``base`` standing for ``start`` (a
    message's data starts 22 bytes after its content)."""
    rows = np.zeros((_walk_records(buffer, start, end, base, np.zeros((0, 5), np.int64)), 5), np.int64)
    _walk_records(buffer, start, end, base, rows)
    return rows


@kernel
def _walk_records(buffer, start: int, end: int, base: int, rows) -> int:
    """The number of rows of _index_records; fills ``rows`` too unless it is empty."""
    count, position, fill = 0, start, len(rows) > 0
    while position + 9 <= end:
        length = 0
        for i in range(8):
            length |= np.int64(buffer[position + 1 + i]) << (8 * i)
        opcode = buffer[position]
        content = position + 9
        if length < 0 or content + length > end:
            raise ValueError('record overruns its chunk')
        if opcode == _MESSAGE or opcode == _CHANNEL:
            if opcode == _MESSAGE and length < 22:
                raise ValueError('message record too short')
            if fill:
                rows[count, 0], rows[count, 1] = opcode, content - start + base
            if fill and opcode == _MESSAGE:
                rows[count, 2] = np.int64(buffer[content]) | (np.int64(buffer[content + 1]) << 8)
                time = np.int64(0)
                for i in range(8):
                    time |= np.int64(buffer[content + 6 + i]) << (8 * i)
                rows[count, 3] = time
                rows[count, 4] = length - 22
            count += 1
        position = content + length
    if position != end:
        raise ValueError('trailing bytes after the last record')
    return count


def read_sqlite(connection: sqlite3.Connection) -> RawMessages:
    """Every message of a rosbag2 sqlite3 database, in (time, id) order, in one query."""
    names = dict(connection.execute('SELECT id, name FROM topics'))
    ids = sorted(names)
    rows = connection.execute('SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id').fetchall()
    if not rows:
        return RawMessages(tuple(names[i] for i in ids), np.zeros(0, np.int64), np.zeros(0, np.int64),
                           np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64))
    topic_ids, times, datas = zip(*rows)
    length = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
    offset = np.zeros(len(datas), np.int64)
    np.cumsum(length[:-1], out=offset[1:])
    connection_index = np.searchsorted(np.array(ids, dtype=np.int64), np.array(topic_ids, dtype=np.int64))
    return RawMessages(tuple(names[i] for i in ids), connection_index, np.array(times, dtype=np.int64),
                       np.frombuffer(b''.join(datas), dtype=np.uint8), offset, length)


@dataclass(frozen=True)
class WrenchArrays:
    """Decoded WrenchStamped: header stamp (ns and s), wrench (N, N·m, the message's frame), and
    ``ok`` where the bulk decoding holds (elsewhere the values are 0: decode those one by one)."""

    stamp_ns: np.ndarray
    stamp: np.ndarray
    wrench: np.ndarray
    ok: np.ndarray


def decode_wrench_stamped(raw: RawMessages, rows: np.ndarray, frame_ids: dict[int, bytes]) -> WrenchArrays:
    """Decode messages ``rows`` of ``raw``; ``frame_ids`` maps a connection to the frame_id (UTF-8
    bytes, checked by the caller) that its messages must carry to be decoded here."""
    expected = np.full(len(raw.topics), -1, np.int64)
    names = np.zeros((len(raw.topics), 4096), np.uint8)
    for index, text in frame_ids.items():
        if len(text) < 4096:
            expected[index] = len(text)
            names[index, :len(text)] = np.frombuffer(text, dtype=np.uint8)
    count = len(rows)
    out = WrenchArrays(np.zeros(count, np.int64), np.zeros(count), np.zeros((count, 6)), np.zeros(count, np.bool_))
    _decode_wrenches(raw.buffer, raw.offset[rows], raw.length[rows], raw.connection[rows], expected, names,
                     out.stamp_ns, out.stamp, out.wrench, out.ok)
    return out


@kernel
def _decode_wrenches(buffer, offsets, lengths, connections, expected, names, stamp_ns, stamp, wrench, ok) -> None:
    """The kernel of decode_wrench_stamped: little-endian CDR, the connection's frame_id, enough bytes."""
    for m in range(len(offsets)):
        at, size, want = offsets[m], lengths[m], expected[connections[m]]
        if want < 0 or size < 16 or buffer[at] != 0 or buffer[at + 1] != 1:
            continue
        text = _u32(buffer, at + 12)
        if text != want + 1:
            continue
        pad = -(16 + text - 4) % 8
        values = at + 16 + text + pad
        if values + 48 > at + size or buffer[at + 16 + want] != 0:
            continue
        same = True
        for i in range(want):
            same = same and buffer[at + 16 + i] == names[connections[m], i]
        if not same:
            continue
        sec = np.int64(_u32(buffer, at + 4))
        if sec >= 2 ** 31:
            sec -= 2 ** 32
        nanosec = np.int64(_u32(buffer, at + 8))
        stamp_ns[m] = sec * 1_000_000_000 + nanosec
        stamp[m] = sec + nanosec * 1e-9
        wrench[m, :] = buffer[values:values + 48].view(np.float64)
        ok[m] = True


@kernel
def _u32(buffer, at: int) -> int:
    """The little-endian uint32 at buffer[at]."""
    return (np.int64(buffer[at]) | (np.int64(buffer[at + 1]) << 8) | (np.int64(buffer[at + 2]) << 16)
            | (np.int64(buffer[at + 3]) << 24))


def pack_records(layout: struct.Struct, columns: list) -> list[bytes]:
    """``pack_rows`` as one bytes object per message."""
    rows = pack_rows(layout, columns)
    data, size = rows.tobytes(), layout.size
    return [data[k:k + size] for k in range(0, len(data), size)]


def pack_rows(layout: struct.Struct, columns: list) -> np.ndarray:
    """Messages of one fixed ``layout`` (``cdr.CdrLayout().compile()``), one per row of ``columns``:
    a list of the packer's arguments, each a scalar (the same in every message) or a 1-D array;
    returns their bytes, one uint8 row (``layout.size`` bytes) per message.

    The scalars are packed once by ``layout.pack`` itself (a row copied to every message), then the
    array columns are written over it through a structured view of their fields."""
    count = max((len(c) for c in columns if isinstance(c, np.ndarray)), default=1)
    fields = _fields(layout.format)
    if len(fields) != len(columns):
        raise ValueError(f'{len(columns)} columns for a layout of {len(fields)} fields')
    varying = tuple(i for i, c in enumerate(columns) if isinstance(c, np.ndarray))
    blank = [(b'' if fields[i][0][0] == 'S' else 0) if i in varying else c for i, c in enumerate(columns)]
    rows = np.empty((count, layout.size), np.uint8)
    rows[:] = np.frombuffer(layout.pack(*blank), np.uint8)
    table = rows.view(_columns_dtype(layout.format, varying)).reshape(count)
    for name, i in zip(table.dtype.names, varying):
        table[name] = columns[i]
    return rows


@functools.lru_cache(maxsize=64)
def _columns_dtype(format_: str, varying: tuple[int, ...]) -> np.dtype:
    """The structured dtype of a message of ``format_`` whose fields are only its arguments ``varying``."""
    fields = _fields(format_)
    return np.dtype({'names': [f'f{i}' for i in varying], 'formats': [fields[i][0] for i in varying],
                     'offsets': [fields[i][1] for i in varying], 'itemsize': struct.calcsize(format_)})


@kernel
def message_records(headers, buffer, offsets, lengths):
    """mcap message records in bulk: for each message i, ``headers[i]`` (a uint8 row: opcode, length
    and the fixed fields) then its data ``buffer[offsets[i]:offsets[i] + lengths[i]]``."""
    width = headers.shape[1]
    out = np.empty(len(offsets) * width + np.sum(lengths), np.uint8)
    at, row = np.uint64(0), np.uint64(width)
    for i in range(len(offsets)):
        # unsigned indices: no negative-index wraparound in the loops, which the compiler then copies in
        # blocks (about 7x faster than int64 ones)
        for k in range(row):
            out[at + k] = headers[i, k]
        at += row
        start, size = np.uint64(offsets[i]), np.uint64(lengths[i])
        for k in range(size):
            out[at + k] = buffer[start + k]
        at += size
    return out


@functools.lru_cache(maxsize=64)
def _fields(format_: str) -> tuple[tuple[str, int], ...]:
    """(numpy format, offset) of each packer argument of a little-endian struct format."""
    fields, offset = [], 0
    for count, code in _tokens(format_.lstrip('<')):
        if code == 'x':
            offset += count
        elif code == 's':
            fields.append((f'S{count}', offset))
            offset += count
        else:
            kind = {'i': '<i4', 'I': '<u4', 'd': '<f8', 'B': 'u1'}[code]
            width = struct.calcsize('<' + code)
            for _ in range(count):
                fields.append((kind, offset))
                offset += width
    return tuple(fields)


def _tokens(format_: str):
    """(count, code) pairs of a struct format without byte-order prefix."""
    number = ''
    for char in format_:
        if char.isdigit():
            number += char
        else:
            yield int(number or 1), char
            number = ''


@kernel
def header_stamps_ns(buffer, offsets):
    """``header.stamp`` (ns) of CDR messages whose first field is a std_msgs/Header, starting at
    ``offsets`` in ``buffer``: int32 sec, uint32 nanosec after the 4-byte encapsulation header, whose
    second byte tells the byte order (1 = little endian)."""
    out = np.zeros(len(offsets), np.int64)
    for m in range(len(offsets)):
        at = offsets[m]
        if buffer[at + 1] == 1:
            sec, nanosec = _u32(buffer, at + 4), _u32(buffer, at + 8)
        else:
            sec, nanosec = _u32_big(buffer, at + 4), _u32_big(buffer, at + 8)
        if sec >= 2 ** 31:
            sec -= 2 ** 32
        out[m] = sec * 1_000_000_000 + nanosec
    return out


@kernel
def _u32_big(buffer, at: int) -> int:
    """The big-endian uint32 at buffer[at]."""
    return ((np.int64(buffer[at]) << 24) | (np.int64(buffer[at + 1]) << 16) | (np.int64(buffer[at + 2]) << 8)
            | np.int64(buffer[at + 3]))
