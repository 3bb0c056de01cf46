"""records: what the bag layer hands out and raises: the storage formats, a bag's topics and messages,
the problems collected while reading (``BagIssue``) and the errors."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message


STORAGE_FORMATS = ('sqlite3', 'mcap')
"""Storage identifiers accepted by :class:`BagWriter` (the two a ROS 2 Jazzy user meets)."""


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
        for rclpy's deserialization, e.g. ``walker_dynamics.interface.messages.wrench_sample``; its result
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
