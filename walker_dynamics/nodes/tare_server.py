"""The CAN driver's tare services: ``~/tare`` (every sensor) and ``~/tare_<handle>`` (std_srvs/Trigger).

A request averages the next ``tare_samples`` samples of its sensors into their bias; it is answered
once they are in, or failed past its deadline, from a timer: a tare never holds up the executor.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Mapping

from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.qos import qos_profile_services_default
from rclpy.service import Service
from rclpy.type_support import check_is_valid_srv_type
from std_srvs.srv import Trigger

from walker_dynamics.can import SensorDecoder

TARE_POLL_PERIOD = 0.05
"""s between two looks of the tare services for requests and for tares that are done."""


class DeferredTrigger:
    """A std_srvs/Trigger service that the node serves from a timer, not from an executor callback:
    ``take`` returns the header of a waiting request (None: none), ``answer`` responds to it at any
    later time. So a request that needs time (a tare) never holds up the executor. It is made as
    ``Node.create_service`` makes one, but not handed to the node, so no executor takes its requests.
    Not a coroutine service callback awaiting the tare: rclpy Jazzy's EventsExecutor (the nodes' default)
    sends the coroutine itself as the response (TypeError in ``send_response``), and SingleThreadedExecutor,
    which awaits it, resumed the pending task at every spin and ran a 20 ms timer once in 5 s meanwhile."""

    def __init__(self, node: Node, name: str):
        check_is_valid_srv_type(Trigger)   # loads the type support
        with node.handle:
            handle = rclpy_implementation.Service(node.handle, Trigger, name,
                                                  qos_profile_services_default.get_c_qos_profile())
        self._service = Service(handle, Trigger, name, None, None, qos_profile_services_default)

    def take(self) -> Any:
        """The header of the next request waiting (None when there is none)."""
        with self._service.handle:
            taken = self._service.handle.service_take_request(Trigger.Request)
        return None if taken is None or taken[0] is None else taken[1]

    def answer(self, header: Any, success: bool, message: str) -> None:
        """Send the response to the request of ``header``."""
        self._service.send_response(Trigger.Response(success=success, message=message), header)

    def destroy(self) -> None:
        """Destroy the service (requests not answered are dropped)."""
        self._service.destroy()


class TareServer:
    """The tare services of the sensors of ``handles``; ``serve`` (called every TARE_POLL_PERIOD s) starts,
    answers and fails the tares, and logs each answer with ``log``."""

    def __init__(self, node: Node, handles: list[str], log: Callable[[str], None]):
        self._services = [(DeferredTrigger(node, f'~/tare_{handle}'), [handle]) for handle in handles]
        self._services.append((DeferredTrigger(node, '~/tare'), list(handles)))
        self._tares: list[tuple[DeferredTrigger, Any, list[str], float]] = []   # (service, header, handles, deadline)
        self._log = log

    def serve(self, sensors: Mapping[str, SensorDecoder], samples: int, timeout: float, rate_hz: float) -> None:
        """Start a tare for each new request (the next ``samples`` samples of its sensors), answer those
        whose samples are in, and fail those past their deadline (2·samples/rate_hz + timeout s)."""
        for service, handles in self._services:
            header = service.take()
            if header is not None:
                for handle in handles:
                    sensors[handle].request_tare(samples)
                deadline = time.monotonic() + samples / rate_hz * 2.0 + timeout
                self._tares.append((service, header, handles, deadline))
        waiting = []
        for service, header, handles, deadline in self._tares:
            chosen = [sensors[h] for h in handles]
            if any(s.tare_pending for s in chosen) and time.monotonic() < deadline:
                waiting.append((service, header, handles, deadline))
                continue
            failed = [s.handle for s in chosen if s.tare_pending]
            for sensor in chosen:
                if sensor.tare_pending:
                    sensor.cancel_tare()
            if failed:
                message = f'tare failed: no {samples} valid samples from {", ".join(failed)}'
            else:
                message = '; '.join(f'{s.handle} bias ' + ' '.join(f'{b:.4g}' for b in s.bias) for s in chosen)
            service.answer(header, not failed, message)
            self._log(message)
        self._tares = waiting

    def destroy(self) -> None:
        """Destroy the services (tares not answered are dropped)."""
        for service, _ in self._services:
            service.destroy()
        self._tares = []
