"""The declared version ranges hold, and what this package takes from the insides of rosbags still holds:

- the ranges: setup.py and requirements.txt declare the same lower ends, constraints/ubuntu-24.04.txt
  pins exactly those ends (CI runs the tests once with it and once with the newest releases), and the
  installed versions lie in the ranges; rosbags keeps a tested minor version;
- the bulk sqlite3 writer: ``BagWriter.write_many`` (which fills rosbags' sqlite3 table and its
  message counts itself) takes its bulk path and writes the very file that rosbags' own writer makes
  message by message. (mcap bags are written through the ``mcap`` library's public writer:
  test_bags.py checks them against rosbags' own writer.)
"""
from __future__ import annotations

import re
from importlib.metadata import version
from pathlib import Path

import pytest
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message

from walker_dynamics.bags import BagWriter
from walker_dynamics.interface.messages import array_to_wrench

REPO = Path(__file__).absolute().parent.parent
LEFT, RIGHT, ODOM = '/walker/left_handle/wrench', '/walker/right_handle/wrench', '/walker/odom'
T0 = 1_700_000_000_000_000_000


def declared(text: str, name: str) -> str:
    """The version specifier that ``text`` (setup.py or requirements.txt) gives ``name``."""
    match = re.search(rf"^\s*'?{re.escape(name)}((?:[<>=!~]=?[0-9.]+,?)+)", text, re.M)
    assert match, f'no version range of {name}'
    return match.group(1)


def as_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r'\d+', text)[:3])


SETUP = (REPO / 'setup.py').read_text(encoding='utf-8')
REQUIREMENTS = (REPO / 'requirements.txt').read_text(encoding='utf-8')
UBUNTU = dict(line.split('==') for line in (REPO / 'constraints' / 'ubuntu-24.04.txt').read_text(
    encoding='utf-8').split() if '==' in line)


@pytest.mark.parametrize('name', ['numpy', 'numba', 'scipy', 'matplotlib', 'rosbags', 'mcap'])
def test_setup_and_requirements_declare_one_range_and_the_installed_version_lies_in_it(name):
    specifier = declared(REQUIREMENTS, name)
    assert declared(SETUP, name) == specifier
    low = re.match(r'>=([0-9.]+)', specifier).group(1)
    assert as_tuple(low) <= as_tuple(version(name))
    high = re.search(r'<([0-9.]+)', specifier)
    assert high is None or as_tuple(version(name)) < as_tuple(high.group(1))


@pytest.mark.parametrize('name', ['numpy', 'numba', 'scipy', 'matplotlib'])
def test_the_ubuntu_constraints_pin_the_low_end_of_each_range(name):
    """The constraints file is the low end CI tests: Ubuntu 24.04's version, the range's lower bound."""
    low = re.match(r'>=([0-9.]+)', declared(REQUIREMENTS, name)).group(1)
    assert as_tuple(low)[:2] == as_tuple(UBUNTU[name])[:2]


def messages(count: int) -> list[tuple[str, int, bytes]]:
    """Wrenches of both handles at 1 kHz and odometry at 200 Hz, in bag-time order (> one mcap chunk)."""
    out = []
    for i in range(count):
        t = T0 + i * 1_000_000
        for topic in (LEFT, RIGHT):
            out.append((topic, t, serialize_message(array_to_wrench([i, 0.0, -20.0, 0.0, 0.0, 0.0], t / 1e9, topic))))
        if i % 5 == 0:
            out.append((ODOM, t, serialize_message(Odometry())))
    return out


def test_the_bulk_sqlite3_writer_writes_the_file_of_rosbags_one_by_one_writer(tmp_path):
    storage = 'sqlite3'
    written = messages(6000)
    files = {}
    for name in ('bulk', 'single'):
        with BagWriter(tmp_path / name / 'bag', storage=storage) as bag:
            for topic, msg_type in ((LEFT, WrenchStamped), (RIGHT, WrenchStamped), (ODOM, Odometry)):
                bag.add_topic(topic, msg_type)
            assert hasattr(bag._writer.storage, 'cursor'), 'rosbags changed: write_many would write one by one'
            if name == 'bulk':
                bag.write_many(*zip(*written))
            else:
                for topic, time_ns, data in written:
                    bag.write(topic, data, time_ns)
        files[name] = {path.name: path.read_bytes() for path in (tmp_path / name / 'bag').iterdir()}
    assert files['bulk'].keys() == files['single'].keys()
    for name, data in files['single'].items():
        assert files['bulk'][name] == data, name
