"""launch/walker.launch.py: what can be checked without ``launch``/``launch_ros`` (not on PyPI) always;
a real launch only where launch_ros is importable (a ROS 2 installation)."""
from __future__ import annotations

import ast
import asyncio
import os
import re

import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from ros_fixtures import REPO, colcon_install, running, spin_until  # noqa: F401 (fixture)
from walker_dynamics.nodes.messages import ODOMETRY_TOPIC, WRENCH_TOPICS

LAUNCH_FILE = REPO / 'launch' / 'walker.launch.py'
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
def test_ros2_launch_with_use_emulator_brings_up_the_chain(colcon_install):  # noqa: F811
    pytest.importorskip('launch_ros', reason='launch and launch_ros are not on PyPI: needs a ROS 2 installation')
    from launch import LaunchDescription, LaunchService
    from launch.actions import IncludeLaunchDescription
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    os.environ['AMENT_PREFIX_PATH'] = colcon_install.env['AMENT_PREFIX_PATH']
    service = LaunchService()
    service.include_launch_description(LaunchDescription([IncludeLaunchDescription(
        PythonLaunchDescriptionSource(str(LAUNCH_FILE)), launch_arguments={'use_emulator': 'true'}.items())]))
    loop = asyncio.new_event_loop()
    rclpy.init()
    try:
        node = rclpy.create_node('ros2_launch_probe')
        odometry = []
        node.create_subscription(Odometry, ODOMETRY_TOPIC, odometry.append, 10)
        launched = loop.create_task(service.run_async())
        moved = False
        for _ in range(600):  # up to 60 s
            loop.run_until_complete(asyncio.sleep(0.05))
            rclpy.spin_once(node, timeout_sec=0.05)
            moved = bool(odometry) and odometry[-1].pose.pose.position.x > 0.01
            if moved:
                break
        service.shutdown()
        loop.run_until_complete(launched)
        assert moved, 'no moving odometry from the launched chain'
    finally:
        loop.close()
        rclpy.try_shutdown()
