"""The fast CDR paths (walker_dynamics.bags.cdr) against rclpy's own (de)serialization.

Decoding: random WrenchStamped messages serialized by rclpy (and the same bytes in big-endian CDR)
decode to exactly what ``rclpy.serialization.deserialize_message`` gives; bytes that are not the
plain layout go to rclpy, which decides (same value, or the same error). Encoding: TickEncoder's
bytes deserialize into the messages model_node stands for, built here with rclpy's message classes.
"""
from __future__ import annotations

import math
import random
import struct

import pytest
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8

from walker_dynamics.bags.bulk import header_stamp_ns
from walker_dynamics.bags.cdr import WrenchDecoder, typestore_layouts
from walker_dynamics.bags.cdr_layout import message_layout
from walker_dynamics.interface.message_definitions import rclpy_definitions
from std_msgs.msg import Header
from walker_dynamics.interface.messages import (
    CASTER_JOINT_NAME, ODOMETRY_DECODER, WRENCH_DECODER, OutputConfig, TickEncoder, measurement, message_sample,
    odometry_measurement, tick_outputs, wrench_sample)

from test_engine import make_runner

SPECIAL = (math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, -1.7976931348623157e308, 1e-300)
ALPHABET = 'abcxyz_/0123456789ÄéΩ中 '
unpack_wrench_stamped = WRENCH_DECODER.decode
"""The fast path of model_node and offline (laid out by rclpy's WrenchStamped)."""


def random_message(rng: random.Random) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.stamp.sec = rng.randint(-2**31, 2**31 - 1)
    msg.header.stamp.nanosec = rng.randint(0, 2**32 - 1)
    msg.header.frame_id = ''.join(rng.choice(ALPHABET) for _ in range(rng.randint(0, 40)))
    values = [rng.choice(SPECIAL) if rng.random() < 0.2 else rng.uniform(-2000.0, 2000.0) for _ in range(6)]
    force, torque = msg.wrench.force, msg.wrench.torque
    force.x, force.y, force.z, torque.x, torque.y, torque.z = values
    return msg


def big_endian(data: bytes) -> bytes:
    """The same message in big-endian CDR: every field's bytes reversed, the layout unchanged."""
    out = bytearray(data)
    out[0:2] = b'\x00\x00'
    for offset in (4, 8, 12):  # sec, nanosec, string length
        out[offset:offset + 4] = data[offset:offset + 4][::-1]
    (length,) = struct.unpack_from('<I', data, 12)
    start = 4 + ((12 + length + 7) & ~7)
    for offset in range(start, start + 48, 8):
        out[offset:offset + 8] = data[offset:offset + 8][::-1]
    return bytes(out)


def bits(values) -> tuple:
    """Exact comparison that holds for NaN and tells -0.0 from 0.0."""
    return tuple(struct.pack('<d', v) for v in values)


TYPESTORE_DECODER = WrenchDecoder(typestore_layouts())


def assert_same_sample(fast, reference) -> None:
    assert fast.stamp == reference.stamp and fast.frame_id == reference.frame_id
    assert bits(fast.wrench) == bits(reference.wrench)


def test_random_messages_decode_exactly_as_rclpy_does_in_both_byte_orders():
    rng = random.Random(20261213)
    fast_paths = 0
    for _ in range(3000):
        msg = random_message(rng)
        little = serialize_message(msg)
        for data in (little, big_endian(little)):
            reference = deserialize_message(data, WrenchStamped)
            assert_same_sample(message_sample(reference), message_sample(msg))  # rclpy reads it back
            fast = unpack_wrench_stamped(data)
            assert fast is not None  # everything rclpy writes takes the fast path
            fast_paths += 1
            assert_same_sample(fast, message_sample(reference))
            assert_same_sample(TYPESTORE_DECODER.decode(data), fast)   # laid out by rosbags' definition
            assert_same_sample(wrench_sample(data), message_sample(reference))
            assert header_stamp_ns(data) == reference.header.stamp.sec * 10**9 + reference.header.stamp.nanosec
    assert fast_paths == 6000


def test_big_endian_bytes_are_what_rclpy_reads_as_the_same_message():
    msg = random_message(random.Random(1))
    msg.wrench.force.x, msg.header.frame_id = 12.5, 'left_load_cell'
    data = big_endian(serialize_message(msg))
    assert data[:2] == b'\x00\x00' and deserialize_message(data, WrenchStamped) == msg
    assert unpack_wrench_stamped(data).wrench[0] == 12.5


def variants(data: bytes):
    """Bytes the fast path must not trust: (name, bytes)."""
    (length,) = struct.unpack_from('<I', data, 12)
    end = 16 + length
    yield 'parameter-list encapsulation', data[:1] + b'\x03' + data[2:]
    yield 'XCDR2 encapsulation', data[:1] + b'\x07' + data[2:]
    yield 'string without its NUL', data[:end - 1] + b'x' + data[end:]
    yield 'embedded NUL', data[:16] + b'\x00' + data[17:]
    yield 'invalid UTF-8', data[:16] + b'\xff' + data[17:]
    yield 'zero string length', data[:12] + struct.pack('<I', 0) + data[16:]
    yield 'absurd string length', data[:12] + struct.pack('<I', 2**31) + data[16:]
    for cut in range(0, len(data), 3):
        yield f'truncated to {cut} bytes', data[:cut]


def test_bytes_off_the_plain_layout_go_to_rclpy_and_give_its_value_or_its_error():
    msg = random_message(random.Random(5))
    msg.header.frame_id = 'right_load_cell'
    data = serialize_message(msg)
    checked = 0
    for name, variant in variants(data):
        assert unpack_wrench_stamped(variant) is None, name
        try:
            reference = message_sample(deserialize_message(variant, WrenchStamped))
        except Exception as error:  # rclpy raises RMWError (or RuntimeError) for bad bytes
            with pytest.raises(type(error)):
                wrench_sample(variant)
        else:
            assert_same_sample(wrench_sample(variant), reference)
        checked += 1
    assert checked > 20


def test_bytearray_and_memoryview_decode_like_bytes():
    data = serialize_message(random_message(random.Random(11)))
    expected = wrench_sample(data)
    for view in (bytearray(data), memoryview(data)):
        assert_same_sample(wrench_sample(view), expected)


def test_trailing_bytes_are_ignored_as_rclpy_ignores_them():
    msg = random_message(random.Random(9))
    data = serialize_message(msg) + b'\x01\x02\x03'
    assert unpack_wrench_stamped(data) is not None
    assert_same_sample(wrench_sample(data), message_sample(deserialize_message(data, WrenchStamped)))


def random_odometry(rng: random.Random) -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec = rng.randint(-2**31, 2**31 - 1)
    msg.header.stamp.nanosec = rng.randint(0, 2**32 - 1)
    msg.header.frame_id = ''.join(rng.choice(ALPHABET) for _ in range(rng.randint(0, 12)))
    msg.child_frame_id = ''.join(rng.choice(ALPHABET) for _ in range(rng.randint(0, 12)))
    number = lambda: rng.choice(SPECIAL) if rng.random() < 0.1 else rng.uniform(-50.0, 50.0)  # noqa: E731
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = (number() for _ in range(7))
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    v.x, v.y, v.z, w.x, w.y, w.z = (number() for _ in range(6))
    msg.pose.covariance = [number() for _ in range(36)]
    msg.twist.covariance = [number() for _ in range(36)]
    return msg


def odometry_big_endian(data: bytes, msg: Odometry) -> bytes:
    """The same Odometry in big-endian CDR: every number's bytes reversed, the layout unchanged."""
    shape = {'header.frame_id': len(msg.header.frame_id.encode()), 'child_frame_id': len(msg.child_frame_id.encode())}
    layout = message_layout(rclpy_definitions, 'nav_msgs/msg/Odometry', shape)
    fields = list(struct.unpack_from(layout.format('<'), data))
    for name in ('header.frame_id', 'child_frame_id'):
        at = layout.names.index(name)
        fields[at] = fields[at][3::-1] + fields[at][4:]      # its uint32 length, big-endian
    out = bytearray(struct.pack(layout.format('>'), *fields))
    out[0:2] = b'\x00\x00'
    return bytes(out)


def same_measurement(a, b) -> bool:
    return struct.pack('<d', a[0]) == struct.pack('<d', b[0]) and a[1].tobytes() == b[1].tobytes()


def test_random_odometry_reads_exactly_as_rclpy_deserializes_it_in_both_byte_orders():
    """The observer's measurement from the bytes (model_node and offline) is the one of rclpy's message, bit
    for bit (NaN, infinities, -0.0 included), whatever the lengths of the two frame ids."""
    rng = random.Random(20261224)
    for _ in range(1000):
        msg = random_odometry(rng)
        little = serialize_message(msg)
        for data in (little, odometry_big_endian(little, msg)):
            assert ODOMETRY_DECODER.decode(data) is not None        # everything rclpy writes takes the fast path
            assert same_measurement(odometry_measurement(data), measurement(deserialize_message(data, Odometry)))


def test_odometry_off_the_plain_layout_goes_to_rclpy_and_gives_its_value_or_its_error():
    msg = random_odometry(random.Random(3))
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    data = serialize_message(msg)
    child = 16 + 8                              # 'odom' + NUL is 5 bytes, padded to 8
    broken = [data[:1] + b'\x03' + data[2:], data[:16] + b'\x00' + data[17:],
              data[:child + 4] + b'\xff' + data[child + 5:], data[:child] + struct.pack('<I', 0) + data[child + 4:],
              data[:child] + struct.pack('<I', 2**31) + data[child + 4:],
              *(data[:cut] for cut in range(0, len(data), 37))]
    for variant in broken:
        assert ODOMETRY_DECODER.decode(variant) is None
        try:
            reference = measurement(deserialize_message(variant, Odometry))
        except Exception as error:  # rclpy raises RMWError (or RuntimeError) for bad bytes
            with pytest.raises(type(error)):
                odometry_measurement(variant)
        else:
            assert same_measurement(odometry_measurement(variant), reference)


@pytest.mark.parametrize('odom, base', [('odom', 'base_link'), ('o', 'b'), ('odöm_frame', 'walker/base_link_xyz')])
def test_encoded_tick_messages_deserialize_into_the_messages_model_node_publishes(odom, base):
    runner = make_runner()
    runner.tick(1.0)
    runner.on_wrench('left', 1.0, [0.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    runner.on_wrench('right', 1.0, [40.0, 14.0, 0.0, 0.0, 0.0, 0.0])  # pushes sideways: a slip mode
    config = OutputConfig(odom_frame_id=odom, base_frame_id=base,
                          pose_covariance_diagonal=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    encoder = TickEncoder(config)
    for k in range(1, 61):
        result, = runner.tick(1.0 + k / 200.0)
        messages = expected_messages(tick_outputs(result), config)
        encoded = dict(zip(TickEncoder.TOPICS, encoder.encode(tick_outputs(result))))
        expected = {
            '/walker/predicted_odom': (messages[0], Odometry),
            '/walker/caster_joint': (messages[1], JointState),
            '/walker/normal_forces': (messages[2], Vector3Stamped),
            '/walker/constraint_forces': (messages[3], Vector3Stamped),
            '/walker/slip_mode': (messages[4], UInt8),
        }
        assert set(encoded) == set(expected)
        for topic, (message, msg_type) in expected.items():
            assert deserialize_message(encoded[topic], msg_type) == message, topic
    assert messages[0].pose.pose.position.x != 0.0 and messages[1].velocity[0] != 0.0


def expected_messages(out, config: OutputConfig) -> tuple:
    """The five messages of a tick's outputs, built field by field with rclpy's classes."""
    def header(frame: str) -> Header:
        h = Header(frame_id=frame)
        h.stamp.sec, h.stamp.nanosec = out.sec, out.nanosec
        return h
    odometry = Odometry(header=header(config.odom_frame_id), child_frame_id=config.base_frame_id)
    for covariance, diagonal in ((odometry.pose.covariance, config.pose_covariance_diagonal),
                                 (odometry.twist.covariance, config.twist_covariance_diagonal)):
        for i, variance in enumerate(diagonal):
            covariance[7 * i] = variance
    pose, twist = odometry.pose.pose, odometry.twist.twist
    pose.position.x, pose.position.y, pose.orientation.z, pose.orientation.w = out.x, out.y, out.qz, out.qw
    twist.linear.x, twist.linear.y, twist.angular.z = out.v_forward, out.v_left, out.yaw_rate
    joint = JointState(header=header(config.base_frame_id), name=[CASTER_JOINT_NAME], position=[out.theta_c],
                       velocity=[out.theta_c_rate])
    normal = Vector3Stamped(header=header(config.base_frame_id))
    normal.vector.x, normal.vector.y, normal.vector.z = out.N1, out.N2, out.N3
    constraint = Vector3Stamped(header=header(config.base_frame_id))
    constraint.vector.x, constraint.vector.y = out.lambda1, out.lambda2
    return odometry, joint, normal, constraint, UInt8(data=out.slip_mode)
