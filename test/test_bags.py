"""rosbag2 read/write (walker_dynamics.bags): real sqlite3 and mcap bags on disk, damaged on purpose."""
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from walker_dynamics.bags import BagOpenError, BagReader, BagWriter
from walker_dynamics.bags.bulk import header_stamp_ns
from walker_dynamics.bags.mcap_writer import CHUNK_SIZE, McapBag, metadata_text

pytestmark = pytest.mark.usefixtures('compiled_kernels')

LEFT = '/walker/left_handle/wrench'
ODOM = '/walker/predicted_odom'
T0 = 1_700_000_000_000_000_000
STEP = 1_000_000  # 1 kHz


def wrench(i: int, stamp_ns: int) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = 'left_load_cell'
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = 0.5 * i, -1.25 * i, 3.0
    msg.wrench.torque.z = math.sin(i)
    return msg


def write_bag(path, storage, times, *, extra=(), stamps=None):
    """Wrenches at the given bag times (header stamp = bag time unless ``stamps``), odometry at
    every tenth, plus ``extra`` (topic, msg) pairs at the first time."""
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic(LEFT, WrenchStamped, qos_profile_sensor_data)
        bag.add_topic(ODOM, Odometry, QoSProfile(depth=10))
        for topic, msg in extra:
            bag.add_topic(topic, type(msg))
            bag.write(topic, msg, times[0])
        for i, t in enumerate(times):
            bag.write(LEFT, wrench(i, stamps[i] if stamps else t), t)
            if i % 10 == 0:
                odom = Odometry()
                odom.pose.pose.position.x = 0.01 * i
                bag.write(ODOM, odom, t)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_round_trip_keeps_values_times_types_and_qos(tmp_path, storage):
    times = [T0 + i * STEP for i in range(300)]
    write_bag(tmp_path / 'bag', storage, times)
    with BagReader(tmp_path / 'bag') as bag:
        assert bag.topics[LEFT].msgtype == 'geometry_msgs/msg/WrenchStamped'
        assert bag.topics[LEFT].count == 300 and bag.topics[ODOM].count == 30
        assert bag.topics[LEFT].qos.reliability == ReliabilityPolicy.BEST_EFFORT
        assert bag.topics[ODOM].qos.reliability == ReliabilityPolicy.RELIABLE
        assert (bag.start_ns, bag.end_ns) == (times[0], times[-1])
        messages = list(bag.messages())
        assert bag.issues == []
    wrenches = [m for m in messages if m.topic == LEFT]
    assert [m.time_ns for m in wrenches] == times
    for i, m in enumerate(wrenches):
        msg = m.decode()
        assert msg.wrench.force.y == -1.25 * i and msg.wrench.torque.z == math.sin(i)
        assert msg.header.frame_id == 'left_load_cell'
        assert header_stamp_ns(m.data) == times[i]
    odoms = [m.decode() for m in messages if m.topic == ODOM]
    assert [o.pose.pose.position.x for o in odoms] == [0.01 * i for i in range(0, 300, 10)]


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_metadata_has_every_field_rosbag2_jazzy_reads(tmp_path, storage):
    """Fields and types as rosbag2_storage/yaml.hpp decodes metadata version 9 (ros2 bag info)."""
    times = [T0 + i * STEP for i in range(50)]
    write_bag(tmp_path / 'bag', storage, times)
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert info['storage_identifier'] == storage
    assert info['duration']['nanoseconds'] == times[-1] - times[0]
    assert info['starting_time']['nanoseconds_since_epoch'] == times[0]
    assert info['message_count'] == 55
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert 'custom_data' in info and isinstance(info['ros_distro'], str)
    suffix = '.db3' if storage == 'sqlite3' else '.mcap'
    assert [p.endswith(suffix) for p in info['relative_file_paths']] == [True]
    assert (tmp_path / 'bag' / info['relative_file_paths'][0]).is_file()
    assert info['files'][0]['message_count'] == 55
    assert info['files'][0]['path'] == info['relative_file_paths'][0]
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {n: t['message_count'] for n, t in topics.items()} == {LEFT: 50, ODOM: 5}
    left = topics[LEFT]['topic_metadata']
    assert left['type'] == 'geometry_msgs/msg/WrenchStamped'
    assert left['serialization_format'] == 'cdr'
    assert re.fullmatch(r'RIHS01_[0-9a-f]{64}', left['type_description_hash'])
    qos = left['offered_qos_profiles']  # version 9: a YAML list with string enums
    assert qos[0]['reliability'] == 'best_effort' and qos[0]['history'] == 'keep_last'
    assert qos[0]['depth'] == 5


def truncate_storage(bag_dir, fraction):
    data_file = next(p for p in bag_dir.iterdir() if p.suffix in ('.db3', '.mcap'))
    data_file.write_bytes(data_file.read_bytes()[:int(data_file.stat().st_size * fraction)])
    return data_file


def test_truncated_mcap_is_salvaged_up_to_the_damage_and_reported(tmp_path):
    """An mcap recording cut short (a killed recorder, a partial copy): the complete records are read."""
    times = [T0 + i * STEP for i in range(20000)]
    write_bag(tmp_path / 'bag', 'mcap', times)
    data_file = truncate_storage(tmp_path / 'bag', 0.5)
    with BagReader(tmp_path / 'bag') as bag:
        wrenches = [m for m in bag.messages() if m.topic == LEFT]
        kinds = [i.kind for i in bag.issues]
        text = '\n'.join(bag.issue_summary())
    assert kinds == ['truncated'], text
    assert data_file.name in text and 'lost' in text
    assert 5000 < len(wrenches) < 15000
    # the salvaged part is the original prefix, value for value
    assert [m.time_ns for m in wrenches] == times[:len(wrenches)]
    assert wrenches[-1].decode().wrench.force.x == 0.5 * (len(wrenches) - 1)


def test_truncated_sqlite_reads_what_sqlite_can_or_says_clearly_why_not(tmp_path):
    """SQLite reads a truncated file only while the b-tree pages it walks survive: here the cut
    removes interior pages, so nothing is recoverable and the error names the file and the cause."""
    write_bag(tmp_path / 'bag', 'sqlite3', [T0 + i * STEP for i in range(20000)])
    truncate_storage(tmp_path / 'bag', 0.5)
    with pytest.raises(BagOpenError, match=r'bag\.db3: unreadable \(.*malformed.*no message could'):
        BagReader(tmp_path / 'bag')


def test_missing_metadata_reads_the_storage_file_and_says_so(tmp_path):
    times = [T0 + i * STEP for i in range(100)]
    write_bag(tmp_path / 'bag', 'sqlite3', times)
    (tmp_path / 'bag' / 'metadata.yaml').unlink()
    with BagReader(tmp_path / 'bag') as bag:
        assert len([m for m in bag.messages() if m.topic == LEFT]) == 100
        assert [i.kind for i in bag.issues] == ['metadata']
        assert 'metadata.yaml' in str(bag.issues[0])


def test_garbage_is_a_clear_open_error(tmp_path):
    (tmp_path / 'bag').mkdir()
    (tmp_path / 'bag' / 'bag_0.mcap').write_bytes(b'this is not a bag' * 100)
    with pytest.raises(BagOpenError, match='bag_0.mcap'):
        BagReader(tmp_path / 'bag')
    with pytest.raises(BagOpenError, match='no such bag'):
        BagReader(tmp_path / 'nothing')


def test_gap_out_of_order_and_foreign_topic_are_reported_and_the_rest_delivered(tmp_path):
    times = [T0 + i * STEP for i in range(100)] + [T0 + 600 * STEP + i * STEP for i in range(100)]
    stamps = list(times)
    stamps[150] = stamps[140]  # header stamp 9 ms behind its predecessor
    chatter = String(data='hello')
    write_bag(tmp_path / 'bag', 'mcap', times, stamps=stamps, extra=[('/chatter', chatter)])
    with BagReader(tmp_path / 'bag', gap_s=0.1) as bag:
        got = list(bag.messages({LEFT: WrenchStamped}))
        issues = [(i.kind, i.topic) for i in bag.issues]
        by_kind = {i.kind: i for i in bag.issues}
    assert [m.time_ns for m in got] == times  # nothing dropped by the reader
    assert sorted(issues) == [('foreign_topic', '/chatter'), ('foreign_topic', ODOM),
                              ('gap', LEFT), ('out_of_order', LEFT)]
    assert '0.501 s from 0.099 s to 0.600 s' in by_kind['gap'].detail
    assert by_kind['out_of_order'].time_ns == times[150]
    assert 'goes back 0.009000 s' in by_kind['out_of_order'].detail
    assert '1 messages of std_msgs/msg/String' in str(bag.issues[issues.index(('foreign_topic', '/chatter'))])


def test_topic_of_wrong_type_is_reported_not_decoded(tmp_path):
    with BagWriter(tmp_path / 'bag') as bag:
        bag.add_topic(LEFT, String)
        bag.write(LEFT, String(data='x'), T0)
    with BagReader(tmp_path / 'bag') as bag:
        assert list(bag.messages({LEFT: WrenchStamped})) == []
        assert [i.kind for i in bag.issues] == ['wrong_type']
        assert 'std_msgs/msg/String instead of geometry_msgs/msg/WrenchStamped' in bag.issues[0].detail


def rosbags_reference(path, topics, times, datas):
    """The same messages written one by one by rosbags' own Writer (the writer this package used before)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from walker_dynamics.bags.message_types import typestore
    from walker_dynamics.bags.qos import qos_to_rosbags
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, 'geometry_msgs/msg/WrenchStamped', typestore=typestore(),
                                                    offered_qos_profiles=[qos_to_rosbags(qos_profile_sensor_data)])
                       for topic in dict.fromkeys(topics)}
        for topic, t, data in zip(topics, times, datas):
            writer.write(connections[topic], t, data)


@pytest.mark.parametrize('compress', [False, True])
def test_the_mcap_writer_reads_back_as_rosbags_own_writer_and_passes_the_mcap_reader(tmp_path, compress):
    """Bulk and one-by-one writes, across chunk boundaries (the first chunk fills to exactly 1 MiB, then
    takes one more message, as rosbags' chunks do): the same messages, topics, types, QoS and metadata
    as rosbags' Writer one by one; the mcap library's reader checks every record and CRC."""
    from mcap.reader import make_reader
    record = 9 + 22                                       # opcode, length, message header
    first = 2**20 - 999 * (record + 969) - record         # 1000 records end at exactly 1 MiB
    datas = [b'\x00\x01\x00\x00' + bytes(first - 4)] + [b'\x00\x01\x00\x00' + bytes(965)] * 2000
    datas += [b'\x00\x01\x00\x00' + bytes([i % 251]) * (i % 700) for i in range(3000)]   # sizes vary
    topics = [LEFT if i % 3 else ODOM for i in range(len(datas))]
    times = [T0 + 1_000 * i for i in range(len(datas))]
    for name, bulk in (('bulk', True), ('single', False)):
        with BagWriter(tmp_path / name, storage='mcap', compress=compress) as bag:
            for topic in dict.fromkeys(topics):
                bag.add_topic(topic, WrenchStamped, qos_profile_sensor_data)
            if bulk:
                bag.write_many(topics, times, datas)
            else:
                for topic, t, d in zip(topics, times, datas):
                    bag.write(topic, d, t)
    rosbags_reference(tmp_path / 'rosbags', topics, times, datas)
    seen = {}
    for name in ('bulk', 'single', 'rosbags'):
        with BagReader(tmp_path / name) as reader:
            assert reader.issues == []
            seen[name] = ([(m.topic, m.time_ns, m.data) for m in reader.messages()],
                          {t: (i.msgtype, i.count, i.qos) for t, i in reader.topics.items()},
                          (reader.start_ns, reader.end_ns))
        with open(next((tmp_path / name).glob('*.mcap')), 'rb') as stream:
            mcap = make_reader(stream, validate_crcs=True)
            summary = mcap.get_summary()
            assert summary.statistics.message_count == len(datas) and len(summary.chunk_indexes) > 2
            assert [m.log_time for _, _, m in mcap.iter_messages(log_time_order=False)] == times
        meta = yaml.safe_load((tmp_path / name / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        keys = ('version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
                'topics_with_message_count')
        seen[name] += ({k: meta[k] for k in keys},)
    assert seen['bulk'] == seen['single'] == seen['rosbags'] and len(seen['bulk'][0]) == 5001


def test_metadata_yaml_is_pyyamls_dump_for_bags_of_the_same_topics_with_other_times_and_counts(tmp_path):
    """metadata.yaml's text is dumped once per set of topics and its times and counts put back into it:
    every bag's text must still be exactly PyYAML's dump of its own metadata, counts of one digit or twenty."""
    texts = set()
    for k, (count, start) in enumerate([(3, T0), (0, 0), (123_456, 1), (7, 2**63 - 1), (3, T0)]):
        bag = McapBag(tmp_path / str(k) / 'bag')
        bag.add_topic(LEFT, 'geometry_msgs/msg/WrenchStamped', 'msgdef', 'RIHS01_00', [{'depth': 5, 'history': 1}])
        bag.add_topic(ODOM, 'nav_msgs/msg/Odometry', 'msgdef', 'RIHS01_11', [{'depth': 10, 'history': 1}])
        bag._counts, bag._start, bag._end = [count, 2 * count + 1], start, start + count
        info = bag.metadata()
        text = metadata_text(info)
        assert text == yaml.dump(info, Dumper=yaml.SafeDumper, default_flow_style=False, sort_keys=False)
        texts.add(text)
        bag.abort()
    assert len(texts) == 4


@pytest.mark.ros
def test_a_recorder_loads_its_writers_kernels_when_made_not_on_its_first_chunk(tmp_path):
    """Fault: the demo's recorder loaded the mcap chunk packer on its first chunk, 2.5 s into the walk, and
    stalled there 1.7-1.8 s (numba's first load in the process; with an empty cache a compile): every topic's
    receive times in the bag had that hole, the replayed handles went stale for it, and the walk was 0.66 m
    and 0.12 m instead of 8 m. Now ``BagRecorder`` loads them when it is made: writing several chunks
    afterwards, as its callbacks do, loads or compiles no kernel (a fresh process: nothing loaded before)."""
    script = f'''
import sys
sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.qos import qos_profile_sensor_data
from rclpy.serialization import serialize_message
from model_fixtures import compiled_signatures
from walker_dynamics.bags import BagWriter
from walker_dynamics.bags.mcap_writer import CHUNK_SIZE, McapBag, metadata_text
from walker_dynamics.bags.recorder import BagRecorder
rclpy.init()
with BagWriter({str(tmp_path / 'bag')!r}, storage='mcap') as writer:
    recorder = BagRecorder(writer, {{'/w': (WrenchStamped, qos_profile_sensor_data)}})
    loaded = compiled_signatures()
    data = serialize_message(WrenchStamped())
    for k in range(3 * CHUNK_SIZE // len(data)):
        writer.write('/w', data, k)
    print(sum(loaded.values()), sorted(set(compiled_signatures().items()) - set(loaded.items())))
recorder.destroy_node()
rclpy.shutdown()
'''
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    count, new = done.stdout.split(' ', 1)
    assert int(count) > 0 and new.strip() == '[]', done.stdout
    with BagReader(tmp_path / 'bag') as bag:
        assert bag.topics['/w'].count == 3 * CHUNK_SIZE // len(serialize_message(WrenchStamped()))
