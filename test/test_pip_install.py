"""``pip install "<clone>[ros]"`` (not editable) into a fresh venv, with no ROS environment set: the
installed tools and nodes find the parameter files the package ships under <venv>/share/walker_dynamics."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ros_fixtures import REPO, odometry_from, source_copy

pytestmark = pytest.mark.slow
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'


@pytest.fixture(scope='module')
def installed(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """(the venv's bin folder, an environment without AMENT_PREFIX_PATH or this checkout on the path)."""
    tmp = tmp_path_factory.mktemp('pip_install')
    clone = source_copy(tmp / 'clone')
    venv = tmp / 'venv'
    subprocess.run([sys.executable, '-m', 'venv', str(venv)], check=True, timeout=120)
    done = subprocess.run([str(venv / 'bin' / 'python'), '-m', 'pip', 'install', '--quiet', f'{clone}[ros]'],
                          capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stdout + done.stderr
    env = {name: value for name, value in os.environ.items()
           if name not in ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'VIRTUAL_ENV', 'COLCON_PREFIX_PATH')}
    env['PATH'] = os.pathsep.join([str(venv / 'bin'), '/usr/bin', '/bin'])
    return venv / 'bin', env


def test_offline_finds_the_shipped_parameters(installed, tmp_path):
    bin_dir, env = installed
    done = subprocess.run([str(bin_dir / 'offline'), str(SAMPLE), '--out', str(tmp_path / 'out'), '--no-plots',
                           '--quiet'], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / 'out' / 'summary.txt').is_file()
    where = subprocess.run([str(bin_dir / 'python'), '-c', 'from walker_dynamics.can import paths; '
                            'print(paths.resolve_config_path("walker.yaml"))'], env=env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
    assert where.stdout.strip() == str(bin_dir.parent / 'share' / 'walker_dynamics' / 'config' / 'walker.yaml')


def test_a_missing_file_names_each_place_looked_in(installed, tmp_path):
    bin_dir, env = installed
    done = subprocess.run([str(bin_dir / 'offline'), str(SAMPLE), '--out', str(tmp_path / 'out'),
                           '--params', 'no_such.yaml'], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2 and not (tmp_path / 'out').exists()
    [line] = done.stderr.strip().splitlines()
    assert 'no_such.yaml' in line and str(bin_dir.parent / 'share' / 'walker_dynamics' / 'config') in line, line


@pytest.mark.ros
def test_model_node_without_arguments_publishes_odometry(installed, tmp_path):
    bin_dir, env = installed
    odometry = odometry_from([str(bin_dir / 'model_node')], env, tmp_path / 'model_node.log')
    assert odometry.header.frame_id == 'odom' and odometry.child_frame_id == 'base_link'
