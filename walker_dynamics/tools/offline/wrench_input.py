"""wrench_input: the handle wrenches of a bag, read and decoded in bulk, as the arrays a whole-bag run takes."""
from __future__ import annotations


import numpy as np
from geometry_msgs.msg import WrenchStamped

from walker_dynamics.bags import BagMessage, BagReader
from walker_dynamics.bags.bulk import decode_wrench_stamped
from walker_dynamics.interface.messages import WRENCH_DECODER, WRENCH_TOPICS, wrench_sample
from walker_dynamics.parameters import HANDLES


def wrench_samples(reader: BagReader) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The wrench messages of a bag as the arrays of ``engine.loop.run_loop``: receive time (ns),
    handle (−1: undecodable, reported, it only advances the clock), header stamp (s), wrench.

    Messages in the plain layout are decoded in bulk (``bulk.decode_wrench_stamped``); the rest one
    by one with ``messages.wrench_sample`` (the fast CDR path, else rclpy), as model_node reads them.
    """
    handle_of = {topic: index for index, topic in enumerate(WRENCH_TOPICS[h] for h in HANDLES)}
    parts = []
    for raw, rows, classes in reader.blocks({topic: WrenchStamped for topic in handle_of}):
        handles = np.full(len(rows), -1, np.int64)
        connection_handle = np.array([handle_of.get(t, -1) for t in raw.topics], dtype=np.int64)
        handles[:] = connection_handle[raw.connection[rows]]
        frame_ids = {}
        for index, topic in enumerate(raw.topics):
            first = rows[raw.connection[rows] == index][:1]
            sample = WRENCH_DECODER.decode(raw.data(int(first[0]))) if len(first) else None
            if sample is not None:
                frame_ids[index] = sample.frame_id.encode('utf-8')
        decoded = decode_wrench_stamped(raw, rows, frame_ids, WRENCH_DECODER.offsets)
        stamps, wrenches = decoded.stamp, decoded.wrench
        for k in np.flatnonzero(~decoded.ok):
            i = int(rows[k])
            topic = raw.topics[raw.connection[i]]
            sample = reader.decode(BagMessage(topic, int(raw.time_ns[i]), raw.data(i), classes[topic]), wrench_sample)
            if sample is None:
                handles[k] = -1
            else:
                stamps[k], wrenches[k] = sample.stamp, sample.wrench
        parts.append((raw.time_ns[rows], handles, stamps, wrenches))
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 6))
    return tuple(np.concatenate(column) for column in zip(*parts))
