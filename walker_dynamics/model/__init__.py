"""The ROS-free dynamics core: plain numpy/float code, deterministic, no ROS and no CAN imports.

>>> from walker_dynamics.model import WalkerParams, WalkerModel
>>> model = WalkerModel(WalkerParams.from_yaml('config/walker.yaml'))
>>> state = model.initial_state()
>>> push = [0.0, 15.0, -20.0, 0.0, 0.0, 0.0]        # N forward on each handle, hands pressing down
>>> for _ in range(200):
...     state = model.step(state, push, push, 0.005)
>>> round(float(state.qd[1]), 2) > 0                  # moving forward (frame-1 +y)
True
"""
from .contacts import LIFTED_BIT, Contact, Mode
from .linalg import SingularSystemError
from .params import InvalidParameterError, WalkerParams
from .walker import NonFiniteInputError, NonFiniteStateError, WalkerModel, WalkerState, slip_mode_byte

__all__ = ['Contact', 'InvalidParameterError', 'LIFTED_BIT', 'Mode', 'NonFiniteInputError', 'NonFiniteStateError',
           'SingularSystemError', 'WalkerModel', 'WalkerParams', 'WalkerState', 'slip_mode_byte']
