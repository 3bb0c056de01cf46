"""Shared test helpers: one colcon install of the package per session, launching its executables the
way ``ros2 run`` finds them, and an rclpy probe node that publishes wrenches and records outputs.

Import the fixtures into a test module with ``from ros_fixtures import colcon_install``.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import pytest
import rclpy

from walker_dynamics import processes

REPO = Path(__file__).absolute().parent.parent
PACKAGE = 'walker_dynamics'
_BUILDS: dict[str, 'ColconInstall'] = {}


@dataclass(frozen=True)
class ColconInstall:
    """A colcon install space holding walker_dynamics, and the environment ``setup.bash`` would give."""

    install_base: Path
    env: dict[str, str]
    log: str

    @property
    def prefix(self) -> Path:
        """The package's install prefix (isolated layout)."""
        return self.install_base / PACKAGE

    def executable(self, name: str) -> Path:
        """Where ``ros2 run walker_dynamics <name>`` looks: <prefix>/lib/walker_dynamics/<name>."""
        return self.prefix / 'lib' / PACKAGE / name


def colcon_build(workspace: Path) -> ColconInstall:
    """``colcon build`` of this repository (symlinked as the only source) in ``workspace``."""
    src = workspace / 'src'
    src.mkdir(parents=True)
    (src / PACKAGE).symlink_to(REPO, target_is_directory=True)
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix)
    colcon = Path(sys.executable).parent / 'colcon'
    done = subprocess.run(
        [str(colcon), 'build', '--base-paths', str(src), '--build-base', str(workspace / 'build'),
         '--install-base', str(workspace / 'install'), '--event-handlers', 'console_direct+'],
        cwd=workspace, env=env, capture_output=True, text=True, timeout=240)
    log = done.stdout + done.stderr
    assert done.returncode == 0, f'colcon build failed:\n{log}'
    install_base = workspace / 'install'
    site = Path(sysconfig.get_path('purelib', vars={'base': str(install_base / PACKAGE)}))
    run_env = dict(os.environ)
    run_env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(install_base / PACKAGE), sys.prefix])
    run_env['PYTHONPATH'] = os.pathsep.join(p for p in [str(site), os.environ.get('PYTHONPATH', '')] if p)
    return ColconInstall(install_base, run_env, log)


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> ColconInstall:
    """One colcon build per test session, shared by every module that imports this fixture."""
    if 'install' not in _BUILDS:
        _BUILDS['install'] = colcon_build(tmp_path_factory.mktemp('colcon_ws'))
    return _BUILDS['install']


@pytest.fixture
def ros():
    """rclpy initialised (default context) for one test, shut down after it."""
    rclpy.init()
    try:
        yield
    finally:
        rclpy.try_shutdown()


@contextlib.contextmanager
def running(command: list[str], env: dict[str, str], log_path: Path) -> Iterator[subprocess.Popen]:
    """Run ``command`` (output to ``log_path``) for the block; SIGINT, then kill, on the way out.

    The child also dies with the test process (walker_dynamics.processes.start), so a test run that
    is killed (a ``timeout``, SIGKILL) leaves no node or ``replay --loop`` behind.
    """
    with open(log_path, 'w', encoding='utf-8') as log:
        process = processes.start(command, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            yield process
        finally:
            processes.stop(process)


def spin_until(node, predicate: Callable[[], bool], timeout: float, executor=None) -> bool:
    """Spin ``node`` until ``predicate()`` holds or ``timeout`` s passed; returns predicate()."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        if executor is None:
            rclpy.spin_once(node, timeout_sec=0.01)
        else:
            executor.spin_once(timeout_sec=0.01)
    return True


def processes_mentioning(text: str) -> list[str]:
    """Command lines of the running processes that mention ``text`` (this process excluded)."""
    found = []
    for entry in Path('/proc').iterdir():
        try:
            cmdline = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
        except (OSError, ValueError):
            continue
        if text in cmdline and entry.name != str(os.getpid()):
            found.append(f'{entry.name}: {cmdline}')
    return found


def source_copy(target: Path) -> Path:
    """The repository's files (no venvs, builds, caches or .git) copied to ``target``: what a clone holds."""
    shutil.copytree(REPO, target, symlinks=True, ignore=shutil.ignore_patterns(
        '.git', '.venv*', 'build', 'install', 'log', '*.egg-info', '__pycache__', 'demo_output', '.pytest_cache'))
    return target


def odometry_from(command: list[str], env: dict[str, str], log_path: Path, timeout: float = 180.0):
    """The first nav_msgs/Odometry on /walker/predicted_odom while ``command`` runs (its log in the failure)."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from walker_dynamics.interface.messages import ODOMETRY_TOPIC

    received = []
    rclpy.init()
    try:
        with running(command, env, log_path) as process:
            node = rclpy.create_node('odometry_probe')
            node.create_subscription(Odometry, ODOMETRY_TOPIC, received.append,
                                     QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
            spin_until(node, lambda: received or process.poll() is not None, timeout)
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    assert received, f'no odometry from {command[0]}:\n' + log_path.read_text(encoding='utf-8', errors='replace')
    return received[0]
