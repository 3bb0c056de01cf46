"""BagRecorder: an rclpy node writing topics to a rosbag2 bag through walker_dynamics.bags.

Subscriptions are raw (serialized bytes straight from the middleware into the bag, nothing is
deserialized); the bag time of a message is the node clock when it is received, as with
``ros2 bag record``. Each topic is recorded with the QoS of its publisher (sensor-data topics best
effort), and the offered QoS is stored in the bag so ``replay`` republishes with it. The writer's
kernels are loaded when the recorder is made (wrap it in ``compiling.announced``: with an empty cache
they compile), not on the first chunk: a recorder that stalls there delays every message it receives
meanwhile, which a bag's receive times keep.
"""
from __future__ import annotations

from collections import Counter
from typing import Mapping

from rclpy.node import Node
from rclpy.qos import QoSProfile

from walker_dynamics.bags import BagWriter


class BagRecorder(Node):
    """Records ``topics`` (name → (rclpy message class, QoS)) into ``writer`` (an open BagWriter)."""

    def __init__(self, writer: BagWriter, topics: Mapping[str, tuple[type, QoSProfile]],
                 name: str = 'walker_recorder', **kwargs) -> None:
        super().__init__(name, **kwargs)
        self._writer = writer
        writer.load_kernels()
        self.counts: Counter = Counter()
        for topic, (msg_type, qos) in topics.items():
            writer.add_topic(topic, msg_type, qos)
            self.create_subscription(msg_type, topic, self._callback(topic), qos, raw=True)

    def _callback(self, topic: str):
        def on_message(data: bytes) -> None:
            self._writer.write(topic, data, self.get_clock().now().nanoseconds)
            self.counts[topic] += 1
        return on_message
