"""ament_python build of walker_dynamics (also installable with pip into a venv)."""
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
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.dbc')),
        ('share/' + PACKAGE + '/config/scenarios', glob('config/scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    extras_require={'test': ['pytest']},
    zip_safe=True,
    maintainer='walker_dynamics developers',
    maintainer_email='walker-dynamics@example.com',
    description='Constrained planar walker dynamics from handle load cells on CAN.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulate = walker_dynamics.simulate:main',
            'model_node = walker_dynamics.model_node:main',
            'can_driver_node = walker_dynamics.can_driver_node:main',
            'loadcell_emulator = walker_dynamics.loadcell_emulator:main',
            'replay = walker_dynamics.replay:main',
            'offline = walker_dynamics.offline:main',
            'demo = walker_dynamics.demo:main',
            'identify = walker_dynamics.identify_cli:main',
        ],
    },
)
