"""walker_dynamics: can_driver_node and model_node with the shipped parameter files.

    ros2 launch walker_dynamics walker.launch.py                       # real load cells (virtual bus by default)
    ros2 launch walker_dynamics walker.launch.py interface:=socketcan channel:=can0
    ros2 launch walker_dynamics walker.launch.py use_emulator:=true    # hardware-free: emulated load cells

Arguments (documented in docs/model_node.md, "Launch"): model_params, driver_params, interface,
channel, use_emulator, use_sim_time. With use_emulator:=true the driver and the load-cell emulator
run in one process (can_driver_with_emulator): python-can's virtual bus links buses only within one.
Both nodes are managed (lifecycle) nodes that configure and activate themselves (autostart).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'walker_dynamics'


def generate_launch_description() -> LaunchDescription:
    """The two nodes (or the emulated driver chain and model_node) and their launch arguments."""
    config = PathJoinSubstitution([FindPackageShare(PACKAGE), 'config'])
    arguments = [
        DeclareLaunchArgument('model_params', default_value=PathJoinSubstitution([config, 'walker.yaml']),
                              description='parameters file of model_node'),
        DeclareLaunchArgument('driver_params', default_value=PathJoinSubstitution([config, 'can_driver.yaml']),
                              description='parameters file of can_driver_node (and of the emulator)'),
        DeclareLaunchArgument('interface', default_value='virtual',
                              description="python-can interface ('virtual', 'socketcan', 'pcan', ...)"),
        DeclareLaunchArgument('channel', default_value='walker_can', description="CAN channel ('can0', ...)"),
        DeclareLaunchArgument('use_emulator', default_value='false',
                              description='emulated load cells on the virtual bus, in the driver process'),
        DeclareLaunchArgument('use_sim_time', default_value='false', description='follow /clock'),
    ]
    use_emulator = LaunchConfiguration('use_emulator')
    sim_time = {'use_sim_time': LaunchConfiguration('use_sim_time')}
    bus = {name: ParameterValue(LaunchConfiguration(name), value_type=str)  # channel:=0 stays a string
           for name in ('interface', 'channel')}
    driver_params = [LaunchConfiguration('driver_params'), bus, sim_time]
    return LaunchDescription([
        *arguments,
        Node(package=PACKAGE, executable='can_driver_node', name='can_driver_node', output='screen',
             parameters=driver_params, condition=UnlessCondition(use_emulator)),
        Node(package=PACKAGE, executable='can_driver_with_emulator', output='screen',
             parameters=driver_params, condition=IfCondition(use_emulator)),
        Node(package=PACKAGE, executable='model_node', name='model_node', output='screen',
             parameters=[LaunchConfiguration('model_params'), sim_time]),
    ])
