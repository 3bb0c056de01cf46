"""Translation between ROS 2 messages and the model runner; shared by model_node and offline tools.

Output conventions (REP 103/105): odometry pose in ``odom`` (x forward at the initial heading, y
left), twist in ``base_link`` (origin at the rear-axle midpoint); every message of one tick carries
the tick's model-time stamp. Nothing non-finite is ever built: NonFiniteOutputError instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message
from std_msgs.msg import Header

from walker_dynamics.bags.cdr import (
    OdometryDecoder, OdometryFields, WrenchDecoder, WrenchSample, stamp_parts, stamp_seconds)
from walker_dynamics.bags.cdr_layout import Definitions, message_layout
from walker_dynamics.engine import HANDLES, TickResult
from walker_dynamics.engine.layout import MEASUREMENT_POSE_COV, MEASUREMENT_SIZE, MEASUREMENT_TWIST_COV
from walker_dynamics.interface.message_definitions import rclpy_definitions
from walker_dynamics.model import LIFTED_BIT, Mode, slip_mode_byte  # noqa: F401 (re-exported)
from walker_dynamics.model.frames import tick_values

WRENCH_TOPICS = {handle: f'/walker/{handle}_handle/wrench' for handle in HANDLES}
ODOMETRY_TOPIC = '/walker/predicted_odom'
CASTER_JOINT_TOPIC = '/walker/caster_joint'
NORMAL_FORCES_TOPIC = '/walker/normal_forces'
CONSTRAINT_FORCES_TOPIC = '/walker/constraint_forces'
SLIP_MODE_TOPIC = '/walker/slip_mode'
DIAGNOSTICS_TOPIC = '/diagnostics'
PREDICTED_PATH_TOPIC = '/walker/predicted_path'
STOP_PATH_TOPIC = '/walker/stop_path'
LOOKAHEAD_TOPIC = '/walker/lookahead'
MARKERS_TOPIC = '/walker/markers'
CASTER_JOINT_NAME = 'caster_swivel'
STAMP = ('header.stamp.sec', 'header.stamp.nanosec')
"""The leaves of a std_msgs/Header's stamp, as a message's first field (cdr_layout names)."""
WRENCH_DECODER = WrenchDecoder(rclpy_definitions)
"""The fast decoder of WrenchStamped, laid out by rclpy's own class (refuses at import if it changed)."""
ODOMETRY_DECODER = OdometryDecoder(rclpy_definitions)
"""The same for nav_msgs/Odometry (the observer's measurements)."""


class NonFiniteOutputError(ValueError):
    """An output value is NaN or infinite; the tick's messages must not be published."""


@dataclass(frozen=True)
class OutputConfig:
    """Frame ids and the covariance diagonals (x, y, z, roll, pitch, yaw) of the odometry."""

    odom_frame_id: str = 'odom'
    base_frame_id: str = 'base_link'
    pose_covariance_diagonal: tuple[float, ...] = (1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)
    twist_covariance_diagonal: tuple[float, ...] = (1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)


def stamp_to_seconds(stamp: Time) -> float:
    """builtin_interfaces/Time → s."""
    return stamp_seconds(stamp.sec, stamp.nanosec)


def seconds_to_stamp(seconds: float) -> Time:
    """s → builtin_interfaces/Time (rounded to the nanosecond)."""
    sec, nanosec = stamp_parts(seconds)
    return Time(sec=sec, nanosec=nanosec)


def wrench_values(msg: WrenchStamped) -> tuple[float, float, float, float, float, float]:
    """WrenchStamped → (Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m, in the message's own frame, as a tuple."""
    force, torque = msg.wrench.force, msg.wrench.torque
    return (force.x, force.y, force.z, torque.x, torque.y, torque.z)


def message_sample(msg: WrenchStamped) -> WrenchSample:
    """A received WrenchStamped as a WrenchSample."""
    return WrenchSample(stamp_to_seconds(msg.header.stamp), msg.header.frame_id, wrench_values(msg))


ODOMETRY_AXES = (0, 1, 5)
"""The rows and columns of a nav_msgs/Odometry 6×6 covariance that a planar measurement keeps: x, y, yaw
(pose); v_forward, v_left, yaw_rate (twist, base_link)."""


def measurement(msg) -> tuple[float, np.ndarray]:
    """(header stamp s, the observer's MEASUREMENT_SIZE values) of a nav_msgs/Odometry (``measurement_of``)."""
    pose, twist = msg.pose.pose, msg.twist.twist
    o, p, v, w = pose.orientation, pose.position, twist.linear, twist.angular
    return measurement_of(OdometryFields(
        stamp_seconds(msg.header.stamp.sec, msg.header.stamp.nanosec), (p.x, p.y, p.z), (o.x, o.y, o.z, o.w),
        msg.pose.covariance, (v.x, v.y, v.z, w.x, w.y, w.z), msg.twist.covariance))


def measurement_of(fields: OdometryFields) -> tuple[float, np.ndarray]:
    """(header stamp s, the observer's MEASUREMENT_SIZE values) of an Odometry's numbers: x, y, yaw (from
    the quaternion), v_forward, v_left, yaw_rate, then the 3×3 x-y-yaw block of the pose covariance and the
    vx-vy-wz block of the twist covariance (``engine.layout.MEASUREMENT_*``)."""
    qx, qy, qz, qw = fields.orientation
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    values = np.empty(MEASUREMENT_SIZE)
    twist = fields.twist
    values[:6] = (fields.position[0], fields.position[1], yaw, twist[0], twist[1], twist[5])
    pose_cov, twist_cov = fields.pose_covariance, fields.twist_covariance
    for i, a in enumerate(ODOMETRY_AXES):
        for j, b in enumerate(ODOMETRY_AXES):
            values[MEASUREMENT_POSE_COV + 3 * i + j] = pose_cov[6 * a + b]
            values[MEASUREMENT_TWIST_COV + 3 * i + j] = twist_cov[6 * a + b]
    return fields.stamp, values


def odometry_measurement(data: bytes) -> tuple[float, np.ndarray]:
    """The serialized bytes of a nav_msgs/Odometry as ``measurement`` gives them, equal to rclpy's decoding:
    the plain CDR layout read directly (ODOMETRY_DECODER, a few µs), anything else through
    ``rclpy.serialization.deserialize_message`` (raising what it raises)."""
    fields = ODOMETRY_DECODER.decode(data)
    return measurement(deserialize_message(data, Odometry)) if fields is None else measurement_of(fields)


def wrench_sample(data: bytes) -> WrenchSample:
    """The serialized bytes of a WrenchStamped as a WrenchSample, equal to rclpy's decoding.

    The plain CDR layout is read directly (WRENCH_DECODER, ~1 µs); anything else goes through
    ``rclpy.serialization.deserialize_message`` and raises what it raises.
    """
    sample = WRENCH_DECODER.decode(data)
    return message_sample(deserialize_message(data, WrenchStamped)) if sample is None else sample


def array_to_wrench(wrench: np.ndarray | list[float], stamp_s: float, frame_id: str) -> WrenchStamped:
    """(Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m → WrenchStamped stamped ``stamp_s`` in ``frame_id``."""
    msg = WrenchStamped()
    msg.header.stamp = seconds_to_stamp(stamp_s)
    msg.header.frame_id = frame_id
    force, torque = msg.wrench.force, msg.wrench.torque
    force.x, force.y, force.z, torque.x, torque.y, torque.z = (float(v) for v in wrench)
    return msg


class TickOutputs(NamedTuple):
    """The numbers of one tick's messages, all finite: stamp (s, ns), odometry pose (m, yaw rad and
    its quaternion's z and w) and twist (m/s, rad/s) in odom/base_link, caster joint (rad, rad/s), normal
    forces N1–N3 and constraint forces λ1, λ2 (N), slip-mode byte."""

    sec: int
    nanosec: int
    x: float
    y: float
    yaw: float
    qz: float
    qw: float
    v_forward: float
    v_left: float
    yaw_rate: float
    theta_c: float
    theta_c_rate: float
    N1: float
    N2: float
    N3: float
    lambda1: float
    lambda2: float
    slip_mode: int


def tick_outputs(result: TickResult) -> TickOutputs:
    """What one tick publishes; raises NonFiniteOutputError rather than carry NaN/Inf."""
    values = tick_values(result.state.packed)
    if not math.isfinite(sum(values)):
        require_finite('odometry', values[0:8])
        require_finite('caster joint', values[8:10])
        require_finite('normal forces', values[10:13])
        require_finite('constraint forces', values[13:15])
    sec, nanosec = stamp_parts(result.stamp)
    return TickOutputs(sec, nanosec, *values[:15], int(values[15]))


class TickEncoder:
    """The CDR bytes of the five messages of a tick, in TOPICS order (what ``serialize_message`` gives
    for them, up to padding bytes), packed straight from TickOutputs: a batch run writes ~1000 messages
    per second of bag and building rclpy messages first would cost more than the model. The layouts
    come from ``definitions`` (rclpy's classes): LayoutError at construction if one changed."""

    TOPICS = (ODOMETRY_TOPIC, CASTER_JOINT_TOPIC, NORMAL_FORCES_TOPIC, CONSTRAINT_FORCES_TOPIC,
              SLIP_MODE_TOPIC)
    """The topics of ``encode``'s five byte strings, in order."""

    def __init__(self, config: OutputConfig, definitions: Definitions = rclpy_definitions):
        base = config.base_frame_id
        odometry = message_layout(definitions, 'nav_msgs/msg/Odometry',
                                  {'header.frame_id': config.odom_frame_id, 'child_frame_id': base})
        self._odometry = odometry.packer(
            (*STAMP, 'pose.pose.position.x', 'pose.pose.position.y', 'pose.pose.orientation.z',
             'pose.pose.orientation.w', 'twist.twist.linear.x', 'twist.twist.linear.y', 'twist.twist.angular.z'),
            {'pose.pose.position.z': 0.0, 'pose.pose.orientation.x': 0.0, 'pose.pose.orientation.y': 0.0,
             'pose.covariance': _diagonal_covariance(config.pose_covariance_diagonal),
             'twist.twist.linear.z': 0.0, 'twist.twist.angular.x': 0.0, 'twist.twist.angular.y': 0.0,
             'twist.covariance': _diagonal_covariance(config.twist_covariance_diagonal)})
        joint = message_layout(definitions, 'sensor_msgs/msg/JointState',
                               {'header.frame_id': base, 'name': [CASTER_JOINT_NAME], 'position': 1, 'velocity': 1})
        self._joint = joint.packer((*STAMP, 'position', 'velocity'))
        vector = message_layout(definitions, 'geometry_msgs/msg/Vector3Stamped', {'header.frame_id': base})
        self._normal = vector.packer((*STAMP, 'vector.x', 'vector.y', 'vector.z'))
        self._constraint = vector.packer((*STAMP, 'vector.x', 'vector.y'), {'vector.z': 0.0})
        self._slip = message_layout(definitions, 'std_msgs/msg/UInt8').packer(('data',))

    def encode(self, out: TickOutputs) -> tuple[bytes, bytes, bytes, bytes, bytes]:
        """The serialized odometry, caster joint, normal forces, constraint forces, slip mode."""
        sec, nanosec = out.sec, out.nanosec
        return (
            self._odometry.pack((sec, nanosec, out.x, out.y, out.qz, out.qw, out.v_forward, out.v_left,
                                 out.yaw_rate)),
            self._joint.pack((sec, nanosec, out.theta_c, out.theta_c_rate)),
            self._normal.pack((sec, nanosec, out.N1, out.N2, out.N3)),
            self._constraint.pack((sec, nanosec, out.lambda1, out.lambda2)),
            self._slip.pack((out.slip_mode,)),
        )

    def encode_many(self, sec: np.ndarray, nanosec: np.ndarray, values: np.ndarray) -> tuple[list[bytes], ...]:
        """``encode`` for many ticks at once: stamps (sec, nanosec) and rows of ``frames.TICK_VALUES``;
        the five lists of serialized messages, the same bytes as ``encode`` gives tick by tick."""
        return tuple([row.tobytes() for row in rows] for rows in self.encode_rows(sec, nanosec, values))

    def encode_rows(self, sec: np.ndarray, nanosec: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, ...]:
        """``encode_many`` as five uint8 arrays, one row of message bytes per tick (each topic's
        messages have one fixed size)."""
        (x, y, _yaw, qz, qw, v_forward, v_left, yaw_rate, theta_c, theta_c_rate, n1, n2, n3, lam1, lam2,
         slip_mode) = values.T
        return (
            self._odometry.pack_rows((sec, nanosec, x, y, qz, qw, v_forward, v_left, yaw_rate)),
            self._joint.pack_rows((sec, nanosec, theta_c, theta_c_rate)),
            self._normal.pack_rows((sec, nanosec, n1, n2, n3)),
            self._constraint.pack_rows((sec, nanosec, lam1, lam2)),
            self._slip.pack_rows((slip_mode,)),
        )


class DiagnosticsWindow:
    """Collects ticks between two /diagnostics messages and builds the DiagnosticArray.

    Levels: ERROR while a handle is stale; WARN when samples were dropped, ticks overran, model steps
    failed, the clock jumped back or ticks carried a stale prediction's warning bits within the
    window; OK otherwise. With the look-ahead on, the dynamics status also gives the predictions'
    time (the last one and the longest of the window, ms of wall time on the worker thread), the
    look-ahead periods that passed without a prediction starting and the ticks published with a stale one.
    """

    def __init__(self, name: str):
        self.name = name
        self._last: TickResult | None = None
        self._window_start: TickResult | None = None
        self._step_times: list[float] = []
        self._max_residual = 0.0
        self._unpublishable = 0
        self._unpublishable_before = 0
        self._predictions = 0
        self._prediction_last = self._prediction_max = 0.0
        self._skipped_predictions = 0
        self._stale_ticks = self._stale_ticks_before = 0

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

    def add_prediction(self, seconds: float, skipped: int) -> None:
        """Account a published prediction whose kernel took ``seconds`` (s) and that started ``skipped``
        look-ahead periods after it was due."""
        self._predictions += 1
        self._prediction_last = seconds
        self._prediction_max = max(self._prediction_max, seconds)
        self._skipped_predictions += skipped

    def add_stale_prediction_tick(self) -> None:
        """Account a tick published with a stale prediction's warning bits (contacts.PREDICTION_STALE_BIT)."""
        self._stale_ticks += 1

    def build(self, stamp_s: float, node_values: Mapping[str, str] | None = None) -> DiagnosticArray | None:
        """The diagnostics of the window that ends now (None before the first tick); starts a new one.

        ``node_values`` are added to the dynamics status (e.g. the node's parameter changes)."""
        if self._last is None or self._window_start is None:
            return None
        last, first = self._last, self._window_start
        span = last.stamp - first.stamp
        statuses = [self._input_status(handle, index, first, last, span) for index, handle in enumerate(HANDLES)]
        statuses.append(self._dynamics_status(first, last))
        statuses[-1].values.extend(KeyValue(key=key, value=value) for key, value in (node_values or {}).items())
        if last.observer is not None:
            statuses.append(self._observer_status(first, last))
        self._window_start = last
        self._step_times = []
        self._max_residual = 0.0
        self._unpublishable_before = self._unpublishable
        self._prediction_max = 0.0
        self._stale_ticks_before = self._stale_ticks
        return DiagnosticArray(header=Header(stamp=seconds_to_stamp(stamp_s)), status=statuses)

    def _input_status(self, handle: str, index: int, first: TickResult, last: TickResult,
                      span: float) -> DiagnosticStatus:
        now, before = last.counters.handles[handle], first.counters.handles[handle]
        rate = (now.accepted - before.accepted) / span if span > 0.0 else 0.0
        if last.stale[index]:
            level, message = DiagnosticStatus.ERROR, 'stale: no valid wrench within input_timeout, taken as zero'
        elif now.dropped > before.dropped or now.lost > before.lost:
            level, message = DiagnosticStatus.WARN, 'samples dropped or lost'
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
            'resyncs': str(now.resyncs),
            'lost': str(now.lost),
            'late': str(now.late),
        })

    def _dynamics_status(self, first: TickResult, last: TickResult) -> DiagnosticStatus:
        counters, before = last.counters, first.counters
        if counters.failed_steps > before.failed_steps:
            level, message = DiagnosticStatus.ERROR, 'model steps failed (the model diverges): state not advancing'
        elif (counters.overruns > before.overruns or counters.time_resets > before.time_resets
                or self._unpublishable > self._unpublishable_before):
            level, message = DiagnosticStatus.WARN, 'overruns, time resets or unpublishable ticks'
        elif self._stale_ticks > self._stale_ticks_before:
            level, message = DiagnosticStatus.WARN, 'look-ahead late: ticks carried a stale prediction'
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
            **({'predictions': str(self._predictions),
                'prediction_time_last_ms': f'{1e3 * self._prediction_last:.3f}',
                'prediction_time_max_ms': f'{1e3 * self._prediction_max:.3f}',
                'predictions_skipped': str(self._skipped_predictions),
                'stale_prediction_ticks': str(self._stale_ticks)} if self._predictions else {}),
        })

    def _observer_status(self, first: TickResult, last: TickResult) -> DiagnosticStatus:
        """The observer's counts and estimates: WARN when measurements were gated, late or dropped in the window."""
        now, before = last.observer, first.observer or last.observer
        if (now.gated > before.gated or now.late > before.late or now.non_finite > before.non_finite
                or now.overflow > before.overflow):
            level, message = DiagnosticStatus.WARN, 'measurements gated, late or dropped'
        elif now.applied == before.applied:
            level, message = DiagnosticStatus.WARN, 'no measurement applied: open loop'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        values = {name: str(getattr(now, name)) for name in
                  ('received', 'applied', 'late', 'gated', 'non_finite', 'resyncs', 'overflow')}
        for name, (estimate, sd) in last.estimates.items():
            values[f'est_{name}'], values[f'est_{name}_sd'] = repr(estimate), repr(sd)
        return _status(level, f'{self.name}: observer', message, values)


def _status(level: bytes, name: str, message: str, values: dict[str, str]) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id='walker',
                            values=[KeyValue(key=key, value=value) for key, value in values.items()])


def require_finite(what: str, numbers: Sequence[float] | np.ndarray) -> Sequence[float] | np.ndarray:
    """``numbers`` (floats, or a numpy array checked in place), or NonFiniteOutputError naming ``what`` if one
    is NaN or Inf (for an array: the index of the first and its row)."""
    if not isinstance(numbers, np.ndarray):
        if not all(map(math.isfinite, numbers)):
            raise NonFiniteOutputError(f'{what} not finite: {tuple(numbers)}')
        return numbers
    if not math.isfinite(numbers.sum()):                # a sum of finite numbers is finite unless it overflows
        bad = np.argwhere(~np.isfinite(numbers))
        if len(bad):
            at = tuple(bad[0].tolist())
            raise NonFiniteOutputError(f'{what} not finite at {at}: {numbers[at[0]]}')
    return numbers


def _diagonal_covariance(diagonal: tuple[float, ...]) -> list[float]:
    """The 36 row-major elements of a 6×6 covariance with ``diagonal``."""
    covariance = [0.0] * 36
    for index, variance in enumerate(diagonal):
        covariance[7 * index] = float(variance)
    return covariance
