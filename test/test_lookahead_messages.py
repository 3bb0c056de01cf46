"""The look-ahead topics packed as CDR bytes (interface/lookahead_messages.py) read back by rclpy as the
messages they stand for: every field, for paths of every length, markers of every shape, odd frame ids."""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from model_fixtures import shipped_params, wrench
from walker_dynamics.bags.cdr import stamp_parts
from walker_dynamics.engine.layout import POSE_QW
from walker_dynamics.engine.lookahead import FIELDS, HorizonConfig, Predictor
from walker_dynamics.interface.lookahead_messages import LookaheadEncoder, marker_specs
from walker_dynamics.interface.messages import NonFiniteOutputError, seconds_to_stamp
from walker_dynamics.model import WalkerModel

PARAMS = shipped_params()
MODEL = WalkerModel(PARAMS)
HORIZON = HorizonConfig()


def prediction_after(push, seconds: float):
    """(packed state, wrenches 12, prediction) after ``seconds`` of ``push`` on both handles."""
    state = MODEL.initial_state()
    for _ in range(int(round(seconds / HORIZON.step))):
        state = MODEL.step(state, push, push, HORIZON.step)
    prediction = Predictor(HORIZON).predict(MODEL.constants, state.packed, push, push)
    return state.packed, np.concatenate([push, push]), prediction


def expected_path(poses, times, stamp: float, frame: str) -> Path:
    path = Path(header=Header(stamp=seconds_to_stamp(stamp), frame_id=frame))
    for (x, y, qz, qw, _), t in zip(poses.tolist(), times.tolist()):
        pose = PoseStamped(header=Header(frame_id=frame))
        pose.header.stamp.sec, pose.header.stamp.nanosec = stamp_parts(stamp + t)
        pose.pose.position.x, pose.pose.position.y = x, y
        pose.pose.orientation.z, pose.pose.orientation.w = qz, qw
        path.poses.append(pose)
    return path


def rgba(rgb) -> ColorRGBA:
    """ColorRGBA as it comes back from the wire: float32 channels."""
    r, g, b = (float(np.float32(v)) for v in rgb)
    return ColorRGBA(r=r, g=g, b=b, a=1.0)


def expected_marker(spec, stamp: float, frame: str) -> Marker:
    marker = Marker(header=Header(stamp=seconds_to_stamp(stamp), frame_id=frame), ns=spec.ns, id=spec.id,
                    type=spec.type, action=Marker.ADD, color=rgba(spec.rgb),
                    points=[Point(x=x, y=y, z=z) for x, y, z in spec.points],
                    colors=[rgba(rgb) for rgb in spec.colours])
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = spec.position
    marker.pose.orientation.w = 1.0
    marker.scale.x, marker.scale.y, marker.scale.z = spec.scale
    return marker


@pytest.mark.parametrize('push, seconds', [(wrench(fy=6.0, fz=-20.0), 1.0),     # rolling on: 41 poses each
                                           (wrench(), 0.0),                      # at rest: a one-pose stop path
                                           (wrench(fx=-45.0), 0.2),              # tipping: lifted colours
                                           (wrench(fx=13.0, fz=-40.0), 0.5)])    # sliding sideways
@pytest.mark.parametrize('frame', ['odom', 'o', 'odöm/walker_7'])
def test_the_bytes_are_the_messages(push, seconds, frame):
    state, wrenches, prediction = prediction_after(push, seconds)
    stamp = 1234.56789
    encoder = LookaheadEncoder(frame)
    for _ in range(2):                                  # the second time from the cached layouts
        hold, release, summary, markers = encoder.encode(prediction, state, wrenches, PARAMS, stamp)
        assert deserialize_message(hold, Path) == expected_path(prediction.hold_poses, prediction.hold_times,
                                                                stamp, frame)
        assert deserialize_message(release, Path) == expected_path(prediction.release_poses,
                                                                   prediction.release_times, stamp, frame)
        array = deserialize_message(summary, Float64MultiArray)
        assert array.layout.dim == [MultiArrayDimension(label=name, size=1, stride=1) for name in FIELDS]
        assert array.layout.data_offset == 0 and list(array.data) == list(prediction.summary)
        specs = marker_specs(state, wrenches, prediction, PARAMS)
        assert deserialize_message(markers, MarkerArray) == MarkerArray(
            markers=[expected_marker(spec, stamp, frame) for spec in specs])


def test_markers_show_the_walker_its_forces_and_both_paths():
    state, wrenches, prediction = prediction_after(wrench(fy=6.0, fz=-20.0), 1.0)
    specs = marker_specs(state, wrenches, prediction, PARAMS)
    assert [s.ns for s in specs] == ['footprint', 'wheels', 'normal_forces', 'wheels', 'normal_forces', 'wheels',
                                     'normal_forces', 'handle_forces', 'handle_forces', 'predicted_path', 'stop_path',
                                     'stop_path']
    wheels = [s for s in specs if s.ns == 'wheels']
    rear_gap = math.dist(wheels[1].position, wheels[2].position)
    assert rear_gap == pytest.approx(PARAMS.L, abs=1e-12)               # the rear wheels, L apart
    arrows = [s for s in specs if s.ns == 'normal_forces']
    assert [a.points[1][2] for a in arrows] == pytest.approx([0.01 * n for n in state[8:11]])   # N at 0.01 m/N
    path = next(s for s in specs if s.ns == 'predicted_path')
    assert path.points[0][0:2] == pytest.approx(tuple(prediction.hold_poses[0, 0:2]))
    assert len(path.colours) == len(path.points) == len(prediction.hold_poses)
    stop_end = specs[-1]
    assert stop_end.position[0:2] == pytest.approx(tuple(prediction.release_poses[-1, 0:2]))


def test_nothing_non_finite_is_encoded():
    state, wrenches, prediction = prediction_after(wrench(fy=6.0, fz=-20.0), 0.2)
    encoder = LookaheadEncoder('odom')
    with pytest.raises(NonFiniteOutputError):
        encoder.encode(prediction, state, wrenches, PARAMS, math.nan)
    broken = prediction.hold_poses.copy()
    broken[3, 0] = math.inf
    with pytest.raises(NonFiniteOutputError):
        encoder.path(broken, prediction.hold_times, 1.0, 'predicted path')
    with pytest.raises(NonFiniteOutputError):
        encoder.summary([*prediction.summary[:-1], math.nan])
    bad = wrenches.copy()
    bad[1] = math.nan
    with pytest.raises(NonFiniteOutputError):
        encoder.encode(prediction, state, bad, PARAMS, 1.0)


def long_prediction():
    """(packed state, push, prediction) of a walker at 1 m/s pushed on for 10 s: a predicted path of
    more than 200 poses."""
    long = HorizonConfig(horizon=10.0, path_dt=0.05, step=0.01, trend=0.0, period=0.5)
    push = wrench(fy=6.0, fz=-20.0)
    state = MODEL.initial_state(speed=1.0).packed
    return state, push, Predictor(long).predict(MODEL.constants, state, push, push)


def test_a_non_finite_pose_deep_in_a_path_is_caught_and_named():
    state, push, full = long_prediction()
    encoder = LookaheadEncoder('odom')
    last = len(full.release_poses) - 1
    for field, row, column, what in (('hold_poses', 149, 0, 'predicted path'),
                                     ('hold_poses', 149, POSE_QW, 'predicted path'),
                                     ('release_poses', last, 1, 'stop path'),
                                     ('hold_times', 149, None, 'predicted path times')):
        broken = getattr(full, field).copy()
        broken[row if column is None else (row, column)] = math.nan
        at = f'({row},)' if column is None else f'({row}, {column})'
        with pytest.raises(NonFiniteOutputError, match=re.escape(f'{what} not finite at {at}')):
            encoder.encode(dataclasses.replace(full, **{field: broken}), state, np.concatenate([push, push]),
                           PARAMS, 1.0)


def test_the_encoder_memory_stays_bounded_however_the_path_lengths_vary():
    """One compiled layout per path length and marker point count, never evicted
    (390 layouts, 476 MB over a long offline run). Paths of every length up to 200 poses: encoding a
    second set of lengths holds no more memory than the first did."""
    import random
    import tracemalloc

    state, push, full = long_prediction()
    assert len(full.hold_poses) > 200
    encoder = LookaheadEncoder('odom')

    def encode(lengths):
        for n in lengths:
            cut = dataclasses.replace(full, hold_poses=full.hold_poses[:n], hold_times=full.hold_times[:n],
                                      release_poses=full.release_poses[:n + 1],
                                      release_times=full.release_times[:n + 1])
            encoder.encode(cut, state, np.concatenate([push, push]), PARAMS, 1.0)
    odd, even = list(range(1, 201, 2)), list(range(2, 201, 2))
    random.Random(3).shuffle(odd)
    random.Random(4).shuffle(even)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        encode(odd)
        held = tracemalloc.get_traced_memory()[0] - base
        encode(even)
        grown = tracemalloc.get_traced_memory()[0] - base - held
    finally:
        tracemalloc.stop()
    assert grown < held / 2, (held, grown)
