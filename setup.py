"""ament_python build of walker_dynamics (also installable with pip into a venv).

``pip install .`` pulls the pure-Python dependencies; ``pip install .[ros]`` also the ROS 2 Jazzy
wheels of rclpy and the message packages (a colcon/ROS install has its own, so they are an extra).

The install step (``colcon build``, ``setup.py install``) ends by compiling the kernels into the
user's kernel cache (``compile_kernels``) where numba and rclpy are importable, so that the installed
nodes start without compiling; pip's isolated wheel build has neither and only says so.
The ranges are those tested: each lower end is Ubuntu 24.04's version (CI runs the tests with
constraints/ubuntu-24.04.txt and with the newest releases); rosbags keeps a tested minor version, as the
bulk bag reader and sqlite3 writer reach into it (test_contracts.py).
"""
import os
import subprocess
import sys
from glob import glob
from importlib.util import find_spec
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.install import install

PACKAGE = 'walker_dynamics'
HERE = Path(__file__).resolve().parent
REQUIRES = [
    'setuptools',
    'numpy>=1.26',
    'numba>=0.58',
    'scipy>=1.11',
    'matplotlib>=3.6',
    'pyyaml',
    'python-can',
    'cantools',
    'rosbags>=0.11.9,<0.12',
    'mcap>=1.2,<2',
]
"""What ``pip install`` pulls, with the ranges requirements.txt declares (test_contracts.py checks both)."""


class InstallAndCompile(install):
    """``install``, then ``compile_kernels`` (from these sources: every copy shares one cache)."""

    def run(self):
        install.run(self)
        if not all(find_spec(name) for name in ('numba', 'rclpy')):
            print(f'{PACKAGE}: numba or rclpy not importable here: kernels not compiled; '
                  'run compile_kernels once after installing', file=sys.stderr)
            return
        done = subprocess.run([sys.executable, '-m', f'{PACKAGE}.tools.compile_kernels'], cwd=HERE,
                              env={**os.environ, 'PYTHONPATH': os.pathsep.join(filter(None, [
                                  str(HERE), os.environ.get('PYTHONPATH')]))})
        if done.returncode != 0:
            print(f'{PACKAGE}: compile_kernels failed (exit {done.returncode}); the nodes compile at their '
                  'first start instead', file=sys.stderr)


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.dbc') + glob('config/*.rviz')
         + glob('config/*.json')),
        ('share/' + PACKAGE + '/config/scenarios', glob('config/scenarios/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=REQUIRES,
    extras_require={'fleet': ['dask[distributed]>=2024.8,<2027'],
                    'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces'],
                    'test': ['pytest', 'pytest-timeout', 'sympy', 'colcon-common-extensions', 'flake8']},
    cmdclass={'install': InstallAndCompile},
    zip_safe=True,
    maintainer='walker_dynamics developers',
    maintainer_email='walker-dynamics@example.com',
    description='Constrained planar walker dynamics from handle load cells on CAN.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulate = walker_dynamics.tools.demo.simulate:main',
            'model_node = walker_dynamics.nodes.model_node:main',
            'can_driver_node = walker_dynamics.nodes.can_driver_node:main',
            'can_driver_with_emulator = walker_dynamics.nodes.emulated_driver:main',
            'loadcell_emulator = walker_dynamics.nodes.loadcell_emulator:main',
            'replay = walker_dynamics.tools.live.replay:main',
            'offline = walker_dynamics.tools.offline.offline:main',
            'compare = walker_dynamics.tools.live.compare:main',
            'demo = walker_dynamics.tools.demo.demo:main',
            'compile_kernels = walker_dynamics.tools.offline.compile_kernels:main',
            'identify = walker_dynamics.tools.identify.identify_cli:main',
        ],
    },
)
