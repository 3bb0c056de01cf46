"""The README's "With a ROS 2 installation" on Ubuntu 24.04, run as far as this machine allows.

A Python of its own stands in for the robot's system Python: this interpreter with a site-packages of
its own, marked externally managed (PEP 668) as Ubuntu's is, holding what the apt keys of package.xml
give there (Ubuntu 24.04's numpy 1.26.4, numba 0.58.1, scipy 1.11.4, matplotlib 3.6.3, python3-can,
pyyaml, rclpy and the messages, colcon, rosdep). Then the recipe's own steps: a venv over it with
``--system-site-packages`` (COLCON_IGNORE in it), rosdep with the package's yaml (its apt commands are
printed, not run, as apt is not this machine's; its pip commands run, into the venv), ``python -m colcon
build``, and the installed model_node publishes /walker/predicted_odom."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ros_fixtures import REPO, odometry_from, source_copy
from test_rosdep import ROSDISTRO, rosdep_sources

pytestmark = [pytest.mark.slow, pytest.mark.ros]
CONSTRAINTS = REPO / 'constraints' / 'ubuntu-24.04.txt'
SYSTEM = ['numpy', 'numba', 'scipy', 'matplotlib', 'pyyaml', 'python-can', 'ros-jazzy-rclpy[fastrtps]',
          'ros-jazzy-common-interfaces', 'colcon-common-extensions', 'rosdep']
"""What the system site holds before the recipe (apt on the robot: the apt keys, ros-dev-tools)."""


def system_python(prefix: Path) -> Path:
    """A Python at ``prefix``: this interpreter's binary and standard library (linked) with a site-packages
    of its own holding only pip, then marked EXTERNALLY-MANAGED; returns its executable."""
    base = Path(sys.base_prefix)
    version = f'python{sys.version_info.major}.{sys.version_info.minor}'
    stdlib = prefix / 'lib' / version
    (stdlib / 'site-packages').mkdir(parents=True)
    for entry in (base / 'lib' / version).iterdir():
        if entry.name != 'site-packages':
            (stdlib / entry.name).symlink_to(entry)
    (prefix / 'bin').mkdir()
    shutil.copy2(Path(sys.base_prefix) / 'bin' / version, prefix / 'bin' / version)
    (prefix / 'bin' / 'python3').symlink_to(version)
    subprocess.run([prefix / 'bin' / 'python3', '-m', 'ensurepip'], check=True, capture_output=True, timeout=300)
    marker = '[externally-managed]\nError=apt manages this Python\n'
    (stdlib / 'EXTERNALLY-MANAGED').write_text(marker, encoding='utf-8')
    return prefix / 'bin' / 'python3'


def run(command: list[str], env: dict[str, str], cwd: Path, timeout: float = 1200) -> str:
    done = subprocess.run(command, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f'{" ".join(command)}:\n{done.stdout}{done.stderr}'
    return done.stdout


@pytest.mark.timeout(2400)
def test_the_ubuntu_recipe_builds_a_model_node_that_publishes_odometry(tmp_path):
    if not ROSDISTRO.is_dir():
        pytest.skip(f'no copy of the rosdistro database at {ROSDISTRO} (../shared is absent)')
    system = tmp_path / 'system'
    python3 = str(system_python(system))
    base = {name: value for name, value in os.environ.items()
            if name not in ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'VIRTUAL_ENV', 'COLCON_PREFIX_PATH')}
    refused = subprocess.run([python3, '-m', 'pip', 'install', 'mcap'], env=base, capture_output=True, text=True,
                             timeout=300)
    assert refused.returncode != 0 and 'externally-managed-environment' in refused.stderr   # PEP 668
    run([python3, '-m', 'pip', 'install', '--quiet', '--break-system-packages', '-c', str(CONSTRAINTS), *SYSTEM],
        base, tmp_path)                                  # what apt installs on the robot
    workspace = tmp_path / 'walker_ws'
    source_copy(workspace / 'src' / 'walker_dynamics')
    env = {**base, **rosdep_sources(tmp_path / 'rosdep', workspace / 'src' / 'walker_dynamics' / 'rosdep'),
           'AMENT_PREFIX_PATH': str(system)}            # what /opt/ros/jazzy/setup.bash sets on the robot
    # The recipe.
    venv = workspace / 'venv'
    run([python3, '-m', 'venv', '--system-site-packages', str(venv)], env, workspace)
    (venv / 'COLCON_IGNORE').touch()
    path = [str(venv / 'bin'), str(system / 'bin'), '/usr/bin', '/bin']
    env = {**env, 'VIRTUAL_ENV': str(venv), 'PATH': os.pathsep.join(path)}
    python = str(venv / 'bin' / 'python')
    run([python, '-m', 'rosdep2', 'update', '--rosdistro', 'jazzy'], env, workspace)
    plan = run([python, '-m', 'rosdep2', 'install', '--from-paths', 'src', '--ignore-src', '-y', '--simulate',
                '--as-root', 'pip:false', '--os=ubuntu:noble', '--rosdistro=jazzy'], env, workspace)
    apt = set(re.findall(r'apt-get install(?: -y)? (\S+)', plan))
    pip = re.findall(r'^\s*(.*pip3? install.*)$', plan, re.M)
    assert {'python3-numba', 'python3-numpy', 'python3-scipy'} <= apt, plan     # the distribution's
    assert pip and not any('sudo' in line for line in pip), plan
    assert {'mcap', 'cantools', 'rosbags'} <= {line.split()[-1] for line in pip}, plan
    for line in pip:
        run(line.split(), env, workspace)
    installed = run([python, '-c', 'import mcap, numba; print(mcap.__file__, numba.__version__)'], env, workspace)
    assert installed.split()[0].startswith(str(venv)) and installed.split()[1] == '0.58.1', installed
    run([python, '-m', 'colcon', 'build'], env, workspace)
    node = workspace / 'install' / 'walker_dynamics' / 'lib' / 'walker_dynamics' / 'model_node'
    command = ['bash', '-c', f'source {venv}/bin/activate && source {workspace}/install/setup.bash && exec {node}']
    odometry = odometry_from(command, env, tmp_path / 'model_node.log')
    assert odometry.header.frame_id == 'odom'
