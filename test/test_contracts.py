"""What this package takes from the insides of numba and rosbags still holds (setup.py pins the
tested ranges; these fail loudly when an upgrade changes the insides):

- the kernel cache: jit's locator (a subclass of numba's private ``_CacheLocator``) is the one the
  kernels' caches use, so they are cached under ``jit.CACHE_DIR`` stamped by the sources' hash;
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
from walker_dynamics.engine import rules
from walker_dynamics.model import jit
from walker_dynamics.nodes.messages import array_to_wrench

REPO = Path(__file__).absolute().parent.parent
LEFT, RIGHT, ODOM = '/walker/left_handle/wrench', '/walker/right_handle/wrench', '/walker/odom'
T0 = 1_700_000_000_000_000_000


def pinned(name: str) -> tuple[str, str]:
    """(lowest, excluded upper) version of ``name`` in setup.py's TESTED."""
    text = (REPO / 'setup.py').read_text(encoding='utf-8')
    match = re.search(rf"'{name}>=([0-9.]+),<([0-9.]+)'", text)
    assert match, f'setup.py pins no tested range of {name}'
    return match.group(1), match.group(2)


def as_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r'\d+', text)[:3])


@pytest.mark.parametrize('name', ['numba', 'rosbags'])
def test_the_installed_version_lies_in_the_tested_range_and_requirements_say_the_same(name):
    low, high = pinned(name)
    assert as_tuple(low) <= as_tuple(version(name)) < as_tuple(high)
    requirements = (REPO / 'requirements.txt').read_text(encoding='utf-8')
    assert re.search(rf'^{name}>={re.escape(low)},<{re.escape(high)}\b', requirements, re.M), requirements


@pytest.mark.skipif(not jit.COMPILED, reason='the kernels run interpreted (NUMBA_DISABLE_JIT=1)')
def test_the_kernel_cache_locator_in_use_is_jits_under_its_cache_dir():
    from numba.core import caching
    assert caching.CacheImpl._locator_classes[0] is jit._KernelLocator
    locator = rules.period._cache._impl.locator
    assert type(locator) is jit._KernelLocator
    assert Path(locator.get_cache_path()).is_relative_to(jit.CACHE_DIR)
    assert locator.get_source_stamp() == jit.SOURCES_DIGEST
    assert isinstance(rules.period, jit._Kernel)   # numba's own dispatcher, subclassed (jit.kernel)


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
