"""rosbag2 bags (sqlite3 ``.db3`` or ``mcap``, with ``metadata.yaml``) read and written as rclpy messages.

The container format is handled by the ``rosbags`` library; the messages are serialized and
deserialized by rclpy (``rclpy.serialization``), so offline tools decode exactly what a node receives.
Reading never dies on a damaged bag: problems (a missing ``metadata.yaml``, a truncated storage file,
foreign topics, unknown types, gaps, header stamps going backwards, undecodable messages) are
collected as :class:`BagIssue` entries while every readable message is still delivered.

Times are bag receive times in integer nanoseconds (``time_ns``); header stamps are separate.
"""
from __future__ import annotations

import contextlib
import functools
import importlib
import shutil
import sqlite3
import struct
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, Callable, Iterator, Mapping, Optional, Sequence

import numpy as np
import yaml
from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import CompressionMode, Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_typestore

from walker_dynamics.bags.bulk import BulkReadError, RawMessages, header_stamps_ns, read_sqlite, scan_mcap
from walker_dynamics.bags.mcap_writer import BAG_VERSION, McapBag

STORAGE_FORMATS = ('sqlite3', 'mcap')
"""Storage identifiers accepted by :class:`BagWriter` (the two a ROS 2 Jazzy user meets)."""

_MCAP_MAGIC = b'\x89MCAP0\r\n'
_MCAP_FOOTER = b'\x02' + struct.pack('<Q', 20) + struct.pack('<QQI', 0, 0, 0) + _MCAP_MAGIC
_INT64_MAX = 2**63 - 1
_TYPESTORE = None
_YamlLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


class BagError(Exception):
    """Base class of the errors raised by this module."""


class BagOpenError(BagError):
    """The bag cannot be opened at all (no readable storage file, nothing to salvage)."""


class BagWriteError(BagError):
    """The bag cannot be written (target exists, unknown topic, unsupported type)."""


class BagDecodeError(BagError):
    """A message's bytes do not deserialize into its topic's type."""


@dataclass(frozen=True)
class BagIssue:
    """One problem found while reading a bag.

    ``kind`` is one of ``metadata``, ``truncated``, ``foreign_topic``, ``wrong_type``,
    ``unknown_type``, ``gap``, ``out_of_order``, ``undecodable``. ``time_ns`` is the bag time
    where it happened (None when it concerns the whole bag).
    """

    kind: str
    topic: str
    time_ns: Optional[int]
    detail: str

    def __str__(self) -> str:
        where = f' {self.topic}' if self.topic else ''
        return f'[{self.kind}]{where}: {self.detail}'


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, ROS type string (``pkg/msg/Name``), message count, offered QoS."""

    name: str
    msgtype: str
    count: int
    qos: QoSProfile


class BagMessage:
    """One message of a bag: topic, bag receive time (ns) and the serialized CDR bytes.

    ``decode()`` deserializes with rclpy on first use (decoding only what is needed keeps batch
    runs fast: a zero-order hold only needs the newest sample before each tick).
    """

    __slots__ = ('topic', 'time_ns', 'data', 'msg_type', '_msg')

    def __init__(self, topic: str, time_ns: int, data: bytes, msg_type: type) -> None:
        self.topic = topic
        self.time_ns = time_ns
        self.data = data
        self.msg_type = msg_type
        self._msg = None

    def decode(self, decoder: Optional[Callable[[bytes], Any]] = None) -> Any:
        """Return the rclpy message; raises :class:`BagDecodeError` if the bytes are not valid.

        ``decoder`` (bytes → value, raising on bytes that are not a message of this type) stands in
        for rclpy's deserialization, e.g. ``walker_dynamics.nodes.messages.wrench_sample``; its result
        is not cached.
        """
        if decoder is None and self._msg is not None:
            return self._msg
        try:
            value = (deserialize_message(self.data, self.msg_type) if decoder is None
                     else decoder(self.data))
        except Exception as err:  # rclpy raises a bare RuntimeError/_rclpy error
            raise BagDecodeError(f'{self.topic} at {self.time_ns} ns: {err}') from err
        if decoder is None:
            self._msg = value
        return value


def type_name(msg_type: type) -> str:
    """ROS type string of an rclpy message class, e.g. ``geometry_msgs/msg/WrenchStamped``."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


def message_class(msgtype: str) -> type:
    """rclpy message class for ``pkg/msg/Name``; raises LookupError if it is not installed."""
    try:
        package, kind, name = msgtype.split('/')
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ValueError, ImportError, AttributeError) as err:
        raise LookupError(f'message type {msgtype!r} is not available: {err}') from None


def _has_header(msg_type: type) -> bool:
    fields = msg_type.get_fields_and_field_types()
    return next(iter(fields.items()), ('', ''))[1] == 'std_msgs/Header'


def _typestore():
    global _TYPESTORE  # one Jazzy type store per process (building it takes ~0.1 s)
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


@functools.lru_cache(maxsize=None)
def _definition(msgtype: str) -> tuple[str, str]:
    """The ros2msg definition and RIHS01 hash of a type of the Jazzy type store (made once a process)."""
    return _typestore().generate_msgdef(msgtype, ros_version=2)[0], _typestore().hash_rihs01(msgtype)


def _duration_to_qostime(duration: Duration) -> QosTime:
    sec, nsec = divmod(duration.nanoseconds, 1_000_000_000)
    return QosTime(sec=sec, nsec=nsec)


def _qostime_to_duration(value: QosTime) -> Duration:
    return Duration(nanoseconds=min(value.sec * 1_000_000_000 + value.nsec, _INT64_MAX))


def _enum_by_name(enum_type, name: str, default):
    return enum_type.__members__.get(name, default)


def qos_to_rosbags(qos: QoSProfile) -> Qos:
    """The rosbags record of an rclpy QoS profile (as stored in ``offered_qos_profiles``)."""
    return Qos(
        history=_enum_by_name(QosHistory, qos.history.name, QosHistory.UNKNOWN),
        depth=qos.depth,
        reliability=_enum_by_name(QosReliability, qos.reliability.name, QosReliability.UNKNOWN),
        durability=_enum_by_name(QosDurability, qos.durability.name, QosDurability.UNKNOWN),
        deadline=_duration_to_qostime(qos.deadline),
        lifespan=_duration_to_qostime(qos.lifespan),
        liveliness=_enum_by_name(QosLiveliness, qos.liveliness.name, QosLiveliness.UNKNOWN),
        liveliness_lease_duration=_duration_to_qostime(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )


def qos_from_rosbags(offered: Sequence[Qos]) -> QoSProfile:
    """An rclpy QoS profile for publishing a recorded topic (reliable, keep last 10 if unknown).

    Like ``ros2 bag play``: best effort if any recorded publisher offered best effort.
    """
    if not offered:
        return QoSProfile(depth=10)
    first = offered[0]
    best_effort = any(x.reliability == QosReliability.BEST_EFFORT for x in offered)
    history = _enum_by_name(HistoryPolicy, first.history.name, HistoryPolicy.KEEP_LAST)
    if history not in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
        history = HistoryPolicy.KEEP_LAST
    return QoSProfile(
        history=history,
        depth=max(first.depth, 1),
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL
                    if first.durability == QosDurability.TRANSIENT_LOCAL
                    else DurabilityPolicy.VOLATILE),
        liveliness=LivelinessPolicy.AUTOMATIC,
        deadline=_qostime_to_duration(first.deadline),
        lifespan=_qostime_to_duration(first.lifespan),
    )


class BagWriter:
    """Write rclpy messages to a new rosbag2 directory (``metadata.yaml`` + one storage file).

    mcap bags are written by ``mcap_writer.McapBag`` (the ``mcap`` library's records, chunks packed in
    bulk); sqlite3 ones by rosbags' Writer. ``compress`` (mcap only) zstd-compresses the mcap chunks,
    as ``ros2 bag record --storage-preset-profile zstd_fast`` does; every mcap reader decompresses them.

    Use as a context manager::

        with BagWriter(path, storage='mcap') as bag:
            bag.add_topic('/walker/predicted_odom', Odometry, qos)
            bag.write('/walker/predicted_odom', msg, time_ns)
    """

    def __init__(self, path: str | Path, *, storage: str = 'sqlite3', compress: bool = False) -> None:
        if storage not in STORAGE_FORMATS:
            raise BagWriteError(f'storage must be one of {STORAGE_FORMATS}, got {storage!r}')
        if compress and storage != 'mcap':
            raise BagWriteError('compress needs storage mcap (zstd-compressed mcap chunks)')
        self.path = Path(path)
        self._compress = compress
        self._mcap: Optional[McapBag] = None
        self._writer = None
        if storage == 'sqlite3':
            try:
                self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.SQLITE3)
            except WriterError as err:
                raise BagWriteError(str(err)) from None
        elif self.path.exists():
            raise BagWriteError(f'{self.path} exists already, not overwriting.')
        self._connections: dict[str, Any] = {}

    def open(self) -> BagWriter:
        """Create the directory and the storage file."""
        try:
            if self._writer is not None:
                self._writer.open()
            else:
                self._mcap = McapBag(self.path, compress=self._compress)
        except (WriterError, FileExistsError) as err:
            raise BagWriteError(str(err)) from None
        return self

    def add_topic(self, topic: str, msg_type: type, qos: Optional[QoSProfile] = None) -> None:
        """Register a topic with its rclpy message class and the QoS its publisher offers."""
        offered = [qos_to_rosbags(qos)] if qos is not None else []
        name = type_name(msg_type)
        try:
            if self._mcap is None:
                self._connections[topic] = self._writer.add_connection(
                    topic, name, typestore=_typestore(), offered_qos_profiles=offered)
                return
            if topic in self._connections:
                raise BagWriteError(f'topic {topic} was added twice to {self.path}')
            self._connections[topic] = self._mcap.add_topic(topic, name, *_definition(name), dump_qos_v9(offered))
        except (WriterError, KeyError) as err:
            raise BagWriteError(f'cannot add topic {topic}: {err}') from None

    def write(self, topic: str, msg: Any, time_ns: int) -> None:
        """Write one message (an rclpy message or its serialized bytes) at bag time ``time_ns``."""
        connection = self._connections.get(topic)
        if connection is None:
            raise BagWriteError(f'topic {topic} was not added to {self.path}')
        data = msg if isinstance(msg, (bytes, bytearray, memoryview)) else serialize_message(msg)
        if self._mcap is not None:
            self._mcap.write(connection, int(time_ns), bytes(data))
        else:
            self._writer.write(connection, int(time_ns), data)

    def write_many(self, topics: Sequence[str], times_ns: Sequence[int], datas: Sequence[bytes]) -> None:
        """Write serialized messages in bag-time order: message i on ``topics[i]`` at ``times_ns[i]``.

        The same bag as ``write`` for each message, in bulk (mcap: chunks packed at once; sqlite3:
        one executemany).
        """
        missing = [t for t in dict.fromkeys(topics) if self._connections.get(t) is None]
        if missing:
            raise BagWriteError(f'topic {missing[0]} was not added to {self.path}')
        connections = [self._connections[topic] for topic in topics]
        if self._mcap is not None:
            self._mcap.write_many(connections, times_ns, datas)
            return
        times = [int(t) for t in times_ns]
        writer = self._writer
        if times and writer.compression_mode == CompressionMode.NONE and hasattr(writer.storage, 'cursor'):
            for connection in {c.id: c for c in connections}.values():
                writer.counts[connection.id] += sum(c.id == connection.id for c in connections)
            writer.min_timestamp = min(writer.min_timestamp, min(times))
            writer.max_timestamp = max(writer.max_timestamp, max(times))
            writer.storage.cursor.executemany('INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)',
                                              zip((c.id for c in connections), times, datas))
            return
        for connection, time_ns, data in zip(connections, times, datas):
            writer.write(connection, time_ns, data)

    def write_raw(self, raw: RawMessages) -> None:
        """Write the messages of ``raw`` in its order (bag-time order), each on its topic
        ``raw.topics[raw.connection[i]]`` at ``raw.time_ns[i]``: for mcap without a Python call per message."""
        missing = [t for t in raw.topics if self._connections.get(t) is None]
        if missing:
            raise BagWriteError(f'topic {missing[0]} was not added to {self.path}')
        if self._mcap is None:
            self.write_many([raw.topics[c] for c in raw.connection.tolist()], raw.time_ns.tolist(),
                            [raw.data(i) for i in range(len(raw.connection))])
            return
        channels = np.array([self._connections[t] for t in raw.topics], dtype=np.int64)
        self._mcap.write_arrays(channels[raw.connection], raw.time_ns, raw.buffer, raw.offset, raw.length)

    def close(self) -> None:
        """Finish the storage file and write ``metadata.yaml``."""
        if self._mcap is not None:
            self._mcap.close()
        else:
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class BagReader:
    """Read a rosbag2 bag (directory, or a bare ``.db3``/``.mcap`` file) as :class:`BagMessage` s.

    Damage is salvaged and reported in :attr:`issues` instead of raised: a missing or broken
    ``metadata.yaml`` falls back to the storage file; a truncated mcap or sqlite3 file is read up
    to the last complete record/page. :class:`BagOpenError` is raised only if nothing is readable.

    ``gap_s``: a topic silent for longer than this (s) is reported as a gap.
    """

    def __init__(self, path: str | Path, *, gap_s: float = 0.1) -> None:
        self.path = Path(path)
        self.gap_ns = int(gap_s * 1e9)
        self.issues: list[BagIssue] = []
        self.topics: dict[str, TopicInfo] = {}
        self.start_ns = 0
        self.end_ns = 0
        self._tmp: Optional[tempfile.TemporaryDirectory] = None
        self._reader: Optional[Reader] = None
        self._sqlite: Optional[sqlite3.Connection] = None
        self._bulk: Optional[list[RawMessages]] = None
        self._open()

    # --- opening --------------------------------------------------------------------------------
    def _open(self) -> None:
        if not self.path.exists():
            raise BagOpenError(f'{self.path}: no such bag')
        if self._open_bulk():
            return
        try:
            self._reader = self._open_rosbags(self.path)
            return
        except (ReaderError, FileNotFoundError, OSError) as err:
            error = err
        storage = self._storage_file()
        if storage is None:
            raise BagOpenError(f'{self.path}: cannot read bag: {error}') from None
        if storage != self.path:
            try:
                self._reader = self._open_rosbags(storage)
                self._issue('metadata', '', None,
                            f'{error} -- read {storage.name} without metadata.yaml')
                return
            except (ReaderError, OSError) as err:
                error = err
        self._salvage(storage, error)

    def _open_bulk(self) -> bool:
        """Read an intact, uncompressed rosbag2 directory at once: metadata.yaml by PyYAML's C loader,
        the storage files by ``bulk`` (rosbags' reader spends ~20 ms in its pure-Python YAML alone).
        False for anything unusual (no or a newer metadata.yaml, compression, a damaged file), which
        rosbags' reader then opens and reports as before; the topics, counts, QoS and times are those
        it would give."""
        try:
            info = yaml.load((self.path / 'metadata.yaml').read_bytes(), Loader=_YamlLoader)
            info = info['rosbag2_bagfile_information']
            paths = [self.path / PurePath(name).name for name in info['relative_file_paths']]
            if (info['version'] > BAG_VERSION or info['storage_identifier'] not in STORAGE_FORMATS
                    or info.get('compression_mode', '').lower() not in ('', 'none')
                    or not paths or not all(p.is_file() for p in paths)):
                return False
            topics = []
            for entry in info['topics_with_message_count']:
                topic = entry['topic_metadata']
                if topic['serialization_format'] != 'cdr':
                    return False
                offered = topic.get('offered_qos_profiles', [])
                offered = yaml.load(offered, Loader=_YamlLoader) if isinstance(offered, str) else offered
                topics.append((topic['name'], topic['type'], entry['message_count'], parse_qos(offered)))
            count, start = info['message_count'], info['starting_time']['nanoseconds_since_epoch']
            end = start + info['duration']['nanoseconds']
            blocks = [scan_mcap(p) if info['storage_identifier'] == 'mcap' else self._bulk_sqlite(p) for p in paths]
        except (OSError, yaml.YAMLError, ReaderError, BulkReadError, sqlite3.DatabaseError, KeyError, TypeError,
                ValueError, AttributeError):
            return False
        self._load_topics(topics)
        self.start_ns, self.end_ns = (start, end) if count else (0, 0)
        self._bulk = blocks
        return True

    def _open_rosbags(self, path: Path) -> Reader:
        reader = Reader(path)
        reader.open()
        try:
            self._load_topics([(c.topic, c.msgtype, c.msgcount, c.ext.offered_qos_profiles)
                               for c in reader.connections])
            self.start_ns = reader.start_time if reader.message_count else 0
            self.end_ns = reader.end_time - 1 if reader.message_count else 0
        except BaseException:
            reader.close()
            raise
        return reader

    def _storage_file(self) -> Optional[Path]:
        if self.path.is_file():
            return self.path
        files = sorted(p for p in self.path.iterdir() if p.suffix in ('.db3', '.mcap'))
        return files[0] if files else None

    def _salvage(self, storage: Path, error: Exception) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix='walker_bag_salvage_')
        repaired = Path(self._tmp.name) / storage.name
        try:
            if storage.suffix == '.mcap':
                kept, total = _repair_mcap(storage, repaired)
                self._reader = self._open_rosbags(repaired)
            else:
                kept, total = _repair_sqlite(storage, repaired)
                self._open_sqlite(repaired)
                self._sqlite.execute('SELECT id FROM messages WHERE id > 0 ORDER BY id LIMIT 1').fetchall()
        except (ReaderError, sqlite3.DatabaseError, OSError, struct.error, ValueError) as err:
            self.close()
            raise BagOpenError(f'{storage}: unreadable ({error}); no message could be recovered '
                               f'({err})') from None
        self._issue('truncated', '', None,
                    f'{storage.name} is damaged ({error}); reading its first {kept} of {total} '
                    'bytes, messages after the damage are lost')

    def _open_sqlite(self, path: Path) -> None:
        self._sqlite = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
        rows = self._sqlite.execute(
            'SELECT name, type, offered_qos_profiles FROM topics ORDER BY id').fetchall()
        self._load_topics([(name, msgtype, 0, []) for name, msgtype, _ in rows])

    def _load_topics(self, connections) -> None:
        for name, msgtype, count, offered in connections:
            known = self.topics.get(name)
            self.topics[name] = TopicInfo(name, msgtype, count + (known.count if known else 0),
                                          qos_from_rosbags(offered))

    # --- reading --------------------------------------------------------------------------------
    @property
    def duration_ns(self) -> int:
        """Time from the first to the last message (ns); 0 for salvaged sqlite bags until read."""
        return max(0, self.end_ns - self.start_ns)

    def messages(self, expected: Optional[Mapping[str, type]] = None) -> Iterator[BagMessage]:
        """Yield the messages in bag-time order.

        ``expected`` maps topic → rclpy class: other topics are skipped and reported as
        ``foreign_topic``, a topic of another type as ``wrong_type``. Without it every topic whose
        type is installed is yielded. Gaps and header stamps going backwards are reported; the
        messages themselves are still yielded (the consumer decides, as a subscriber would).
        """
        for raw, rows, classes in self.blocks(expected):
            topics = raw.topics
            for i in rows.tolist():
                topic = topics[raw.connection[i]]
                yield BagMessage(topic, int(raw.time_ns[i]), raw.data(i), classes[topic])

    def blocks(self, expected: Optional[Mapping[str, type]] = None,
               ) -> Iterator[tuple[RawMessages, np.ndarray, dict[str, type]]]:
        """The bag in blocks of raw messages (one block when the storage reads in bulk): each block,
        the indices of its messages of the selected topics (bag order), and topic → class.

        The same selection and the same reports as ``messages`` (which is built on this).
        """
        classes = self._select(expected)
        order = _OrderCheck(self, {t: _has_header(c) for t, c in classes.items()})
        skipped: Counter = Counter()
        for raw in self._raw_blocks():
            wanted = np.array([topic in classes for topic in raw.topics], dtype=bool)
            selected = wanted[raw.connection] if len(raw.topics) else np.zeros(0, bool)
            for index in np.flatnonzero(~wanted):
                skipped[raw.topics[index]] += int(np.count_nonzero(raw.connection == index))
            rows = np.flatnonzero(selected)
            order.check(raw, rows)
            yield raw, rows, classes
        reported = {i.topic for i in self.issues if i.kind in ('wrong_type', 'unknown_type')}
        for topic, count in sorted(skipped.items()):
            if topic not in reported and count:
                self._issue('foreign_topic', topic, None,
                            f'{count} messages of {self.topics[topic].msgtype} not used')

    def decode(self, message: BagMessage, decoder: Optional[Callable[[bytes], Any]] = None) -> Optional[Any]:
        """The rclpy message (or ``decoder``'s value, see BagMessage.decode), or None after
        recording an ``undecodable`` issue."""
        try:
            return message.decode(decoder)
        except BagDecodeError as err:
            self._issue('undecodable', message.topic, message.time_ns, str(err))
            return None

    def _select(self, expected: Optional[Mapping[str, type]]) -> dict[str, type]:
        classes: dict[str, type] = {}
        for name, info in self.topics.items():
            if expected is not None and name in expected:
                if info.msgtype != type_name(expected[name]):
                    self._issue('wrong_type', name, None, f'{info.msgtype} instead of '
                                f'{type_name(expected[name])}; {info.count} messages not used')
                else:
                    classes[name] = expected[name]
            elif expected is None:
                try:
                    classes[name] = message_class(info.msgtype)
                except LookupError as err:
                    self._issue('unknown_type', name, None, f'{err}; {info.count} messages not used')
        if expected is not None:
            for name in expected:
                if name not in self.topics:
                    self._issue('missing_topic', name, None, 'not in the bag')
        return classes

    def _raw_blocks(self) -> Iterator[RawMessages]:
        """The storage files read in bulk where they are intact (one block each), else message by
        message through rosbags (or the salvaged sqlite file) in blocks of BLOCK messages."""
        if self._bulk is not None:     # read at the open (_open_bulk)
            yield from self._bulk
            return
        if self._reader is not None:
            paths = self._storage_paths()
            if paths:
                try:
                    yield from (scan_mcap(path) if path.suffix == '.mcap' else self._bulk_sqlite(path)
                                for path in paths)
                    return
                except (BulkReadError, sqlite3.DatabaseError, OSError):
                    pass   # read it the slow way below: it reports what is wrong
            yield from _in_blocks(self._raw())
            return
        yield from _in_blocks(self._raw_sqlite())

    def _storage_paths(self) -> list[Path]:
        """The storage files of an uncompressed bag that rosbags opened (none if compressed)."""
        if self._reader.compression_mode:
            return []
        storage = self._reader.storage
        files = getattr(storage, 'files', None)
        return [storage.path / f['path'] for f in files] if files is not None else [Path(storage.path)]

    @staticmethod
    def _bulk_sqlite(path: Path) -> RawMessages:
        with contextlib.closing(sqlite3.connect(f'file:{path}?mode=ro', uri=True)) as connection:
            return read_sqlite(connection)

    def _raw(self) -> Iterator[tuple[str, int, bytes]]:
        try:
            for connection, time_ns, data in self._reader.messages():
                yield connection.topic, time_ns, data
        except (ReaderError, OSError, ValueError) as err:
            self._issue('truncated', '', None, f'reading stopped: {err}')

    def _raw_sqlite(self) -> Iterator[tuple[str, int, bytes]]:
        assert self._sqlite is not None
        names = dict(self._sqlite.execute('SELECT id, name FROM topics'))
        last_id, count, times = 0, Counter(), []
        while True:
            try:
                rows = self._sqlite.execute(
                    'SELECT id, topic_id, timestamp, data FROM messages WHERE id > ? '
                    'ORDER BY id LIMIT 2000', (last_id,)).fetchall()
            except sqlite3.DatabaseError as err:
                self._issue('truncated', '', None, f'messages after row {last_id} lost: {err}')
                break
            if not rows:
                break
            for row_id, topic_id, time_ns, data in sorted(rows, key=lambda r: (r[2], r[0])):
                count[names[topic_id]] += 1
                times.append(time_ns)
                yield names[topic_id], time_ns, bytes(data)
            last_id = rows[-1][0]
        if times:
            self.start_ns, self.end_ns = min(times), max(times)
        for name, info in list(self.topics.items()):
            self.topics[name] = TopicInfo(name, info.msgtype, count[name], info.qos)

    def _rel(self, time_ns: int) -> float:
        return (time_ns - self.start_ns) / 1e9

    def _issue(self, kind: str, topic: str, time_ns: Optional[int], detail: str) -> None:
        self.issues.append(BagIssue(kind, topic, time_ns, detail))

    def issue_summary(self, limit: int = 3) -> list[str]:
        """Readable lines: per kind and topic, a count and the first ``limit`` details."""
        groups: dict[tuple[str, str], list[BagIssue]] = {}
        for issue in self.issues:
            groups.setdefault((issue.kind, issue.topic), []).append(issue)
        lines = []
        for (kind, topic), items in groups.items():
            if len(items) == 1:
                lines.append(str(items[0]))
                continue
            head = f'[{kind}]' + (f' {topic}' if topic else '')
            lines.append(f'{head}: {len(items)} times, first: '
                         + '; '.join(x.detail for x in items[:limit]))
        return lines

    def close(self) -> None:
        """Release the storage files (and any salvage copy)."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        if self._sqlite is not None:
            self._sqlite.close()
            self._sqlite = None
        self._bulk = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


BLOCK = 2000
"""Messages per block when a bag is read message by message."""


def _in_blocks(messages: Iterator[tuple[str, int, bytes]]) -> Iterator[RawMessages]:
    """(topic, time_ns, data) tuples gathered into RawMessages blocks of BLOCK messages."""
    block: list[tuple[str, int, bytes]] = []
    for message in messages:
        block.append(message)
        if len(block) == BLOCK:
            yield _block(block)
            block = []
    if block:
        yield _block(block)


def _block(messages: list[tuple[str, int, bytes]]) -> RawMessages:
    topics = tuple(dict.fromkeys(topic for topic, _, _ in messages))
    index = {topic: i for i, topic in enumerate(topics)}
    length = np.array([len(data) for _, _, data in messages], dtype=np.int64)
    offset = np.zeros(len(messages), np.int64)
    np.cumsum(length[:-1], out=offset[1:])
    return RawMessages(topics, np.array([index[t] for t, _, _ in messages], dtype=np.int64),
                       np.array([t for _, t, _ in messages], dtype=np.int64),
                       np.frombuffer(b''.join(data for _, _, data in messages), dtype=np.uint8), offset, length)


class _OrderCheck:
    """Reports gaps (a topic silent for longer than the reader's gap) and header stamps going backwards,
    block by block, in message order."""

    def __init__(self, reader: 'BagReader', with_header: dict[str, bool]) -> None:
        self.reader = reader
        self.with_header = with_header
        self.last_time: dict[str, int] = {}
        self.last_stamp: dict[str, int] = {}

    def check(self, raw: RawMessages, rows: np.ndarray) -> None:
        found: list[tuple[int, str, str, int, str]] = []
        reader = self.reader
        for index, topic in enumerate(raw.topics):
            mine = rows[raw.connection[rows] == index]
            if not len(mine):
                continue
            times = raw.time_ns[mine]
            before = np.concatenate(([self.last_time.get(topic, times[0])], times[:-1]))
            for k in np.flatnonzero(times - before > reader.gap_ns):
                previous, now = int(before[k]), int(times[k])
                found.append((int(mine[k]), 'gap', topic, previous,
                              f'no message for {(now - previous) / 1e9:.3f} s from '
                              f'{reader._rel(previous):.3f} s to {reader._rel(now):.3f} s'))
            self.last_time[topic] = int(times[-1])
            if not self.with_header.get(topic):
                continue
            stamped = mine[raw.length[mine] >= 12]
            if not len(stamped):
                continue
            stamps = header_stamps_ns(raw.buffer, raw.offset[stamped])
            high = np.maximum.accumulate(np.concatenate(([self.last_stamp.get(topic, stamps[0])], stamps)))
            for k in np.flatnonzero(stamps < high[:-1]):
                found.append((int(stamped[k]), 'out_of_order', topic, int(raw.time_ns[stamped[k]]),
                              f'header.stamp goes back {(int(high[k]) - int(stamps[k])) / 1e9:.6f} s '
                              f'at {reader._rel(int(raw.time_ns[stamped[k]])):.3f} s'))
            self.last_stamp[topic] = int(high[-1])
        for _, kind, topic, time_ns, detail in sorted(found, key=lambda issue: issue[0]):
            reader._issue(kind, topic, time_ns, detail)


def _repair_mcap(source: Path, target: Path) -> tuple[int, int]:
    """Copy the complete top-level records of a damaged mcap file and close it with a footer.

    Records are ``opcode (1 byte) + length (uint64 LE) + body``; the copy stops at the first record
    that runs past the end of the file (or a footer). Returns (bytes kept, bytes in the source).
    """
    data = source.read_bytes()
    if data[:8] != _MCAP_MAGIC:
        raise ValueError('not an mcap file (bad magic)')
    offset = 8
    while offset + 9 <= len(data):
        opcode = data[offset]
        (length,) = struct.unpack_from('<Q', data, offset + 1)
        end = offset + 9 + length
        if opcode in (0x02, 0x0F) or end > len(data):  # footer / data-end: summary follows
            break
        offset = end
    target.write_bytes(data[:offset] + _MCAP_FOOTER)
    return offset, len(data)


def _repair_sqlite(source: Path, target: Path) -> tuple[int, int]:
    """Copy a truncated sqlite3 file, cut to whole pages, with the header's page count fixed.

    SQLite refuses a file shorter than the page count in its header; with the count matching the
    file, the surviving pages are readable. Returns (bytes kept, bytes in the source).
    """
    data = bytearray(source.read_bytes())
    if data[:16] != b'SQLite format 3\x00':
        raise ValueError('not an sqlite3 file (bad header)')
    (page_size,) = struct.unpack_from('>H', data, 16)
    page_size = 65536 if page_size == 1 else page_size
    pages = len(data) // page_size
    struct.pack_into('>I', data, 28, pages)
    target.write_bytes(bytes(data[:pages * page_size]))
    shutil.copymode(source, target)
    return pages * page_size, len(data)


def copy_topics(source: str | Path, target: str | Path, topics: Sequence[str], *,
                storage: str = 'mcap', compress: bool = False) -> dict[str, int]:
    """Copy ``topics`` of bag ``source`` (bytes, bag times and offered QoS kept) to a new bag.

    Returns the message count per topic; raises BagError if a topic is not in ``source``.
    """
    counts: Counter = Counter()
    with BagReader(source) as reader, BagWriter(target, storage=storage, compress=compress) as writer:
        missing = [t for t in topics if t not in reader.topics]
        if missing:
            raise BagError(f'{source}: no topic {", ".join(missing)}')
        classes = {t: message_class(reader.topics[t].msgtype) for t in topics}
        for topic, msg_type in classes.items():
            writer.add_topic(topic, msg_type, reader.topics[topic].qos)
        for message in reader.messages(classes):
            writer.write(message.topic, message.data, message.time_ns)
            counts[message.topic] += 1
    return dict(counts)
