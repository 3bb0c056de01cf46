"""The CDR layouts derived from the message definitions (walker_dynamics.bags.cdr_layout) against
rosbags' own serializer, and the encoders and decoders refusing a changed definition at start.

Every message type the package encodes or decodes, random values and strings (non-ASCII too) and
random sequence lengths: the bytes a Packer makes from the layout equal ``Typestore.serialize_cdr``'s,
and the layout's struct reads rosbags' bytes back as the message's values; rclpy's classes give the
same layouts as rosbags' type store.
"""
from __future__ import annotations

import random
import struct

import numpy as np
import pytest
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

from walker_dynamics.bags.cdr import WrenchDecoder, header_offsets
from walker_dynamics.bags.cdr_layout import LayoutError, message_layout, typestore_definitions
from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
from walker_dynamics.interface.message_definitions import rclpy_definitions
from walker_dynamics.interface.messages import OutputConfig, TickEncoder, TickOutputs

TYPES = ('geometry_msgs/msg/WrenchStamped', 'std_msgs/msg/Header', 'nav_msgs/msg/Odometry',
         'sensor_msgs/msg/JointState', 'geometry_msgs/msg/Vector3Stamped', 'std_msgs/msg/UInt8',
         'nav_msgs/msg/Path', 'std_msgs/msg/Float64MultiArray', 'visualization_msgs/msg/MarkerArray')
"""What the package encodes or decodes with a derived layout."""
OTHER_TYPES = ('sensor_msgs/msg/Imu', 'sensor_msgs/msg/CompressedImage', 'diagnostic_msgs/msg/DiagnosticArray',
               'sensor_msgs/msg/BatteryState')
"""A few more (int8/16/64, float32, bool, byte arrays and sequences, nested sequences of strings)."""
ALPHABET = 'abcxyz_/09ÄéΩ中 '
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
DEFINITIONS = typestore_definitions(TYPESTORE)
NUMPY = {'bool': np.bool_, 'byte': np.uint8, 'char': np.uint8, 'uint8': np.uint8, 'int8': np.int8,
         'uint16': np.uint16, 'int16': np.int16, 'uint32': np.uint32, 'int32': np.int32, 'uint64': np.uint64,
         'int64': np.int64, 'float32': np.float32, 'float64': np.float64}


def random_value(rng: random.Random, kind, detail):
    """A random value of a field for rosbags' message classes (numeric arrays and sequences as numpy)."""
    if kind == Nodetype.NAME:
        return random_message(rng, detail)
    if kind == Nodetype.BASE:
        return random_base(rng, detail[0])
    (inner_kind, inner), bound = detail
    count = bound if kind == Nodetype.ARRAY else rng.randint(0, 3)
    if inner_kind == Nodetype.BASE and inner[0] != 'string':
        return np.array([random_base(rng, inner[0]) for _ in range(count)], dtype=NUMPY[inner[0]])
    return [random_value(rng, inner_kind, inner) for _ in range(count)]


def random_base(rng: random.Random, typename: str):
    if typename == 'string':
        return ''.join(rng.choice(ALPHABET) for _ in range(rng.randint(0, 12)))
    if typename == 'bool':
        return rng.random() < 0.5
    if typename.startswith('float'):
        return float(np.float32(rng.uniform(-1e3, 1e3))) if typename == 'float32' else rng.uniform(-1e6, 1e6)
    if typename == 'byte':             # an octet (0–255) in rclpy, an int8 to rosbags: what both read alike
        return rng.randint(0, 127)
    info = np.iinfo(NUMPY[typename])
    return rng.randint(int(info.min), int(info.max))


def random_message(rng: random.Random, msgtype: str):
    fields = TYPESTORE.fielddefs[msgtype][1]
    return TYPESTORE.types[msgtype](**{name: random_value(rng, kind, detail) for name, (kind, detail) in fields})


def shape_of(msg, msgtype: str, prefix: str = '') -> dict:
    """The cdr_layout shape of a message: its strings' texts and its sequences' lengths."""
    shape = {}
    for name, (kind, detail) in TYPESTORE.fielddefs[msgtype][1]:
        shape.update(field_shape(getattr(msg, name), kind, detail, prefix + name))
    return shape


def field_shape(value, kind, detail, path: str) -> dict:
    if kind == Nodetype.NAME:
        return shape_of(value, detail, path + '.')
    if kind == Nodetype.BASE:
        return {path: value} if detail[0] == 'string' else {}
    (inner_kind, inner), _ = detail
    if kind == Nodetype.ARRAY:          # the elements' strings by path (no array of messages holds one here)
        return {f'{path}[{i}]': element for i, element in enumerate(value) if isinstance(element, str)}
    if inner_kind == Nodetype.NAME:
        return {path: [shape_of(element, inner) for element in value]}
    return {path: list(value) if inner[0] == 'string' else len(value)}


def field_value(msg, path: str):
    """The value of a field (``poses[2].pose.position.x``) of a rosbags message."""
    value = msg
    for part in path.split('.'):
        field, _, index = part.partition('[')
        value = getattr(value, field)
        if index:
            value = value[int(index[:-1])]
    return value


def leaf_values(msg, leaf) -> list:
    """The values of a leaf: one, or a run's n (``pose.covariance``, ``points[:].(x,y,z)``)."""
    if '[:].(' in leaf.name:
        path, fields = leaf.name.split('[:].(')
        return [getattr(element, name) for element in field_value(msg, path) for name in fields[:-1].split(',')]
    value = field_value(msg, leaf.name)
    return np.asarray(value).tolist() if leaf.code[:-1] and not leaf.code.endswith('s') else [value]


def numeric_leaves(layout) -> list:
    return [leaf for leaf in layout.leaves[1:] if leaf.value is None]


@pytest.mark.parametrize('msgtype', TYPES + OTHER_TYPES)
def test_the_derived_layout_packs_and_reads_the_bytes_of_rosbags_serializer(msgtype):
    rng = random.Random(msgtype)
    for _ in range(40):
        msg = random_message(rng, msgtype)
        expected = TYPESTORE.serialize_cdr(msg, msgtype)
        layout = message_layout(DEFINITIONS, msgtype, shape_of(msg, msgtype))
        arguments = numeric_leaves(layout)
        values = [leaf_values(msg, leaf) for leaf in arguments]
        packer = layout.packer([leaf.name for leaf in arguments])
        assert packer.pack(tuple(v for run in values for v in run)) == expected
        columns = [np.array([run]) if leaf.code[:-1] else np.array(run) for leaf, run in zip(arguments, values)]
        assert packer.pack_rows(columns).tobytes() == expected
        every = [[expected[:4]] if leaf.name == 'encapsulation' else [leaf.value] if leaf.value is not None
                 else leaf_values(msg, leaf) for leaf in layout.leaves]     # what the layout reads back
        assert struct.unpack(layout.format(), expected) == tuple(v for run in every for v in run)


@pytest.mark.parametrize('msgtype', TYPES + OTHER_TYPES)
def test_rclpy_classes_give_the_layouts_of_rosbags_type_store(msgtype):
    rng = random.Random(msgtype)
    for _ in range(10):
        shape = shape_of(random_message(rng, msgtype), msgtype)
        assert message_layout(rclpy_definitions, msgtype, shape).leaves == \
            message_layout(DEFINITIONS, msgtype, shape).leaves


def changed_store(msgtype: str, change) -> object:
    """A Jazzy type store whose ``msgtype`` has the fields ``change(fields)``."""
    store = get_typestore(Stores.ROS2_JAZZY)
    constants, fields = store.fielddefs[msgtype]
    store.fielddefs[msgtype] = (constants, change(list(fields)))
    return store


FLOAT64, FLOAT32 = (Nodetype.BASE, ('float64', 0)), (Nodetype.BASE, ('float32', 0))
EXTRA_FIELD = lambda fields: fields + [('w', FLOAT64)]                            # noqa: E731
SWAPPED = lambda fields: [fields[1], fields[0], *fields[2:]]                         # noqa: E731
NARROWER = lambda fields: [(name, FLOAT32) for name, _ in fields]                    # noqa: E731


@pytest.mark.parametrize('msgtype', ['geometry_msgs/msg/Vector3', 'geometry_msgs/msg/Point'])
def test_the_encoders_refuse_a_definition_with_a_field_they_do_not_set(msgtype):
    changed = typestore_definitions(changed_store(msgtype, EXTRA_FIELD))
    if msgtype.endswith('Vector3'):
        with pytest.raises(LayoutError, match=r"Odometry: .*not set \['twist.twist.linear.w'"):
            TickEncoder(OutputConfig(), changed)
    with pytest.raises(LayoutError, match=r"(Path|MarkerArray): .*not set \['.*\.w'"):
        LookaheadEncoder('odom', changed)
    TickEncoder(OutputConfig(), DEFINITIONS)        # the unchanged store: accepted
    LookaheadEncoder('odom', DEFINITIONS)


@pytest.mark.parametrize('change', [EXTRA_FIELD, SWAPPED, NARROWER], ids=['extra field', 'swapped', 'float32'])
def test_the_wrench_decoder_refuses_any_change_of_its_fields(change):
    """The decoders (and the bulk kernel) read the fields where WRENCH_FIELDS says: any change is refused."""
    with pytest.raises(LayoutError, match='WrenchStamped'):
        WrenchDecoder(typestore_definitions(changed_store('geometry_msgs/msg/Vector3', change)))
    assert WrenchDecoder(DEFINITIONS).offsets == (4, 8, 12, 8)


@pytest.mark.parametrize('change', [SWAPPED, NARROWER], ids=['swapped', 'float32'])
def test_the_encoders_write_fields_by_name_so_reordered_or_retyped_fields_give_the_new_bytes(change):
    store = changed_store('geometry_msgs/msg/Vector3', change)
    encoder = TickEncoder(OutputConfig(), typestore_definitions(store))
    outputs = TickOutputs(3, 400, *(0.25 * k for k in range(1, 16)), 5)
    Header, Time = store.types['std_msgs/msg/Header'], store.types['builtin_interfaces/msg/Time']
    Vector3, Vector3Stamped = store.types['geometry_msgs/msg/Vector3'], store.types['geometry_msgs/msg/Vector3Stamped']
    expected = store.serialize_cdr(Vector3Stamped(Header(Time(3, 400), 'base_link'),
                                                  Vector3(outputs.N1, outputs.N2, outputs.N3)),
                                   'geometry_msgs/msg/Vector3Stamped')
    assert encoder.encode(outputs)[2] == expected
    rows = encoder.encode_rows(np.array([3]), np.array([400]), np.array([outputs[2:]], dtype=float))
    assert rows[2].tobytes() == expected


def test_a_changed_header_is_refused_by_the_stamp_reader_and_the_encoders():
    changed = typestore_definitions(changed_store('std_msgs/msg/Header', EXTRA_FIELD))
    with pytest.raises(LayoutError, match='Header'):
        header_offsets(changed)
    with pytest.raises(LayoutError, match='Odometry'):
        TickEncoder(OutputConfig(), changed)
    assert header_offsets(DEFINITIONS) == (4, 8)


def test_the_unchanged_definitions_encode_what_they_did():
    """The two sources of definitions (rosbags, rclpy) give the encoders the same bytes."""
    config = OutputConfig(odom_frame_id='odöm', base_frame_id='base')
    values = np.random.default_rng(3).random((7, 16))
    rows = np.arange(7)
    assert all(np.array_equal(a, b) for a, b in zip(TickEncoder(config, DEFINITIONS).encode_rows(rows, rows, values),
                                                    TickEncoder(config).encode_rows(rows, rows, values)))


def test_a_shape_must_name_fields_of_the_definition_and_a_packer_every_leaf():
    with pytest.raises(LayoutError, match='frameid'):
        message_layout(DEFINITIONS, 'std_msgs/msg/Header', {'frameid': 'odom'})
    layout = message_layout(DEFINITIONS, 'geometry_msgs/msg/Vector3Stamped', {'header.frame_id': 'base'})
    with pytest.raises(LayoutError, match=r"not set \['vector.z'\]"):
        layout.packer(('header.stamp.sec', 'header.stamp.nanosec', 'vector.x', 'vector.y'))
    with pytest.raises(LayoutError, match=r"set twice \['vector.z'\]"):
        layout.packer(('header.stamp.sec', 'header.stamp.nanosec', 'vector.x', 'vector.y', 'vector.z'),
                      {'vector.z': 0.0})
    with pytest.raises(LayoutError, match='no definition'):
        message_layout(DEFINITIONS, 'geometry_msgs/msg/NoSuchType')
