"""odometry_input: a bag's measured odometry (nav_msgs/Odometry) as the arrays of the observer in a whole-bag run."""
from __future__ import annotations

import numpy as np
from nav_msgs.msg import Odometry

from walker_dynamics.bags import BagReader
from walker_dynamics.engine.layout import MEASUREMENT_SIZE
from walker_dynamics.interface.messages import odometry_measurement

ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'


class OdometryTopicError(ValueError):
    """The observer's topic is not in the bag, or not nav_msgs/Odometry; the message says which in one line."""


def check_odometry_topic(reader: BagReader, topic: str) -> None:
    """Raise OdometryTopicError unless ``topic`` is a nav_msgs/Odometry topic of the bag."""
    info = reader.topics.get(topic)
    if info is None:
        raise OdometryTopicError(f'{reader.path}: no odometry topic {topic} for --observer (topics: '
                                 f'{", ".join(sorted(reader.topics))})')
    if info.msgtype != ODOMETRY_TYPE:
        raise OdometryTopicError(f'{reader.path}: --observer topic {topic} is {info.msgtype}, not {ODOMETRY_TYPE}')


def odometry_measurements(reader: BagReader, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The messages of ``topic`` in bag order as ``engine.loop.run_loop``'s odometry: receive time (ns),
    header stamp (s), MEASUREMENT_SIZE values each (``messages.odometry_measurement``, as model_node reads them);
    an undecodable message is reported by the reader and left out."""
    check_odometry_topic(reader, topic)
    times, stamps, rows = [], [], []
    for message in reader.messages({topic: Odometry}):
        decoded = reader.decode(message, odometry_measurement)
        if decoded is None:
            continue
        stamp, values = decoded
        times.append(message.time_ns)
        stamps.append(stamp)
        rows.append(values)
    values = np.array(rows, dtype=float).reshape(len(rows), MEASUREMENT_SIZE)
    return np.array(times, dtype=np.int64), np.array(stamps, dtype=float), values
