"""Translation between ROS 2 messages and the model runner; shared by model_node and offline tools.

Output conventions (REP 103/105): odometry pose in ``odom`` (x forward at the initial heading, y
left), twist in ``base_link`` (origin at the rear-axle midpoint); every message of one tick carries
the tick's model-time stamp. Nothing non-finite is ever built: NonFiniteOutputError instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Header, UInt8

from walker_dynamics.engine import HANDLES, TickResult
from walker_dynamics.model import WalkerState
from walker_dynamics.model.frames import odometry_from_state

WRENCH_TOPICS = {handle: f'/walker/{handle}_handle/wrench' for handle in HANDLES}
ODOMETRY_TOPIC = '/walker/predicted_odom'
CASTER_JOINT_TOPIC = '/walker/caster_joint'
NORMAL_FORCES_TOPIC = '/walker/normal_forces'
CONSTRAINT_FORCES_TOPIC = '/walker/constraint_forces'
SLIP_MODE_TOPIC = '/walker/slip_mode'
DIAGNOSTICS_TOPIC = '/diagnostics'
CASTER_JOINT_NAME = 'caster_swivel'
LIFTED_BIT = 4


class NonFiniteOutputError(ValueError):
    """An output value is NaN or infinite; the tick's messages must not be published."""


@dataclass(frozen=True)
class OutputConfig:
    """Frame ids and the covariance diagonals (x, y, z, roll, pitch, yaw) of the odometry."""

    odom_frame_id: str = 'odom'
    base_frame_id: str = 'base_link'
    pose_covariance_diagonal: tuple[float, ...] = (1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)
    twist_covariance_diagonal: tuple[float, ...] = (1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)


@dataclass(frozen=True)
class TickMessages:
    """The five messages of one tick, all with the same header stamp."""

    odometry: Odometry
    caster_joint: JointState
    normal_forces: Vector3Stamped
    constraint_forces: Vector3Stamped
    slip_mode: UInt8


def stamp_to_seconds(stamp: Time) -> float:
    """builtin_interfaces/Time → s."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """s → builtin_interfaces/Time (rounded to the nanosecond)."""
    total = int(round(seconds * 1e9))
    return Time(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)


def wrench_to_array(msg: WrenchStamped) -> np.ndarray:
    """WrenchStamped → (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m, in the message's own frame."""
    force, torque = msg.wrench.force, msg.wrench.torque
    return np.array([force.x, force.y, force.z, torque.x, torque.y, torque.z], dtype=float)


def array_to_wrench(wrench: np.ndarray | list[float], stamp_s: float, frame_id: str) -> WrenchStamped:
    """(Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m → WrenchStamped stamped ``stamp_s`` in ``frame_id``."""
    msg = WrenchStamped()
    msg.header.stamp = seconds_to_stamp(stamp_s)
    msg.header.frame_id = frame_id
    force, torque = msg.wrench.force, msg.wrench.torque
    force.x, force.y, force.z, torque.x, torque.y, torque.z = (float(v) for v in wrench)
    return msg


def slip_mode_byte(state: WalkerState) -> int:
    """bit 0 rear axle sliding, bit 1 caster sliding, bit 2 a wheel lifted."""
    return int(state.mode) | (LIFTED_BIT if state.lifted else 0)


def tick_messages(result: TickResult, config: OutputConfig) -> TickMessages:
    """The output messages of one tick; raises NonFiniteOutputError rather than carry NaN/Inf."""
    state = result.state
    x, y, yaw, v_forward, v_left, yaw_rate = _finite(
        'odometry', odometry_from_state(state.q, state.qd))
    theta_c, theta_c_rate = _finite('caster joint', (state.q[3], state.qd[3]))
    n1, n2, n3 = _finite('normal forces', state.normal_forces)
    lam1, lam2 = _finite('constraint forces', state.lam)
    stamp = seconds_to_stamp(result.stamp)

    odometry = Odometry()
    odometry.header = Header(stamp=stamp, frame_id=config.odom_frame_id)
    odometry.child_frame_id = config.base_frame_id
    pose = odometry.pose.pose
    pose.position.x, pose.position.y = x, y
    pose.orientation.z, pose.orientation.w = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
    odometry.pose.covariance = _diagonal_covariance(config.pose_covariance_diagonal)
    twist = odometry.twist.twist
    twist.linear.x, twist.linear.y, twist.angular.z = v_forward, v_left, yaw_rate
    odometry.twist.covariance = _diagonal_covariance(config.twist_covariance_diagonal)

    caster_joint = JointState(header=Header(stamp=stamp, frame_id=config.base_frame_id),
                              name=[CASTER_JOINT_NAME], position=[theta_c], velocity=[theta_c_rate])
    normal_forces = Vector3Stamped(header=Header(stamp=stamp, frame_id=config.base_frame_id))
    normal_forces.vector.x, normal_forces.vector.y, normal_forces.vector.z = n1, n2, n3
    constraint_forces = Vector3Stamped(header=Header(stamp=stamp, frame_id=config.base_frame_id))
    constraint_forces.vector.x, constraint_forces.vector.y = lam1, lam2
    return TickMessages(odometry, caster_joint, normal_forces, constraint_forces,
                        UInt8(data=slip_mode_byte(state)))


class DiagnosticsWindow:
    """Collects ticks between two /diagnostics messages and builds the DiagnosticArray.

    Levels: ERROR while a handle is stale; WARN when samples were dropped, ticks overran, model steps
    failed or the clock jumped back within the window; OK otherwise.
    """

    def __init__(self, name: str):
        self.name = name
        self._last: TickResult | None = None
        self._window_start: TickResult | None = None
        self._step_times: list[float] = []
        self._max_residual = 0.0
        self._unpublishable = 0
        self._unpublishable_before = 0

    def add(self, result: TickResult) -> None:
        """Account one tick."""
        if self._window_start is None:
            self._window_start = result
        self._last = result
        self._step_times.append(result.step_time)
        self._max_residual = max(self._max_residual, result.constraint_residual)

    def add_unpublishable(self) -> None:
        """Account a tick whose outputs were not finite (and so not published)."""
        self._unpublishable += 1

    def build(self, stamp_s: float) -> DiagnosticArray | None:
        """The diagnostics of the window that ends now (None before the first tick); starts a new one."""
        if self._last is None or self._window_start is None:
            return None
        last, first = self._last, self._window_start
        span = last.stamp - first.stamp
        statuses = [self._input_status(handle, index, first, last, span) for index, handle in enumerate(HANDLES)]
        statuses.append(self._dynamics_status(first, last))
        self._window_start = last
        self._step_times = []
        self._max_residual = 0.0
        self._unpublishable_before = self._unpublishable
        return DiagnosticArray(header=Header(stamp=seconds_to_stamp(stamp_s)), status=statuses)

    def _input_status(self, handle: str, index: int, first: TickResult, last: TickResult,
                      span: float) -> DiagnosticStatus:
        now, before = last.counters.handles[handle], first.counters.handles[handle]
        rate = (now.accepted - before.accepted) / span if span > 0.0 else 0.0
        if last.stale[index]:
            level, message = DiagnosticStatus.ERROR, 'stale: no valid wrench within input_timeout, taken as zero'
        elif now.dropped > before.dropped:
            level, message = DiagnosticStatus.WARN, 'samples dropped'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        return _status(level, f'{self.name}: {handle} handle wrench', message, {
            'topic': WRENCH_TOPICS[handle],
            'rate_hz': f'{rate:.1f}',
            'stale': str(last.stale[index]),
            'received': str(now.received),
            'accepted': str(now.accepted),
            'dropped': str(now.dropped),
            'dropped_non_finite': str(now.non_finite),
            'dropped_absurd': str(now.absurd),
            'dropped_out_of_order': str(now.out_of_order),
        })

    def _dynamics_status(self, first: TickResult, last: TickResult) -> DiagnosticStatus:
        counters, before = last.counters, first.counters
        if (counters.overruns > before.overruns or counters.time_resets > before.time_resets
                or counters.failed_steps > before.failed_steps
                or self._unpublishable > self._unpublishable_before):
            level, message = DiagnosticStatus.WARN, 'overruns, time resets, failed steps or unpublishable ticks'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        step_times = self._step_times or [0.0]
        return _status(level, f'{self.name}: dynamics', message, {
            'step_time_mean_ms': f'{1e3 * float(np.mean(step_times)):.3f}',
            'step_time_max_ms': f'{1e3 * max(step_times):.3f}',
            'constraint_residual_max_m_s': f'{self._max_residual:.3e}',
            'slip_mode': str(slip_mode_byte(last.state)),
            'ticks': str(counters.ticks),
            'overruns': str(counters.overruns),
            'skipped_periods': str(counters.skipped_periods),
            'time_resets': str(counters.time_resets),
            'failed_steps': str(counters.failed_steps),
            'unpublishable_ticks': str(self._unpublishable),
        })


def _status(level: bytes, name: str, message: str, values: dict[str, str]) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id='walker',
                            values=[KeyValue(key=key, value=value) for key, value in values.items()])


def _finite(what: str, values) -> tuple[float, ...]:
    numbers = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in numbers):
        raise NonFiniteOutputError(f'{what} not finite: {numbers}')
    return numbers


def _diagonal_covariance(diagonal: tuple[float, ...]) -> list[float]:
    covariance = [0.0] * 36
    for index, variance in enumerate(diagonal):
        covariance[7 * index] = float(variance)
    return covariance
