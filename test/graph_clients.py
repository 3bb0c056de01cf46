"""Test helpers: a client node that drives a managed node's lifecycle services (~/change_state,
~/get_state) and its parameter services (~/set_parameters), spun on the caller's executor."""
from __future__ import annotations

import time
from typing import Any

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

TRANSITIONS = {'configure': Transition.TRANSITION_CONFIGURE, 'activate': Transition.TRANSITION_ACTIVATE,
               'deactivate': Transition.TRANSITION_DEACTIVATE, 'cleanup': Transition.TRANSITION_CLEANUP,
               'shutdown': Transition.TRANSITION_UNCONFIGURED_SHUTDOWN}
SHUTDOWN_FROM = {'unconfigured': Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
                 'inactive': Transition.TRANSITION_INACTIVE_SHUTDOWN,
                 'active': Transition.TRANSITION_ACTIVE_SHUTDOWN}
TIMEOUT = 20.0
RETRY = 2.0
"""s before an idempotent request is sent again."""


class NodeClient:
    """Lifecycle and parameter client of the node ``target`` (its fully qualified name)."""

    def __init__(self, node, target: str, executor=None):
        self.node = node
        self.executor = executor or SingleThreadedExecutor()
        if executor is None:
            self.executor.add_node(node)
        self._change = node.create_client(ChangeState, f'{target}/change_state')
        self._get = node.create_client(GetState, f'{target}/get_state')
        self._set = node.create_client(SetParameters, f'{target}/set_parameters')
        self._set_atomically = node.create_client(SetParametersAtomically, f'{target}/set_parameters_atomically')

    def spin_until(self, predicate, timeout: float = TIMEOUT) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def _call(self, client, request, idempotent: bool = True) -> Any:
        """The response; an idempotent request is sent again when its answer is lost (a response sent
        before the server has matched this client's reader is dropped by DDS right after discovery)."""
        assert self.spin_until(client.service_is_ready), f'{client.srv_name} not available'
        deadline = time.monotonic() + TIMEOUT
        while True:
            future = client.call_async(request)
            if self.spin_until(future.done, RETRY if idempotent else TIMEOUT):
                return future.result()
            client.remove_pending_request(future)
            assert idempotent and time.monotonic() < deadline, f'{client.srv_name} did not answer'

    def state(self) -> str:
        """The label of the node's current lifecycle state."""
        return self._call(self._get, GetState.Request()).current_state.label

    def transition(self, name: str) -> bool:
        """Trigger ``name`` (configure, activate, deactivate, cleanup, shutdown); whether it succeeded."""
        transition_id = SHUTDOWN_FROM[self.state()] if name == 'shutdown' else TRANSITIONS[name]
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return self._call(self._change, request, idempotent=False).success

    def set(self, name: str, value: Any) -> SetParametersResult:
        """Set one parameter through the node's ~/set_parameters service."""
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self._call(self._set, request).results[0]

    def delete(self, name: str) -> SetParametersResult:
        """What ``ros2 param delete`` sends: the parameter with no value (PARAMETER_NOT_SET)."""
        return self.set_messages([not_set(name)])[0]

    def set_messages(self, parameters: list[ParameterMsg], atomically: bool = False) -> list[SetParametersResult]:
        """Send rcl_interfaces/Parameter messages through ~/set_parameters (one result each) or
        ~/set_parameters_atomically (one result for all)."""
        if atomically:
            return [self._call(self._set_atomically, SetParametersAtomically.Request(parameters=parameters)).result]
        return list(self._call(self._set, SetParameters.Request(parameters=parameters)).results)


def not_set(name: str) -> ParameterMsg:
    """A parameter message without a value (a delete)."""
    return ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_NOT_SET))
