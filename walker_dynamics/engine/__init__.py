"""The runner of the walker model (ROS-free): input rules, fixed tick grid, whole-bag loop.

- ``rules``: the compiled kernels of the sample and timing rules (one source for both paths);
- ``runner.ModelRunner``: one sample or one tick per call, for model_node;
- ``loop.run_loop``: a whole bag's samples in one compiled call, for offline runs;
- ``lookahead``: the hold and release predictions from a state (model_node's and offline's look-ahead);
- ``layout``: the named offsets of their arrays (settings, memory, counts, wrenches, the loop's rows, the
  look-ahead's summary and poses).
"""
from .runner import (
    HANDLES, IDENTITY_ROTATION, ROTATION_TOLERANCE, DropReason, HandleCounters, InvalidRunnerParameterError,
    ModelRunner, RunnerConfig, RunnerCounters, TickResult, UnknownHandleError)

__all__ = ['DropReason', 'HANDLES', 'HandleCounters', 'IDENTITY_ROTATION', 'InvalidRunnerParameterError',
           'ModelRunner', 'ROTATION_TOLERANCE', 'RunnerConfig', 'RunnerCounters', 'TickResult',
           'UnknownHandleError']
