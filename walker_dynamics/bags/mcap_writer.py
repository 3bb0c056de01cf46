"""A rosbag2 mcap bag written through the ``mcap`` library's public record API (ROS-free), chunks built in bulk.

``McapBag`` writes ``<dir>/<dir name>.mcap`` and ``metadata.yaml`` as rosbag2 Jazzy (version 9) and
rosbags do: profile ``ros2``, ``ros2msg`` schemas, ``cdr`` channels with ``offered_qos_profiles``
metadata, chunked messages (optionally zstd) with message indexes, a ``rosbag2`` metadata record and
a summary (schemas, channels, statistics, chunk and metadata indexes, summary offsets).

Messages are kept in arrays until a chunk's worth (CHUNK_SIZE bytes) is pending; the chunk's message
records are then packed at once with numpy (one header row per message) instead of one library call per
message (``mcap.writer.Writer.add_message``, tens of µs a message). Every record is made by
``mcap.records`` on ``mcap.data_stream.RecordBuilder``; the message records and message indexes are
packed in bulk exactly as ``records.Message`` / ``records.MessageIndex`` write them.
"""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding

from walker_dynamics.bags.bulk import message_records

BAG_VERSION = 9
CHUNK_SIZE = 2**20
"""Bytes of message records per chunk (a chunk closes once it holds more), as rosbag2 and rosbags."""
MAGIC = b'\x89MCAP0\r\n'
LIBRARY = 'walker_dynamics (mcap records)'
WRITE_BATCH = 4096
"""Messages of ``write`` kept before they are appended in bulk."""
_MESSAGE_HEADER = np.dtype([('opcode', 'u1'), ('length', '<u8'), ('channel', '<u2'), ('sequence', '<u4'),
                            ('log_time', '<u8'), ('publish_time', '<u8')])
"""records.Message as written: opcode, record length, then its fields; the data follows."""
_INDEX_ENTRY = np.dtype([('time', '<u8'), ('offset', '<u8')])
_Dumper = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_QOS_TEXT: dict[str, str] = {}
_METADATA_TEXT: dict[str, str] = {}
_NUMBERS = frozenset({'nanoseconds_since_epoch', 'nanoseconds', 'message_count'})
"""The keys of metadata.yaml whose values change from bag to bag of the same topics."""
_PLACEHOLDER = -7 * 10**18
"""The first of the stand-ins for those values (negative: no real count or time), each its own."""


def _qos_text(qos: list[dict]) -> str:
    """A channel's ``offered_qos_profiles`` metadata (YAML as rosbag2 writes it); the topics of a bag
    mostly share one QoS: dumped once (by the repr of its plain values)."""
    key = repr(qos)
    if key not in _QOS_TEXT:
        _QOS_TEXT[key] = yaml.dump(qos, Dumper=_Dumper, default_flow_style=False).strip()
    return _QOS_TEXT[key]


def metadata_text(info: dict) -> str:
    """``info`` as PyYAML's block style dumps it (the order of its keys kept). The representer (slow) runs
    once per bag layout: the document is dumped with a stand-in for each time and count
    (_NUMBERS) and kept; the numbers are then put back into its text, where each is ``key: value``."""
    numbers: list[int] = []

    def stand_in(key, value):
        if key in _NUMBERS and type(value) is int:
            numbers.append(value)
            return _PLACEHOLDER - len(numbers) + 1
        if isinstance(value, dict):
            return {k: stand_in(k, v) for k, v in value.items()}
        return [stand_in(None, item) for item in value] if isinstance(value, list) else value
    template = stand_in(None, info)
    key = repr(template)
    text = _METADATA_TEXT.get(key)
    if text is None:
        text = _METADATA_TEXT[key] = yaml.dump(template, Dumper=_Dumper, default_flow_style=False, sort_keys=False)
    for k, value in enumerate(numbers):
        text = text.replace(f' {_PLACEHOLDER - k}\n', f' {value}\n', 1)
    return text


class McapBag:
    """A new rosbag2 directory with one mcap file; topics added, then messages in bag-time order."""

    def __init__(self, path: str | Path, *, compress: bool = False) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=False)
        self.file = self.path / f'{self.path.name}.mcap'
        self._stream = self.file.open('xb')
        self._compression = 'zstd' if compress else ''
        self._schemas: dict[str, Schema] = {}
        self._channels: list[Channel] = []
        self._topics: list[dict] = []
        self._counts: list[int] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._pending: list[tuple[np.ndarray, np.ndarray, list[bytes]]] = []
        self._pending_bytes = 0
        self._one: list[tuple[int, int, bytes]] = []
        self._start, self._end = None, None
        self._stream.write(MAGIC)
        self._put(Header(profile=Profile.ROS2, library=LIBRARY))

    def add_topic(self, topic: str, msgtype: str, msgdef: str, rihs01: str, qos: list[dict]) -> int:
        """Register a topic (``pkg/msg/Name``, its ros2msg definition and RIHS01 hash, the offered QoS
        as metadata.yaml lists them); returns its channel id."""
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._schemas[msgtype] = Schema(id=len(self._schemas) + 1, name=msgtype,
                                                     encoding=SchemaEncoding.ROS2, data=msgdef.encode('utf-8'))
            self._put(schema)
        qos_text = _qos_text(qos)
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=MessageEncoding.CDR,
                          schema_id=schema.id, metadata={'offered_qos_profiles': qos_text})
        self._channels.append(channel)
        self._counts.append(0)
        self._topics.append({'name': topic, 'type': msgtype, 'serialization_format': 'cdr',
                             'offered_qos_profiles': qos, 'type_description_hash': rihs01})
        self._put(channel)
        return channel.id

    def load_kernels(self) -> None:
        """Load (or compile) now the kernel that packs a chunk of messages written by ``write`` or
        ``write_many``, with their argument types: a live recorder must not stall on its first chunk
        (about 1 s to import numba's machinery and load it, more to compile it), while messages queue."""
        headers = np.zeros((1, _MESSAGE_HEADER.itemsize), np.uint8)
        message_records(headers, np.frombuffer(b'\0', dtype=np.uint8), np.zeros(1, np.int64), np.ones(1, np.int64))

    def write(self, channel: int, time_ns: int, data: bytes) -> None:
        """One message (after those written before); kept until WRITE_BATCH of them are pending."""
        self._one.append((channel, time_ns, data))
        if len(self._one) >= WRITE_BATCH:
            self._flush_one()

    def _flush_one(self) -> None:
        if self._one:
            one, self._one = self._one, []
            self.write_many(*zip(*one))

    def write_many(self, channels: Sequence[int], times_ns: Sequence[int], datas: Sequence[bytes]) -> None:
        """Messages in bag-time order: ``datas[i]`` on channel ``channels[i]`` at ``times_ns[i]``."""
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
        offsets = np.zeros(len(datas), np.int64)
        np.cumsum(lengths[:-1], out=offsets[1:])
        self.write_arrays(np.asarray(channels, dtype=np.int64), np.asarray(times_ns, dtype=np.int64),
                          np.frombuffer(b''.join(datas), dtype=np.uint8), offsets, lengths)

    def write_arrays(self, channels: np.ndarray, times_ns: np.ndarray, buffer: np.ndarray, offsets: np.ndarray,
                     lengths: np.ndarray) -> None:
        """Messages in bag-time order: message i on channel ``channels[i]`` at ``times_ns[i]``, its
        bytes ``buffer[offsets[i]:offsets[i] + lengths[i]]`` (uint8)."""
        if self._one:
            self._flush_one()
        if not len(channels):
            return
        self._count(channels)
        self._start = int(times_ns.min()) if self._start is None else min(self._start, int(times_ns.min()))
        self._end = int(times_ns.max()) if self._end is None else max(self._end, int(times_ns.max()))
        sizes = lengths + _MESSAGE_HEADER.itemsize
        start = 0
        while start < len(channels):
            # the message whose record takes the pending chunk past CHUNK_SIZE is its last (as rosbags)
            filled = np.cumsum(sizes[start:])
            over = np.flatnonzero(filled > CHUNK_SIZE - self._pending_bytes)
            end = start + int(over[0]) + 1 if len(over) else len(channels)
            self._pending.append((channels[start:end], times_ns[start:end], buffer, offsets[start:end],
                                  lengths[start:end]))
            self._pending_bytes += int(filled[end - start - 1])
            if len(over):
                self._close_chunk()
            start = end

    def _count(self, ids: np.ndarray) -> None:
        for channel, count in zip(*np.unique(ids, return_counts=True)):
            self._counts[int(channel) - 1] += int(count)

    def _close_chunk(self) -> None:
        """Pack the pending messages into one chunk record and its message indexes."""
        if not self._pending:
            return
        pending, self._pending, self._pending_bytes = self._pending, [], 0
        ids = np.concatenate([p[0] for p in pending])
        times = np.concatenate([p[1] for p in pending])
        lengths = np.concatenate([p[4] for p in pending])
        headers = np.zeros(len(ids), _MESSAGE_HEADER)
        headers['opcode'] = Opcode.MESSAGE
        headers['length'] = lengths + (_MESSAGE_HEADER.itemsize - 9)
        headers['channel'] = ids
        headers['log_time'] = headers['publish_time'] = times
        rows = headers.view(np.uint8).reshape(len(ids), _MESSAGE_HEADER.itemsize)
        parts, at = [], 0
        for _, _, buffer, offsets, part_lengths in pending:
            parts.append(message_records(rows[at:at + len(offsets)], buffer, offsets, part_lengths))
            at += len(offsets)
        records = memoryview(np.concatenate(parts) if len(parts) > 1 else parts[0])   # bytes-like, no copy
        offsets = np.concatenate(([0], np.cumsum(lengths + _MESSAGE_HEADER.itemsize)[:-1]))
        compressed = records
        if self._compression:
            import zstandard
            compressed = zstandard.ZstdCompressor().compress(records)
        chunk = Chunk(compression=self._compression, data=compressed, message_start_time=int(times.min()),
                      message_end_time=int(times.max()), uncompressed_crc=zlib.crc32(records),
                      uncompressed_size=len(records))
        chunk_start = self._stream.tell()
        self._put(chunk)
        index_start = self._stream.tell()
        builder, index_offsets = RecordBuilder(), {}
        for channel in np.unique(ids).tolist():
            rows = np.flatnonzero(ids == channel)
            entries = np.zeros(len(rows), _INDEX_ENTRY)
            entries['time'], entries['offset'] = times[rows], offsets[rows]
            index_offsets[channel] = index_start + builder.count
            builder.start_record(Opcode.MESSAGE_INDEX)     # records.MessageIndex.write, in bulk
            builder.write2(channel)
            builder.write4(entries.nbytes)
            builder.write(entries.tobytes())
            builder.finish_record()
        self._stream.write(builder.end())
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_start, chunk_length=index_start - chunk_start,
            message_index_offsets=index_offsets, message_index_length=self._stream.tell() - index_start,
            compression=chunk.compression, compressed_size=len(compressed), uncompressed_size=len(records)))

    def metadata(self) -> dict:
        """metadata.yaml's ``rosbag2_bagfile_information`` (version 9, as rosbags writes it)."""
        start, end = (self._start, self._end) if self._start is not None else (0, 0)
        count = sum(self._counts)

        def timing() -> dict:   # new dicts each time: no YAML anchors
            return {'starting_time': {'nanoseconds_since_epoch': start}, 'duration': {'nanoseconds': end - start}}
        return {'version': BAG_VERSION, 'storage_identifier': 'mcap', 'relative_file_paths': [self.file.name],
                **timing(), 'message_count': count,
                'topics_with_message_count': [{'topic_metadata': topic, 'message_count': n}
                                              for topic, n in zip(self._topics, self._counts)],
                'compression_format': '', 'compression_mode': '',
                'files': [{'path': self.file.name, **timing(), 'message_count': count}],
                'custom_data': None, 'ros_distro': 'jazzy'}

    def close(self) -> None:
        """Write the last chunk, the summary and footer, then metadata.yaml."""
        self._flush_one()
        self._close_chunk()
        text = metadata_text(self.metadata())
        metadata_start = self._stream.tell()
        self._put(Metadata(name='rosbag2', metadata={'serialized_metadata': text.strip()}))
        metadata_length = self._stream.tell() - metadata_start
        self._put(DataEnd(data_section_crc=0))
        summary_start = self._stream.tell()
        builder, offsets = RecordBuilder(), []
        index = MetadataIndex(offset=metadata_start, length=metadata_length, name='rosbag2')
        groups = ((Opcode.SCHEMA, list(self._schemas.values())), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [self._statistics()]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.METADATA_INDEX, [index]))
        for opcode, records in groups:
            if records:
                first = builder.count
                for record in records:
                    record.write(builder)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + first,
                                             group_length=builder.count - first))
        offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=0).write(builder)
        self._stream.write(builder.end())
        self._stream.write(MAGIC)
        self._stream.close()
        # the same mapping one level down: PyYAML's block style indents it by two spaces, lists included
        document = 'rosbag2_bagfile_information:\n' + ''.join(f'  {line}\n' for line in text.splitlines())
        (self.path / 'metadata.yaml').write_text(document, encoding='utf-8')

    def abort(self) -> None:
        """Close the file unfinished (no summary, no metadata.yaml)."""
        self._stream.close()

    def _statistics(self) -> Statistics:
        start, end = (self._start, self._end) if self._start is not None else (0, 0)
        return Statistics(message_count=sum(self._counts), schema_count=len(self._schemas),
                          channel_count=len(self._channels), attachment_count=0, metadata_count=1,
                          chunk_count=len(self._chunk_indexes), message_start_time=start, message_end_time=end,
                          channel_message_counts={c.id: n for c, n in zip(self._channels, self._counts)})

    def _put(self, record) -> None:
        """Write one record (an mcap.records instance) to the file."""
        builder = RecordBuilder()
        record.write(builder)
        self._stream.write(builder.end())
