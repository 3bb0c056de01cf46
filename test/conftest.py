"""Test-wide set-up: ROS 2 discovery stays on this machine, in a domain of this run's own.

This module is imported by pytest before any test module, so before rclpy is imported; every
subprocess a test starts inherits the two variables.
"""
import os
import random

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))

import pytest  # noqa: E402


@pytest.fixture(scope='session')
def compiled_kernels():
    """Compile every kernel once, in this process, before the first test that uses it: the nodes and tools
    that tests start as subprocesses then load them from the cache instead of compiling under a timeout.
    The modules of such tests say ``pytestmark = pytest.mark.usefixtures('compiled_kernels')``."""
    from pathlib import Path

    from walker_dynamics.tools.offline import offline_run

    repo = Path(__file__).resolve().parents[1]
    offline_run.run(repo / 'test' / 'data' / 'sample_bag', offline_run.load_settings([repo / 'config' / 'walker.yaml']))
