"""rosdep installs everything the package imports at run time: package.xml names a key for each
third-party import of the code and the launch files, and each key resolves for Ubuntu 24.04 (noble),
upstream's keys from the rosdistro database and the rest from the package's own rosdep/walker_dynamics.yaml.
The resolution runs rosdep itself against the copy of the database in ../shared/vendor/rosdistro."""
from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ros_fixtures import PACKAGE, REPO

ROSDISTRO = REPO.parent / 'shared' / 'vendor' / 'rosdistro'
KEYS = {
    'numpy': 'python3-numpy', 'numba': 'python3-numba', 'scipy': 'python3-scipy', 'matplotlib': 'python3-matplotlib',
    'yaml': 'python3-yaml', 'can': 'python3-can', 'cantools': 'python3-cantools-pip', 'rosbags': 'python3-rosbags-pip',
    'mcap': 'python3-mcap-pip', 'zstandard': 'python3-zstandard-pip', 'distributed': 'python3-dask-distributed-pip',
}
"""The rosdep key of each third-party Python module the package imports; ROS packages are their own keys."""
OWN = REPO / 'rosdep' / 'walker_dynamics.yaml'


def imported_modules() -> set[str]:
    """Top-level modules imported by the package and its launch files, less the standard library and itself."""
    imported = set()
    for path in [*(REPO / PACKAGE).rglob('*.py'), *(REPO / 'launch').glob('*.py')]:
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            imported |= {name.split('.')[0] for name in names}
    return {name for name in imported if name not in sys.stdlib_module_names and name != PACKAGE}


def declared_keys(kind: str = 'exec') -> set[str]:
    """The keys of package.xml's ``<{kind}_depend>`` tags (``kind`` a regular expression)."""
    text = (REPO / 'package.xml').read_text(encoding='utf-8')
    return set(re.findall(rf'<(?:{kind})_depend>([^<]+)</(?:{kind})_depend>', text))


def test_package_xml_names_a_key_for_every_run_time_import():
    imported = imported_modules()
    assert {'visualization_msgs', 'mcap', 'numba', 'launch_ros'} <= imported
    needed = {KEYS.get(name, name) for name in imported}
    assert needed <= declared_keys(), sorted(needed - declared_keys())
    assert 'llvmlite' not in imported                   # numba's own dependency, through numba only


def rosdep(env: dict[str, str], *arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run([shutil.which('rosdep'), *arguments], env=env, capture_output=True, text=True,
                          timeout=300, cwd=REPO)


def rosdep_sources(folder: Path, own: Path = OWN.parent) -> dict[str, str]:
    """The environment of a rosdep that reads the database copy and the yaml files in ``own`` (the
    README's recipe, with its files in ``folder`` instead of /etc/ros and ~/.ros)."""
    folder.mkdir(parents=True)
    index = (ROSDISTRO / 'index.yaml').read_text(encoding='utf-8')
    (folder / 'index.yaml').write_text(index.replace('jazzy/distribution.yaml',
                                                     f'file://{ROSDISTRO}/jazzy/distribution.yaml'), encoding='utf-8')
    (folder / 'sources').mkdir()
    (folder / 'sources' / '20-default.list').write_text(
        f'yaml file://{ROSDISTRO}/rosdep/base.yaml\nyaml file://{ROSDISTRO}/rosdep/python.yaml\n', encoding='utf-8')
    (folder / 'sources' / '50-walker-dynamics.list').write_text(
        ''.join(f'yaml file://{path}\n' for path in sorted(own.glob('*.yaml'))), encoding='utf-8')
    return {'ROSDISTRO_INDEX_URL': f'file://{folder}/index.yaml', 'ROSDEP_SOURCE_PATH': str(folder / 'sources'),
            'ROS_HOME': str(folder / 'ros'), 'ROS_DISTRO': 'jazzy', 'ROS_PYTHON_VERSION': '3'}


@pytest.fixture(scope='module')
def rosdep_env(tmp_path_factory) -> dict[str, str]:
    """The environment of rosdep on the database copy and the package's yaml, updated."""
    if not ROSDISTRO.is_dir():
        pytest.skip(f'no copy of the rosdistro database at {ROSDISTRO} (../shared is absent)')
    if shutil.which('rosdep') is None:
        pytest.skip('rosdep is not installed (pip install rosdep)')
    tmp = tmp_path_factory.mktemp('rosdep')
    env = {name: value for name, value in os.environ.items() if name not in ('AMENT_PREFIX_PATH', 'ROS_PACKAGE_PATH')}
    env = {**env, **rosdep_sources(tmp / 'db'), 'HOME': str(tmp)}
    done = rosdep(env, 'update', '--rosdistro', 'jazzy')
    assert done.returncode == 0, done.stdout + done.stderr
    return env


def resolved(env: dict[str, str], keys: list[str]) -> dict[str, tuple[str, list[str]]]:
    """{key: (installer, packages)} that rosdep resolves ``keys`` to on ubuntu:noble (one call)."""
    done = rosdep(env, 'resolve', *keys, '--os=ubuntu:noble', '--rosdistro=jazzy')
    assert done.returncode == 0, done.stdout + done.stderr
    results = {}
    for block in done.stdout.split('#ROSDEP[')[1:]:
        key, installer, *packages = block.replace(']', '\n', 1).split()
        results[key] = installer, packages
    return results


def test_every_key_of_package_xml_resolves_for_ubuntu_noble(rosdep_env):
    keys = rosdep(rosdep_env, 'keys', '--from-paths', '.', '--ignore-src')
    assert keys.returncode == 0, keys.stderr
    assert set(keys.stdout.split()) == declared_keys(r'\w+')
    results = resolved(rosdep_env, sorted(declared_keys(r'\w+')))
    assert set(results) == declared_keys(r'\w+')
    assert results['python3-numba'] == ('#apt', ['python3-numba'])           # the distribution's numba
    assert results['python3-mcap-pip'] == ('#pip', ['mcap'])                 # the package's own yaml
    assert results['rclpy'] == ('#apt', ['ros-jazzy-rclpy'])


def test_without_the_packages_yaml_the_pip_only_keys_do_not_resolve(rosdep_env, tmp_path):
    """The check can fail: the keys of rosdep/walker_dynamics.yaml are not upstream's."""
    own = {key for key in re.findall(r'^([\w-]+):', OWN.read_text(encoding='utf-8'), re.M)}
    assert own and own <= declared_keys()
    sources = Path(rosdep_env['ROSDEP_SOURCE_PATH'])
    env = {**rosdep_env, 'ROSDEP_SOURCE_PATH': str(tmp_path / 'sources'), 'ROS_HOME': str(tmp_path / 'ros')}
    (tmp_path / 'sources').mkdir()
    shutil.copy(sources / '20-default.list', tmp_path / 'sources')
    assert rosdep(env, 'update', '--rosdistro', 'jazzy').returncode == 0
    for key in sorted(own):
        assert rosdep(env, 'resolve', key, '--os=ubuntu:noble', '--rosdistro=jazzy').returncode != 0, key
