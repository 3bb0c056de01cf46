"""ament_python build of walker_dynamics (also installable with pip into a venv).

``pip install .`` pulls the pure-Python dependencies; ``pip install .[ros]`` also the ROS 2 Jazzy
wheels of rclpy and the message packages (a colcon/ROS install has its own, so they are an extra).
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'walker_dynamics'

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
    install_requires=['setuptools', 'numpy', 'pyyaml', 'python-can', 'cantools', 'rosbags', 'matplotlib',
                      'scipy', 'numba'],
    extras_require={'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces'],
                    'test': ['pytest', 'pytest-timeout', 'sympy', 'colcon-common-extensions', 'flake8']},
    zip_safe=True,
    maintainer='walker_dynamics developers',
    maintainer_email='walker-dynamics@example.com',
    description='Constrained planar walker dynamics from handle load cells on CAN.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulate = walker_dynamics.tools.simulate:main',
            'model_node = walker_dynamics.nodes.model_node:main',
            'can_driver_node = walker_dynamics.nodes.can_driver_node:main',
            'can_driver_with_emulator = walker_dynamics.nodes.emulated_driver:main',
            'loadcell_emulator = walker_dynamics.nodes.loadcell_emulator:main',
            'replay = walker_dynamics.tools.replay:main',
            'offline = walker_dynamics.tools.offline:main',
            'compare = walker_dynamics.tools.compare:main',
            'demo = walker_dynamics.tools.demo:main',
            'identify = walker_dynamics.tools.identify_cli:main',
        ],
    },
)
