"""``colcon build`` of the package in a temporary workspace gives what ``ros2 run`` and ament need;
``pip install .`` installs the same files and declares the Python dependencies (the ROS wheels as the
``ros`` extra)."""
from __future__ import annotations

import configparser
import email
import re
import subprocess
import sys
import zipfile

from ament_index_python.packages import (
    get_package_prefix, get_package_share_directory, get_packages_with_prefixes)

from ros_fixtures import PACKAGE, REPO, colcon_install  # noqa: F401 (fixture)
from walker_dynamics.model import WalkerParams


def declared_console_scripts(colcon_install) -> set[str]:  # noqa: F811
    """Names of the console scripts that setup.py declares, as recorded in the installed egg-info."""
    entry_points = next(colcon_install.prefix.glob('lib/python*/site-packages/*.egg-info/entry_points.txt'))
    parser = configparser.ConfigParser()
    parser.read(entry_points, encoding='utf-8')
    return set(parser['console_scripts'])


def test_colcon_build_installs_every_executable_where_ros2_run_looks(colcon_install):  # noqa: F811
    scripts = declared_console_scripts(colcon_install)
    assert {'model_node', 'can_driver_node', 'offline', 'replay', 'demo'} <= scripts
    installed = {path.name for path in (colcon_install.prefix / 'lib' / PACKAGE).iterdir()}
    assert installed == scripts
    for name in scripts:
        assert colcon_install.executable(name).stat().st_mode & 0o111, f'{name} is not executable'


def test_ament_index_finds_the_installed_package(colcon_install, monkeypatch):  # noqa: F811
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(colcon_install.prefix))
    assert get_packages_with_prefixes() == {PACKAGE: str(colcon_install.prefix)}
    assert get_package_prefix(PACKAGE) == str(colcon_install.prefix)
    share = get_package_share_directory(PACKAGE)
    assert share == str(colcon_install.prefix / 'share' / PACKAGE)
    assert (colcon_install.prefix / 'share' / PACKAGE / 'package.xml').is_file()
    params = WalkerParams.from_yaml(colcon_install.prefix / 'share' / PACKAGE / 'config' / 'walker.yaml')
    assert params.m1 > 0.0


def test_the_installed_model_node_runs_the_installed_code(colcon_install):  # noqa: F811
    done = subprocess.run([str(colcon_install.executable('model_node')), '--help'],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith('usage: model_node') and '--params-file' in done.stdout
    where = subprocess.run([sys.executable, '-c', 'import walker_dynamics.nodes.model_node as m; print(m.__file__)'],
                           env=colcon_install.env, capture_output=True, text=True, timeout=60, cwd='/')
    assert where.stdout.strip().startswith(str(colcon_install.prefix)), where.stdout + where.stderr


def test_colcon_build_installs_the_launch_file(colcon_install):  # noqa: F811
    assert (colcon_install.prefix / 'share' / PACKAGE / 'launch' / 'walker.launch.py').is_file()


def test_the_wheel_declares_the_dependencies_and_installs_the_shared_files(tmp_path):
    """What ``pip install .`` installs: the wheel pip builds (built apart: this venv is not touched)."""
    done = subprocess.run([sys.executable, '-m', 'pip', 'wheel', '--no-deps', '-w', str(tmp_path), str(REPO)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    with zipfile.ZipFile(next(tmp_path.glob('walker_dynamics-*.whl'))) as wheel:
        names = set(wheel.namelist())
        metadata = wheel.read(next(n for n in names if n.endswith('.dist-info/METADATA'))).decode()
    share = 'walker_dynamics-0.1.0.data/data/share/walker_dynamics/'
    assert {share + 'launch/walker.launch.py', share + 'config/walker.yaml', share + 'package.xml'} <= names
    requires = email.message_from_string(metadata).get_all('Requires-Dist')
    plain = {re.split(r'[<>=;\s]', r)[0] for r in requires if 'extra ==' not in r}
    assert {'numpy', 'pyyaml', 'python-can', 'cantools', 'rosbags', 'matplotlib', 'scipy', 'numba'} <= plain
    assert not any(r.startswith('ros-jazzy') for r in plain), 'the ROS wheels must stay an extra'
    ros = {r.split(';')[0].strip() for r in requires if 'extra == "ros"' in r}
    assert ros == {'ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces'}
