"""writer: rosbag2 bags (sqlite3 ``.db3`` or ``mcap``, with ``metadata.yaml``) written from rclpy messages or
their serialized bytes, and a bag's topics copied into a new bag."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import CompressionMode, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9

from walker_dynamics.bags.bulk import RawMessages
from walker_dynamics.bags.mcap_writer import BAG_VERSION, McapBag
from walker_dynamics.bags.message_types import message_class, message_definition, type_name, typestore
from walker_dynamics.bags.qos import qos_to_rosbags
from walker_dynamics.bags.reader import BagReader
from walker_dynamics.bags.records import STORAGE_FORMATS, BagError, BagWriteError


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
                    topic, name, typestore=typestore(), offered_qos_profiles=offered)
                return
            if topic in self._connections:
                raise BagWriteError(f'topic {topic} was added twice to {self.path}')
            definition, rihs01 = message_definition(name)
            self._connections[topic] = self._mcap.add_topic(topic, name, definition, rihs01, dump_qos_v9(offered))
        except (WriterError, KeyError) as err:
            raise BagWriteError(f'cannot add topic {topic}: {err}') from None

    def load_kernels(self) -> None:
        """Load (or compile) the kernels that writing messages will call, now (mcap: the chunk packer;
        sqlite3: none), so that a live recorder does not stall on its first chunk."""
        if self._mcap is not None:
            self._mcap.load_kernels()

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
