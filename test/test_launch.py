"""launch/walker.launch.py: what can be checked without ``launch``/``launch_ros`` (not on PyPI) always;
a real ``ros2 launch`` where ../shared/vendor/ros2-jazzy provides them (CI, the developers' machines)."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from graph_clients import NodeClient
from ros_fixtures import REPO, colcon_install, processes_mentioning, running, spin_until  # noqa: F401 (fixture)
from walker_dynamics import processes
from walker_dynamics.interface.messages import ODOMETRY_TOPIC, WRENCH_TOPICS

pytestmark = pytest.mark.usefixtures('compiled_kernels')

LAUNCH_FILE = REPO / 'launch' / 'walker.launch.py'
VENDOR = REPO.parent / 'shared' / 'vendor' / 'ros2-jazzy'
"""The ros2 CLI and launch from their sources (scripts/venv.sh installs them from here when present)."""
DOCUMENTS = (REPO / 'README.md', REPO / 'docs' / 'model_node.md')


def launch_arguments() -> dict[str, str]:
    """name -> default of every DeclareLaunchArgument in the launch file (read from its AST)."""
    found = {}
    for node in ast.walk(ast.parse(LAUNCH_FILE.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'DeclareLaunchArgument':
            default = next((k.value for k in node.keywords if k.arg == 'default_value'), None)
            found[node.args[0].value] = default.value if isinstance(default, ast.Constant) else '(substitution)'
    return found


def test_the_launch_file_imports_only_launch_and_launch_ros():
    tree = ast.parse(LAUNCH_FILE.read_text(encoding='utf-8'))
    modules = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    modules |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert modules and {m.split('.')[0] for m in modules} <= {'launch', 'launch_ros'}, modules
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'generate_launch_description' for n in tree.body)


def test_every_launch_argument_is_documented():
    arguments = launch_arguments()
    assert {'model_params', 'driver_params', 'interface', 'channel', 'use_emulator', 'use_sim_time'} <= set(arguments)
    text = '\n'.join(path.read_text(encoding='utf-8') for path in DOCUMENTS)
    for name in arguments:
        assert re.search(rf'`{name}(:=[^`]*)?`', text), f'launch argument {name} is not documented'


def test_the_launch_file_runs_executables_that_the_package_installs(colcon_install):  # noqa: F811
    executables = set(re.findall(r"executable='([a-z_]+)'", LAUNCH_FILE.read_text(encoding='utf-8')))
    assert executables == {'can_driver_node', 'can_driver_with_emulator', 'model_node'}
    for name in executables:
        assert colcon_install.executable(name).is_file(), name
    installed = colcon_install.prefix / 'share' / 'walker_dynamics' / 'launch' / 'walker.launch.py'
    assert installed.read_text(encoding='utf-8') == LAUNCH_FILE.read_text(encoding='utf-8')


@pytest.mark.ros
def test_the_emulated_chain_of_use_emulator_publishes_wrenches_and_the_model_moves(
        colcon_install, tmp_path):  # noqa: F811 (fixture)
    """What ``use_emulator:=true`` starts, without launch: can_driver_with_emulator with the shipped
    can_driver.yaml (the emulator plays scenarios/demo.yaml) and model_node."""
    share = colcon_install.prefix / 'share' / 'walker_dynamics' / 'config'
    chain = [str(colcon_install.executable('can_driver_with_emulator')), '--ros-args',
             '--params-file', str(share / 'can_driver.yaml'), '-p', 'channel:=launch_chain']
    model = [str(colcon_install.executable('model_node')), '--ros-args', '--params-file', str(share / 'walker.yaml')]
    rclpy.init()
    try:
        with running(chain, colcon_install.env, tmp_path / 'chain.log'), \
                running(model, colcon_install.env, tmp_path / 'model.log'):
            node = rclpy.create_node('launch_chain_probe')
            wrenches, odometry = [], []
            node.create_subscription(WrenchStamped, WRENCH_TOPICS['left'], wrenches.append, qos_profile_sensor_data)
            node.create_subscription(Odometry, ODOMETRY_TOPIC, odometry.append,
                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            assert spin_until(node, lambda: len(wrenches) > 50 and odometry
                              and odometry[-1].pose.pose.position.x > 0.01, 60.0), \
                (tmp_path / 'chain.log').read_text(encoding='utf-8')
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.ros
@pytest.mark.slow
def test_ros2_launch_with_use_emulator_brings_up_the_chain_and_ctrl_c_ends_every_node(
        colcon_install, tmp_path):  # noqa: F811
    """``ros2 launch walker_dynamics walker.launch.py use_emulator:=true`` from the colcon install: the
    chain starts, the odometry moves, model_node is active; SIGINT (Ctrl-C) ends every node."""
    if not VENDOR.is_dir():
        pytest.skip(f'{VENDOR} is absent (a clone without ../shared): no ros2 CLI or launch to run')
    ros2 = Path(sys.executable).parent / 'ros2'
    assert ros2.is_file(), f'scripts/venv.sh installs the ros2 CLI from {VENDOR}: run it again'
    env = {**colcon_install.env, 'ROS_HOME': str(tmp_path / 'ros_home'), 'PYTHONUNBUFFERED': '1'}
    log_path = tmp_path / 'launch.log'
    with open(log_path, 'w', encoding='utf-8') as log:
        launch = processes.start([str(ros2), 'launch', 'walker_dynamics', 'walker.launch.py', 'use_emulator:=true',
                                  'channel:=launch_test'], env=env, stdout=log, stderr=subprocess.STDOUT)
    rclpy.init()
    try:
        node = rclpy.create_node('ros2_launch_probe')
        odometry = []
        node.create_subscription(Odometry, ODOMETRY_TOPIC, odometry.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        moved = spin_until(node, lambda: launch.poll() is not None or (
            odometry and odometry[-1].pose.pose.position.x > 0.01), 180.0) and launch.poll() is None
        assert moved, log_path.read_text(encoding='utf-8')
        assert NodeClient(node, '/model_node').state() == 'active'
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
        code = processes.stop(launch, 30.0)
    output = log_path.read_text(encoding='utf-8')
    assert code == 0, output
    assert processes_mentioning(str(colcon_install.prefix)) == [], output
    for name in ('model_node', 'can_driver_with_emulator'):
        assert re.search(rf'\[{name}-\d+\]: process has finished cleanly', output), output
