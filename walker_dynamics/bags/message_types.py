"""message_types: ROS 2 message types by name: rclpy classes, and their definitions and hashes from the
Jazzy type store of ``rosbags``."""
from __future__ import annotations

import functools
import importlib

from rosbags.typesys import Stores, get_typestore


_TYPESTORE = None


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


def has_header(msg_type: type) -> bool:
    """Whether the message's first field is a std_msgs/Header."""
    fields = msg_type.get_fields_and_field_types()
    return next(iter(fields.items()), ('', ''))[1] == 'std_msgs/Header'


def typestore():
    """The Jazzy type store of ``rosbags``."""
    global _TYPESTORE  # one Jazzy type store per process (building it takes ~0.1 s)
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


@functools.lru_cache(maxsize=None)
def message_definition(msgtype: str) -> tuple[str, str]:
    """The ros2msg definition and RIHS01 hash of a type of the Jazzy type store (made once a process)."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0], typestore().hash_rihs01(msgtype)
