"""The bit-for-bit comparison of compare: model_node's outputs (recorded live, or read from a bag)
as tables of ticks and of predictions keyed by stamp (ns), one table against another, and a recording
kept as a bag.

Used by ``tools.live.compare`` (which runs the live chain); starts no ROS graph (rclpy only deserializes).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np


@dataclass
class Record:
    """Outputs of one run per topic in arrival (bag) order: serialized messages and their times (ns)."""

    messages: dict[str, list[bytes]] = field(default_factory=dict)
    times: dict[str, list[int]] = field(default_factory=dict)

    def add(self, topic: str, data: bytes, time_ns: int) -> None:
        self.messages.setdefault(topic, []).append(bytes(data))
        self.times.setdefault(topic, []).append(time_ns)


TICK_FIELDS = ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'v_x', 'v_y', 'v_z', 'w_x', 'w_y', 'w_z',
               'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'lambda_z', 'slip_mode')
"""The values of a tick: odometry pose (m, quaternion) and twist (m/s, rad/s), N (N), λ (N), slip byte."""


def tick_table(record: Record) -> dict[int, np.ndarray]:
    """stamp ns → TICK_FIELDS of every tick in ``record`` (the k-th slip mode is the k-th odometry's)."""
    from geometry_msgs.msg import Vector3Stamped
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import UInt8

    from walker_dynamics.interface.messages import CONSTRAINT_FORCES_TOPIC, NORMAL_FORCES_TOPIC, ODOMETRY_TOPIC, \
        SLIP_MODE_TOPIC

    def vectors(topic: str) -> dict[int, tuple[float, ...]]:
        out = {}
        for data in record.messages.get(topic, []):
            msg = deserialize_message(data, Vector3Stamped)
            out[_ns(msg.header.stamp)] = (msg.vector.x, msg.vector.y, msg.vector.z)
        return out

    normal, constraint = vectors(NORMAL_FORCES_TOPIC), vectors(CONSTRAINT_FORCES_TOPIC)
    slips = [deserialize_message(data, UInt8).data for data in record.messages.get(SLIP_MODE_TOPIC, [])]
    table = {}
    for k, data in enumerate(record.messages.get(ODOMETRY_TOPIC, [])):
        msg = deserialize_message(data, Odometry)
        stamp = _ns(msg.header.stamp)
        pose, twist = msg.pose.pose, msg.twist.twist
        table[stamp] = np.array((
            pose.position.x, pose.position.y, pose.position.z, pose.orientation.x, pose.orientation.y,
            pose.orientation.z, pose.orientation.w, twist.linear.x, twist.linear.y, twist.linear.z,
            twist.angular.x, twist.angular.y, twist.angular.z,
            *normal.get(stamp, (math.nan,) * 3), *constraint.get(stamp, (math.nan,) * 3),
            slips[k] if k < len(slips) else math.nan))
    return table


def prediction_table(record: Record) -> dict[int, np.ndarray]:
    """stamp ns → the predicted path's and the stop path's poses and the summary (the k-th summary is
    the k-th predicted path's) of every look-ahead in ``record``."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from walker_dynamics.interface.messages import LOOKAHEAD_TOPIC, PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC

    def paths(topic: str) -> list[tuple[int, list[float]]]:
        out = []
        for data in record.messages.get(topic, []):
            msg = deserialize_message(data, PathMsg)
            out.append((_ns(msg.header.stamp), [v for p in msg.poses for v in (
                _ns(p.header.stamp), p.pose.position.x, p.pose.position.y, p.pose.orientation.z,
                p.pose.orientation.w)]))
        return out

    stops = dict(paths(STOP_PATH_TOPIC))
    summaries = [list(deserialize_message(data, Float64MultiArray).data)
                 for data in record.messages.get(LOOKAHEAD_TOPIC, [])]
    return {stamp: np.array([*poses, *stops.get(stamp, [math.nan]), *(summaries[k] if k < len(summaries)
                                                                      else [math.nan])])
            for k, (stamp, poses) in enumerate(paths(PREDICTED_PATH_TOPIC))}


@dataclass(frozen=True)
class Comparison:
    """Live against reference on the reference's ticks (stamp ns → values)."""

    reference: int
    live: int
    identical: int
    missing: int
    first: Optional[str]
    worst: float
    worst_field: str

    @property
    def share(self) -> float:
        """Identical ticks / reference ticks (1.0 for an empty reference)."""
        return self.identical / self.reference if self.reference else 1.0


def compare_tables(live: dict[int, np.ndarray], reference: dict[int, np.ndarray],
                   fields: Optional[Sequence[str]] = None) -> Comparison:
    """Compare bit for bit (NaN equals NaN: a value absent on both sides); ``fields`` names the columns
    (None: values of any length, e.g. paths, named by their index)."""
    identical = missing = 0
    first, worst, worst_field = None, 0.0, ''
    start = min(reference) if reference else 0
    for stamp in sorted(reference):
        expected, got = reference[stamp], live.get(stamp)
        if got is None:
            missing += 1
            first = first or f'tick at {(stamp - start) * 1e-9:.3f} s (stamp {stamp} ns): not published live'
            continue
        if got.shape == expected.shape and np.array_equal(got, expected, equal_nan=True):
            identical += 1
            continue
        if got.shape != expected.shape:
            difference, name = math.inf, f'{len(got)} values live, {len(expected)} in the reference'
        else:
            diff = np.abs(got - expected)
            diff[np.isnan(got) & np.isnan(expected)] = 0.0
            diff[np.isnan(diff)] = math.inf
            index = int(np.argmax(diff))
            difference = float(diff[index])
            name = fields[index] if fields is not None else f'value {index}'
            if first is None:
                first = (f'tick at {(stamp - start) * 1e-9:.3f} s (stamp {stamp} ns): {name} live '
                         f'{float(got[index])!r}, reference {float(expected[index])!r} (|Δ| {difference:.3g})')
        if difference > worst:
            worst, worst_field = difference, name
    return Comparison(len(reference), len(live), identical, missing, first, worst, worst_field)


def reference_record(bag: str | Path, topics: Iterable[str]) -> Record:
    """The messages of ``topics`` in a bag of model_node's outputs, in bag order."""
    from walker_dynamics.bags import BagReader, message_class

    record = Record()
    with BagReader(bag) as reader:
        wanted = {name: message_class(reader.topics[name].msgtype) for name in topics if name in reader.topics}
        for message in reader.messages(wanted):
            record.add(message.topic, message.data, message.time_ns)
    return record


def write_record(record: Record, topics: dict[str, type], out: Path) -> None:
    """The recorded outputs as a bag (mcap) in ``out``, in their order, to serve as a ``--reference``."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from walker_dynamics.bags import BagWriter

    with BagWriter(out, storage='mcap') as writer:
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        names, times, datas = [], [], []
        for topic, msg_type in topics.items():
            writer.add_topic(topic, msg_type, qos)
            names += [topic] * len(record.messages.get(topic, []))
            times += record.times.get(topic, [])
            datas += record.messages.get(topic, [])
        order = sorted(range(len(names)), key=lambda i: times[i])   # stable: each topic keeps its order
        writer.write_many([names[i] for i in order], [times[i] for i in order], [datas[i] for i in order])


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec
