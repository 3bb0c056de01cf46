"""output_bag: model_node's topics of a whole-bag run (its ticks, /diagnostics, the look-ahead) written
to a bag in bulk, at the ticks' bag times."""
from __future__ import annotations

from typing import Iterator, Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, UInt8
from visualization_msgs.msg import MarkerArray

from walker_dynamics.bags import BagWriter
from walker_dynamics.bags.bulk import RawMessages
from walker_dynamics.engine import RunnerCounters, TickResult
from walker_dynamics.engine.layout import (
    INFO_RESIDUAL, INFO_STALE_LEFT, INFO_STALE_RIGHT, INFO_STAMP, INFO_STEPS, INFO_TIME_RESET, LEFT, RIGHT)
from walker_dynamics.engine.loop import LoopResult
from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
from walker_dynamics.interface.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC, NORMAL_FORCES_TOPIC,
    ODOMETRY_TOPIC, PREDICTED_PATH_TOPIC, SLIP_MODE_TOPIC, STOP_PATH_TOPIC, DiagnosticsWindow, TickEncoder)
from walker_dynamics.model import WalkerState
from walker_dynamics.tools.offline.lookahead_replay import Lookahead
from walker_dynamics.tools.offline.ticks import Ticks


OUTPUT_TOPICS = (
    (ODOMETRY_TOPIC, Odometry), (CASTER_JOINT_TOPIC, JointState),
    (NORMAL_FORCES_TOPIC, Vector3Stamped), (CONSTRAINT_FORCES_TOPIC, Vector3Stamped),
    (SLIP_MODE_TOPIC, UInt8), (DIAGNOSTICS_TOPIC, DiagnosticArray),
)


LOOKAHEAD_TOPICS = ((PREDICTED_PATH_TOPIC, PathMsg), (STOP_PATH_TOPIC, PathMsg), (LOOKAHEAD_TOPIC, Float64MultiArray),
                    (MARKERS_TOPIC, MarkerArray))
"""What ``--horizon`` adds to the output bag, in model_node's order."""


def write_outputs(output_bag: BagWriter, ticks: Ticks, settings, looks: Optional[Lookahead] = None) -> None:
    """model_node's topics of every published tick and /diagnostics, at the ticks' bag times, in bulk;
    with ``looks`` also the look-ahead topics after the outputs of each tick that predicted."""
    qos = QoSProfile(depth=settings.output_qos_depth, reliability=ReliabilityPolicy.RELIABLE)
    topics = OUTPUT_TOPICS + (LOOKAHEAD_TOPICS if looks is not None else ())
    for topic, msg_type in topics:
        output_bag.add_topic(topic, msg_type, qos)
    sec, nanosec = np.divmod(ticks.stamp_ns, 1_000_000_000)
    rows = TickEncoder(settings.output).encode_rows(sec, nanosec, ticks.values)
    count, names = len(ticks.published), [topic for topic, _ in topics]
    # message j of tick k: connection of TickEncoder.TOPICS[j], bytes rows[j][k], time: the tick's clock
    tick_connection = np.tile([names.index(topic) for topic in TickEncoder.TOPICS], count)
    sizes = np.array([r.shape[1] for r in rows], np.int64)
    starts = np.concatenate(([0], np.cumsum(sizes * count)[:-1]))
    tick_offset = (starts[None, :] + np.arange(count)[:, None] * sizes[None, :]).ravel()
    tick_time = np.repeat(ticks.loop.clock_ns[ticks.published], len(rows))
    extra = [(clock, names.index(DIAGNOSTICS_TOPIC), serialize_message(array), 0)   # before the tick's outputs
             for clock, array in diagnostics_messages(ticks, settings)]
    if looks is not None:                                                           # after them
        extra += [(clock, names.index(topic), data, 2) for clock, (topic, data) in lookahead_messages(looks, settings)]
    datas = [data for _, _, data, _ in extra]
    extra_length = np.fromiter(map(len, datas), np.int64, len(datas))
    extra_offset = int(np.sum(sizes * count)) + np.concatenate(([0], np.cumsum(extra_length)[:-1])).astype(np.int64)
    buffer = np.concatenate([r.ravel() for r in rows] + [np.frombuffer(b''.join(datas), np.uint8)])
    time_ns = np.concatenate((tick_time, np.array([e[0] for e in extra], np.int64)))
    kind = np.concatenate((np.ones(len(tick_time), np.int64), np.array([e[3] for e in extra], np.int64)))
    order = np.lexsort((np.arange(len(time_ns)), kind, time_ns))   # by time; at one time diagnostics, ticks, look-ahead
    connection = np.concatenate((tick_connection, np.array([e[1] for e in extra], np.int64)))
    offset = np.concatenate((tick_offset, extra_offset))
    length = np.concatenate((np.tile(sizes, count), extra_length))
    output_bag.write_raw(RawMessages(tuple(names), connection[order], time_ns[order], buffer, offset[order],
                                     length[order]))


def lookahead_messages(looks: Lookahead, settings) -> Iterator[tuple[int, tuple[str, bytes]]]:
    """(bag time ns, (topic, serialized message)) of model_node's look-ahead topics, in LOOKAHEAD_TOPICS order."""
    ticks, encoder = looks.ticks, LookaheadEncoder(settings.output.odom_frame_id)
    for row, prediction in zip(looks.rows.tolist(), looks.predictions):
        k = ticks.published[row]
        state, used, stamp = ticks.loop.states[k], ticks.loop.used[k], float(ticks.loop.info[k, INFO_STAMP])
        clock = int(ticks.loop.clock_ns[k])
        for (topic, _), data in zip(LOOKAHEAD_TOPICS, encoder.encode(prediction, state, used, settings.params, stamp)):
            yield clock, (topic, data)


def diagnostics_messages(ticks: Ticks, settings) -> list[tuple[int, DiagnosticArray]]:
    """(bag time ns, DiagnosticArray) as model_node publishes them every ``diagnostics_period`` on the
    bag clock: the runner's counters and flags of each window; the step time is the run's mean per tick."""
    loop = ticks.loop
    if not len(loop):
        return []
    diagnostics = DiagnosticsWindow('offline')
    period_ns = int(round(settings.diagnostics_period * 1e9))
    unpublishable = np.zeros(len(loop), bool)
    stepped = loop.info[:, INFO_STEPS] > 0
    unpublishable[stepped] = True
    unpublishable[ticks.published] = False
    out, next_at, start = [], int(loop.clock_ns[0]) + period_ns, 0
    diagnostics.add(_tick_result(loop, 0, ticks.seconds_per_tick, loop.info[0, INFO_RESIDUAL]))
    for k, clock in enumerate(loop.clock_ns.tolist()):
        if clock < next_at:
            continue
        for _ in range(int(np.count_nonzero(unpublishable[start + 1:k + 1]))):
            diagnostics.add_unpublishable()
        residual = float(loop.info[start + 1:k + 1, INFO_RESIDUAL].max()) if k > start else 0.0
        diagnostics.add(_tick_result(loop, k, ticks.seconds_per_tick, residual))
        array = diagnostics.build(clock * 1e-9)
        if array is not None:
            out.append((clock, array))
        next_at += period_ns
        start = k
    return out


def _tick_result(loop: LoopResult, k: int, step_time: float, residual: float) -> TickResult:
    """Tick k of ``loop`` as the TickResult model_node's diagnostics take."""
    info = loop.info[k]
    return TickResult(stamp=float(info[INFO_STAMP]), state=WalkerState(loop.states[k].copy()),
                      steps=int(info[INFO_STEPS]), stale=(bool(info[INFO_STALE_LEFT]), bool(info[INFO_STALE_RIGHT])),
                      used=(tuple(loop.used[k, LEFT:RIGHT].tolist()), tuple(loop.used[k, RIGHT:].tolist())),
                      time_reset=bool(info[INFO_TIME_RESET]), counters=RunnerCounters.of(loop.counts[k]),
                      constraint_residual=float(residual), step_time=step_time)
