"""The definitions of the installed rclpy message classes (``Msg.SLOT_TYPES``, the field names of
``get_fields_and_field_types()``), in the form ``bags.cdr_layout`` derives layouts from: the encoders of
the nodes are laid out by the very classes rclpy reads their bytes back with."""
from __future__ import annotations

import functools

from rosbags.interfaces import Nodetype
from rosidl_parser import definition as idl

from walker_dynamics.bags.message_types import message_class

_BASIC = {'double': 'float64', 'float': 'float32', 'boolean': 'bool', 'octet': 'byte', 'char': 'uint8'}
"""IDL names of the primitive types → ROS 2 .msg names (the others, e.g. int32, are the same)."""


@functools.lru_cache(maxsize=None)
def rclpy_definitions(msgtype: str) -> tuple[tuple[str, tuple], ...]:
    """The fields of ``pkg/msg/Name`` as rclpy's class describes them (cdr_layout.Definitions)."""
    cls = message_class(msgtype)
    return tuple((name, _node(slot)) for name, slot in zip(cls.get_fields_and_field_types(), cls.SLOT_TYPES))


def _node(slot) -> tuple:
    if isinstance(slot, idl.NamespacedType):
        return Nodetype.NAME, '/'.join((*slot.namespaces, slot.name))
    if isinstance(slot, idl.AbstractGenericString):
        return Nodetype.BASE, ('string', slot.maximum_size if slot.has_maximum_size() else 0)
    if isinstance(slot, idl.BasicType):
        return Nodetype.BASE, (_BASIC.get(slot.typename, slot.typename), 0)
    if isinstance(slot, idl.Array):
        return Nodetype.ARRAY, (_node(slot.value_type), slot.size)
    if isinstance(slot, idl.AbstractSequence):
        return Nodetype.SEQUENCE, (_node(slot.value_type), slot.maximum_size if slot.has_maximum_size() else 0)
    raise LookupError(f'no CDR layout for the field type {type(slot).__name__}')
