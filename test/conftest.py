"""Test-wide set-up: ROS 2 discovery stays on this machine, in a domain of this run's own.

This module is imported by pytest before any test module, so before rclpy is imported; every
subprocess a test starts inherits the two variables.
"""
import os
import random

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))
