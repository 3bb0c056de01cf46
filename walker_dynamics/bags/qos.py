"""qos: a topic's offered QoS between rclpy (``QoSProfile``) and the ``rosbags`` metadata (``Qos``)."""
from __future__ import annotations

from typing import Sequence

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime


_INT64_MAX = 2**63 - 1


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
