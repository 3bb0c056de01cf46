"""raw_blocks: a stream of raw messages (topic, bag time, bytes) cut into blocks of ``bulk.RawMessages``,
for ``BagReader`` where a storage file is not read in bulk."""
from __future__ import annotations

from typing import Iterator

import numpy as np

from walker_dynamics.bags.bulk import RawMessages


BLOCK = 2000
"""Messages per block when a bag is read message by message."""


def in_blocks(messages: Iterator[tuple[str, int, bytes]]) -> Iterator[RawMessages]:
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
