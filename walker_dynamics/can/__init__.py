"""ROS-free CAN layer of walker_dynamics: load-cell protocol profiles, decoding, emulation, receive loop.

Import from here: ``Profile``, ``SensorDecoder``, ``BusDecoder``, ``Sample``, ``mounting_matrix``,
``SensorEncoder``, ``ClockMapper``, ``Receiver``, ``LogReplayBus``, ``SensorCommander``,
``EmulatedDevice``, ``DeviceLoop``, ``CanProfileError``, ``InvalidProfileKeyError``,
``InvalidCanParameterError``, ``resolve_config_path``.
"""
from .clock import ClockMapper
from .commands import SensorCommander, command_message
from .decoder import BusDecoder, Sample, SensorCounters, SensorDecoder, mounting_matrix
from .device import DeviceLoop, EmulatedDevice
from .encoder import SensorEncoder
from .errors import CanProfileError, InvalidCanParameterError, InvalidProfileKeyError
from .paths import resolve_config_path
from .profile import Profile
from .receiver import LogReplayBus, Receiver

__all__ = ['BusDecoder', 'CanProfileError', 'ClockMapper', 'DeviceLoop', 'EmulatedDevice',
           'InvalidCanParameterError', 'InvalidProfileKeyError', 'LogReplayBus', 'Profile', 'Receiver', 'Sample',
           'SensorCommander',
           'SensorCounters', 'SensorDecoder', 'SensorEncoder', 'command_message', 'mounting_matrix',
           'resolve_config_path']
