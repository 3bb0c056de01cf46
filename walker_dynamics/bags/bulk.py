"""Bags in bulk (ROS-free): whole storage files read, and the fixed-layout CDR messages decoded and encoded,
as arrays, for batch runs that must not pay a Python call per message.

- ``scan_mcap``: the messages of an mcap file chunk by chunk (chunks decompressed and checked by
  rosbags' own ``decompress``; the records inside are indexed by a compiled kernel);
- ``read_sqlite``: the messages of a rosbag2 sqlite3 file in one query;
- ``decode_wrench_stamped``: header stamps and wrenches of many ``geometry_msgs/WrenchStamped`` at
  once, with a per-message verdict: a message that is not plainly the little-endian layout with
  its topic's frame_id (``cdr.WrenchDecoder.decode`` decides those) is left to the caller's checked
  per-message fallback, so the bulk path never reads bytes differently from rclpy;
- ``message_records``: the mcap message records of many messages at once (``mcap_writer``).

A ``RawMessages`` holds every message of a bag: its connection index, receive time (ns) and where
its bytes lie in one buffer.
"""
from __future__ import annotations

import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import ReaderError
from rosbags.rosbag2.storage_mcap import decompress

from walker_dynamics.bags.cdr import MAX_FRAME_ID, WRENCH_BYTES, header_offsets
from walker_dynamics.bags.cdr_layout import PAYLOAD
from walker_dynamics.kernels.jit import kernel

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


def decode_wrench_stamped(raw: RawMessages, rows: np.ndarray, frame_ids: dict[int, bytes],
                          at: tuple[int, int, int, int]) -> WrenchArrays:
    """Decode messages ``rows`` of ``raw``; ``frame_ids`` maps a connection to the frame_id (UTF-8
    bytes, checked by the caller) that its messages must carry to be decoded here; ``at``: where the
    fields lie (``cdr.WrenchDecoder.offsets``, from the message definition)."""
    expected = np.full(len(raw.topics), -1, np.int64)
    names = np.zeros((len(raw.topics), MAX_FRAME_ID), np.uint8)
    for index, text in frame_ids.items():
        if len(text) < MAX_FRAME_ID:
            expected[index] = len(text)
            names[index, :len(text)] = np.frombuffer(text, dtype=np.uint8)
    count = len(rows)
    out = WrenchArrays(np.zeros(count, np.int64), np.zeros(count), np.zeros((count, 6)), np.zeros(count, np.bool_))
    _decode_wrenches(raw.buffer, raw.offset[rows], raw.length[rows], raw.connection[rows], expected, names,
                     *at, out.stamp_ns, out.stamp, out.wrench, out.ok)
    return out


@kernel
def _decode_wrenches(buffer, offsets, lengths, connections, expected, names, sec_at, nanosec_at, frame_at, align,
                     stamp_ns, stamp, wrench, ok) -> None:
    """The kernel of decode_wrench_stamped: little-endian CDR, the connection's frame_id, enough bytes;
    ``sec_at``, ``nanosec_at``, ``frame_at``, ``align``: cdr.WrenchOffsets."""
    for m in range(len(offsets)):
        at, size, want = offsets[m], lengths[m], expected[connections[m]]
        chars = frame_at + 4        # the frame_id's bytes, after its uint32 length
        if want < 0 or size < chars or buffer[at] != 0 or buffer[at + 1] != 1:
            continue
        text = _u32(buffer, at + frame_at)
        if text != want + 1:
            continue
        values = chars + text
        values += -(values - PAYLOAD) % align
        if values + WRENCH_BYTES > size or buffer[at + chars + want] != 0:
            continue
        same = True
        for i in range(want):
            same = same and buffer[at + chars + i] == names[connections[m], i]
        if not same:
            continue
        sec = np.int64(_u32(buffer, at + sec_at))
        if sec >= 2 ** 31:
            sec -= 2 ** 32
        nanosec = np.int64(_u32(buffer, at + nanosec_at))
        stamp_ns[m] = sec * 1_000_000_000 + nanosec
        stamp[m] = sec + nanosec * 1e-9
        wrench[m, :] = buffer[at + values:at + values + WRENCH_BYTES].view(np.float64)
        ok[m] = True


@kernel
def _u32(buffer, at: int) -> int:
    """The little-endian uint32 at buffer[at]."""
    return (np.int64(buffer[at]) | (np.int64(buffer[at + 1]) << 8) | (np.int64(buffer[at + 2]) << 16)
            | (np.int64(buffer[at + 3]) << 24))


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


@kernel
def header_stamps_ns(buffer, offsets, sec_at, nanosec_at):
    """``header.stamp`` (ns) of CDR messages whose first field is a std_msgs/Header, starting at
    ``offsets`` in ``buffer``: int32 sec, uint32 nanosec at ``sec_at``, ``nanosec_at`` from the
    message's start (``cdr.header_offsets``), whose second byte tells the byte order (1 = little endian)."""
    out = np.zeros(len(offsets), np.int64)
    for m in range(len(offsets)):
        at = offsets[m]
        if buffer[at + 1] == 1:
            sec, nanosec = _u32(buffer, at + sec_at), _u32(buffer, at + nanosec_at)
        else:
            sec, nanosec = _u32_big(buffer, at + sec_at), _u32_big(buffer, at + nanosec_at)
        if sec >= 2 ** 31:
            sec -= 2 ** 32
        out[m] = sec * 1_000_000_000 + nanosec
    return out


@kernel
def _u32_big(buffer, at: int) -> int:
    """The big-endian uint32 at buffer[at]."""
    return ((np.int64(buffer[at]) << 24) | (np.int64(buffer[at + 1]) << 16) | (np.int64(buffer[at + 2]) << 8)
            | np.int64(buffer[at + 3]))


def header_stamp_ns(data: bytes) -> int:
    """``header.stamp`` (ns) of a CDR-serialized message whose first field is a std_msgs/Header
    (``header_stamps_ns`` for one message)."""
    return int(header_stamps_ns(np.frombuffer(data, dtype=np.uint8), np.zeros(1, np.int64), *header_offsets())[0])
