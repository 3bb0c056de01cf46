"""reader: rosbag2 bags (sqlite3 ``.db3`` or ``mcap``, with ``metadata.yaml``) read as rclpy messages.

The container format is handled by the ``rosbags`` library; the messages are serialized and
deserialized by rclpy (``rclpy.serialization``), so offline tools decode exactly what a node receives.
Reading never dies on a damaged bag: problems (a missing ``metadata.yaml``, a truncated storage file,
foreign topics, unknown types, gaps, header stamps going backwards, undecodable messages) are
collected as :class:`BagIssue` entries while every readable message is still delivered.

Times are bag receive times in integer nanoseconds (``time_ns``); header stamps are separate."""
from __future__ import annotations

import contextlib
import sqlite3
import struct
import tempfile
from collections import Counter
from pathlib import Path, PurePath
from typing import Any, Callable, Iterator, Mapping, Optional

import numpy as np
import yaml
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.rosbag2.metadata import parse_qos

from walker_dynamics.bags.bulk import BulkReadError, RawMessages, header_stamps_ns, read_sqlite, scan_mcap
from walker_dynamics.bags.cdr import header_offsets
from walker_dynamics.bags.mcap_writer import BAG_VERSION
from walker_dynamics.bags.message_types import has_header, message_class, type_name
from walker_dynamics.bags.qos import qos_from_rosbags
from walker_dynamics.bags.raw_blocks import in_blocks
from walker_dynamics.bags.records import (
    STORAGE_FORMATS, BagDecodeError, BagIssue, BagMessage, BagOpenError, TopicInfo)
from walker_dynamics.bags.salvage import repair_mcap, repair_sqlite


_YamlLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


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
        the storage files by ``bulk`` (rosbags' reader parses it with pure-Python YAML).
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
                kept, total = repair_mcap(storage, repaired)
                self._reader = self._open_rosbags(repaired)
            else:
                kept, total = repair_sqlite(storage, repaired)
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
        order = _OrderCheck(self, {t: has_header(c) for t, c in classes.items()})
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
            yield from in_blocks(self._raw())
            return
        yield from in_blocks(self._raw_sqlite())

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
            stamped = mine[raw.length[mine] >= header_offsets()[1] + 4]
            if not len(stamped):
                continue
            stamps = header_stamps_ns(raw.buffer, raw.offset[stamped], *header_offsets())
            high = np.maximum.accumulate(np.concatenate(([self.last_stamp.get(topic, stamps[0])], stamps)))
            for k in np.flatnonzero(stamps < high[:-1]):
                found.append((int(stamped[k]), 'out_of_order', topic, int(raw.time_ns[stamped[k]]),
                              f'header.stamp goes back {(int(high[k]) - int(stamps[k])) / 1e9:.6f} s '
                              f'at {reader._rel(int(raw.time_ns[stamped[k]])):.3f} s'))
            self.last_stamp[topic] = int(high[-1])
        for _, kind, topic, time_ns, detail in sorted(found, key=lambda issue: issue[0]):
            reader._issue(kind, topic, time_ns, detail)
