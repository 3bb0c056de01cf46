"""The look-ahead topics as CDR bytes: /walker/predicted_path, /walker/stop_path (nav_msgs/Path),
/walker/lookahead (std_msgs/Float64MultiArray) and /walker/markers (visualization_msgs/MarkerArray).

model_node publishes these bytes (``Publisher.publish`` takes serialized messages) and ``offline
--horizon`` writes them into the output bag: one encoder for both. Packing them from the numbers with
``bags.cdr_layout`` (layouts derived from rclpy's message classes) costs about a tenth of building the
rclpy messages and having rclpy convert and serialize them. Path lengths vary from one prediction to
the next (the stop path ends at rest), so no layout is made per length: a path is laid out with at
most two poses and its further poses are copies of the second's bytes (each pose after the first
starts 8-byte aligned, so every later one is laid out alike), filled in as one numpy array (its payload
8-byte aligned in memory: numpy writes aligned float64 about twice as fast); a marker's
points and colours past its first are appended after it the same way (24 and 16 bytes each, so what
follows keeps its alignment). A handful of layouts serve every path length (``_cached``, bounded by
LAYOUT_CACHE_SIZE). A changed message definition stops the encoder at its construction (LayoutError).
``test/test_lookahead_messages.py`` checks that rclpy reads the bytes back as the messages they stand for.
"""
from __future__ import annotations

import itertools
import math
import struct
from collections import OrderedDict
from typing import Callable, NamedTuple, Sequence

import numpy as np
from visualization_msgs.msg import Marker

from walker_dynamics.bags.cdr import stamp_parts, stamps_parts
from walker_dynamics.bags.cdr_layout import PAYLOAD, Definitions, LayoutError, Packer, message_layout
from walker_dynamics.engine.layout import LEFT, POSE_MODE, POSE_QW, POSE_X, POSE_Y, RIGHT
from walker_dynamics.engine.lookahead import FIELDS, Prediction
from walker_dynamics.interface.message_definitions import rclpy_definitions
from walker_dynamics.interface.messages import STAMP, require_finite
from walker_dynamics.model import WalkerParams
from walker_dynamics.model.contacts import CASTER_SLIDING_BIT, REAR_SLIDING_BIT, STATE_BITS, slip_mode_bits
from walker_dynamics.model.frames import footprint, odom_point
from walker_dynamics.model.layout import NORMAL, Q
from walker_dynamics.palette import MODE_COLOURS, mode_name

MARKER_COLOURS = {**MODE_COLOURS, 'force': (0.1, 0.1, 0.1)}
"""RGB of the markers by contact mode (``palette``, as in the offline plots), the stop path and the handle forces."""
FORCE_SCALE = 0.01
"""m of arrow per N: the handle-force and normal-force arrows of /walker/markers."""
LAYOUT_CACHE_SIZE = 16
"""Compiled message layouts a LookaheadEncoder keeps (least recently used dropped first): paths of one
and of two poses, and the marker arrays by which markers have points and colours (a few kB each)."""


class MarkerSpec(NamedTuple):
    """What one visualization_msgs/Marker of /walker/markers holds (action ADD, identity orientation,
    no lifetime): namespace, id, type, position (m, odom), scale (m), RGB, points (m, odom) and
    per-point RGB (empty: the marker's colour), as rows of 3 (tuples, or an array for the paths)."""

    ns: str
    id: int
    type: int
    position: tuple[float, float, float]
    scale: tuple[float, float, float]
    rgb: tuple[float, float, float]
    points: Sequence[Sequence[float]] = ()
    colours: Sequence[Sequence[float]] = ()


POSE_ARGUMENTS = (*STAMP, 'pose.position.x', 'pose.position.y', 'pose.orientation.z', 'pose.orientation.w')
"""The leaves of a path's geometry_msgs/PoseStamped that vary (planar pose); the others are 0."""
MARKER_ARGUMENTS = (*STAMP, 'id', 'type', 'pose.position.x', 'pose.position.y', 'pose.position.z',
                    'scale.x', 'scale.y', 'scale.z', 'color.r', 'color.g', 'color.b')
"""The leaves of a visualization_msgs/Marker that a MarkerSpec sets (then its points, its colours with alpha 1)."""
MARKER_CONSTANTS = {'action': Marker.ADD, 'pose.orientation.x': 0.0, 'pose.orientation.y': 0.0,
                    'pose.orientation.z': 0.0, 'pose.orientation.w': 1.0, 'color.a': 1.0, 'lifetime.sec': 0,
                    'lifetime.nanosec': 0, 'frame_locked': 0, 'texture.header.stamp.sec': 0,
                    'texture.header.stamp.nanosec': 0, 'mesh_use_embedded_materials': 0}
"""The other numeric leaves of a Marker (its strings and sequences but ns, points, colors are empty)."""


class LookaheadEncoder:
    """The four look-ahead messages of one prediction as CDR bytes, in ``frame_id`` (odom); the
    layouts come from ``definitions`` (rclpy's classes): LayoutError at construction if one changed."""

    def __init__(self, frame_id: str, definitions: Definitions = rclpy_definitions):
        self.frame_id = frame_id
        self._definitions = definitions
        self._layouts: OrderedDict[object, Packer] = OrderedDict()
        self._summary = self._summary_packer()
        self._path_packer(1)
        self._path_packer(2)
        self._markers_packer([MarkerSpec('', 0, 0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, ((0.0,) * 3,), ((0.0,) * 3,))])

    def encode(self, prediction: Prediction, state: np.ndarray, wrenches: Sequence[float], params: WalkerParams,
               stamp_s: float) -> tuple[bytes, bytes, bytes, bytes]:
        """(predicted path, stop path, summary, markers) of ``prediction`` made from packed ``state``
        with ``wrenches`` (left 0:6, right 6:12, frame 1) at ``stamp_s`` (s), the walker's geometry
        from ``params``; raises NonFiniteOutputError rather than carry NaN/Inf."""
        require_finite('look-ahead stamp', [stamp_s])
        return (self.path(prediction.hold_poses, prediction.hold_times, stamp_s, 'predicted path'),
                self.path(prediction.release_poses, prediction.release_times, stamp_s, 'stop path'),
                self.summary(prediction.summary),
                self.markers(marker_specs(state, wrenches, prediction, params), stamp_s))

    def path(self, poses: np.ndarray, times: np.ndarray, stamp_s: float, what: str) -> bytes:
        """nav_msgs/Path of ``poses`` (rows of lookahead.POSE_* columns), ``times`` s after ``stamp_s``,
        each pose stamped with its future time; NonFiniteOutputError naming ``what`` (the path) on NaN/Inf."""
        planar = require_finite(what, poses[:, POSE_X:POSE_QW + 1])
        require_finite(what + ' times', times)
        count, laid = len(poses), min(len(poses), 2)
        packer, more = self._cached(('path', laid), lambda: self._path_packer(laid))
        sec, nanosec = stamps_parts(stamp_s + times)
        values = [*stamp_parts(stamp_s)]
        for stamp, pose in zip(zip(sec[:2].tolist(), nanosec[:2].tolist()), planar[:2].tolist()):
            values += (*stamp, *pose)
        data = packer.pack(tuple(values))
        if count <= 2:
            return data
        count_at, first, element = more
        message = np.empty(PAYLOAD + len(data) + (count - 2) * element.itemsize, np.uint8)[PAYLOAD:]
        message[:len(data)] = np.frombuffer(data, np.uint8)
        rows = message[len(data):]
        rows.reshape(count - 2, element.itemsize)[:] = message[first:len(data)]
        table = rows.view(element)
        table[STAMP[0]], table[STAMP[1]] = sec[2:], nanosec[2:]
        for name, column in zip(POSE_ARGUMENTS[2:], planar[2:].T):
            table[name] = column
        message[count_at:count_at + 4].view('<u4')[0] = count
        return message.tobytes()

    def summary(self, summary: Sequence[float]) -> bytes:
        """std_msgs/Float64MultiArray: one layout dimension per field of ``lookahead.FIELDS`` (label the
        field's name, size 1, stride 1), data in that order."""
        return self._summary.pack(tuple(float(v) for v in require_finite('look-ahead', summary)))

    def markers(self, specs: Sequence[MarkerSpec], stamp_s: float) -> bytes:
        """visualization_msgs/MarkerArray of ``specs``, every marker stamped ``stamp_s`` in frame_id."""
        key = ('markers', *((s.ns, len(s.points) > 0, len(s.colours) > 0) for s in specs))
        packer, runs = self._cached(key, lambda: self._markers_packer(specs))
        stamp = stamp_parts(stamp_s)
        values: list = []
        for s in specs:
            values += (*stamp, s.id, s.type, *s.position, *s.scale, *s.rgb)
            if len(s.points):
                values.extend(s.points[0])
            if len(s.colours):
                values += (*s.colours[0], 1.0)
        head, parts, at = bytearray(packer.pack(tuple(values))), [], 0
        view = memoryview(head)
        for run, items in zip(runs, _marker_runs(specs)):
            if len(items) > 1:
                count_at, end, as_bytes = run
                struct.pack_into('<I', head, count_at, len(items))
                parts += (view[at:end], as_bytes(items[1:]))
                at = end
        parts.append(view[at:])
        return b''.join(parts)

    def _cached(self, key: object, make: Callable[[], object]):
        """What ``make()`` gives for ``key``, made when not cached (the cache is LRU-bounded)."""
        made = self._layouts.get(key)
        if made is None:
            made = self._layouts[key] = make()
            if len(self._layouts) > LAYOUT_CACHE_SIZE:
                self._layouts.popitem(last=False)
        else:
            self._layouts.move_to_end(key)
        return made

    def _path_packer(self, count: int) -> tuple[Packer, tuple[int, int, np.dtype] | None]:
        """nav_msgs/Path of ``count`` (1 or 2) poses, all in frame_id, and for two: where its count is,
        where its second pose starts and that pose's numpy dtype (a pose appended after it is laid out alike)."""
        frame = {'header.frame_id': self.frame_id}
        layout = message_layout(self._definitions, 'nav_msgs/msg/Path', {**frame, 'poses': [frame] * count})
        poses = [f'poses[{i}].' for i in range(count)]
        packer = layout.packer((*STAMP, *(pose + name for pose in poses for name in POSE_ARGUMENTS)),
                               {pose + name: 0.0 for pose in poses
                                for name in ('pose.position.z', 'pose.orientation.x', 'pose.orientation.y')})
        if count == 1:
            return packer, None
        first = layout.offsets[f'poses[1].{STAMP[0]}']
        if (first - PAYLOAD) % 8 or (layout.size - PAYLOAD) % 8 or layout.names[-1].split('.')[0] != 'poses[1]':
            raise LayoutError('nav_msgs/msg/Path: a pose is not 8-byte aligned or not last: poses cannot be appended')
        element = np.dtype({'names': list(POSE_ARGUMENTS),
                            'formats': ['<' + layout.codes['poses[1].' + name] for name in POSE_ARGUMENTS],
                            'offsets': [layout.offsets['poses[1].' + name] - first for name in POSE_ARGUMENTS],
                            'itemsize': layout.size - first})
        return packer, (layout.offsets['len(poses)'], first, element)

    def _summary_packer(self) -> Packer:
        """std_msgs/Float64MultiArray with one dimension per lookahead.FIELDS."""
        layout = message_layout(self._definitions, 'std_msgs/msg/Float64MultiArray',
                                {'layout.dim': [{'label': name} for name in FIELDS], 'data': len(FIELDS)})
        dims = {f'layout.dim[{i}].{name}': 1 for i in range(len(FIELDS)) for name in ('size', 'stride')}
        return layout.packer(['data'], {**dims, 'layout.data_offset': 0})

    def _markers_packer(self, specs: Sequence[MarkerSpec]) -> tuple[Packer, list]:
        """visualization_msgs/MarkerArray of markers shaped as ``specs`` (ns, whether they have points and
        colours: one of each) and per marker run (``_marker_runs``) where its count is, where it ends and
        how further items are written there (their sizes multiples of 8: what follows keeps its alignment)."""
        layout = message_layout(self._definitions, 'visualization_msgs/msg/MarkerArray', {'markers': [
            {'header.frame_id': self.frame_id, 'ns': s.ns, 'points': min(len(s.points), 1),
             'colors': min(len(s.colours), 1)} for s in specs]})
        arguments: list[str] = []
        constants: dict[str, object] = {}
        runs = []
        for i, spec in enumerate(specs):
            marker = f'markers[{i}].'
            arguments += (marker + name for name in MARKER_ARGUMENTS)
            for field, leaf, as_bytes, items in (('points', 'points[:].(x,y,z)', _points_bytes, spec.points),
                                                 ('colors', 'colors[:].(r,g,b,a)', _colours_bytes, spec.colours)):
                if len(items):
                    arguments.append(marker + leaf)
                    code = layout.codes[marker + leaf]
                    if struct.calcsize('<' + code) % 8 or struct.calcsize('<' + code) != len(as_bytes(items[:1])):
                        raise LayoutError(f'visualization_msgs/msg/MarkerArray: {marker}{field}: an element of '
                                          f'{code} cannot be appended')
                    runs.append((layout.offsets[f'len({marker}{field})'],
                                 layout.offsets[marker + leaf] + struct.calcsize('<' + code), as_bytes))
                else:
                    runs.append(None)
            constants.update((marker + name, value) for name, value in MARKER_CONSTANTS.items())
        return layout.packer(arguments, constants), runs


def _marker_runs(specs: Sequence[MarkerSpec]) -> list:
    """Each marker's points and colours, in the order of ``_markers_packer``'s runs."""
    return [items for s in specs for items in (s.points, s.colours)]


def _points_bytes(points) -> bytes:
    """geometry_msgs/Point elements (x, y, z float64) of ``points`` (an array, or tuples of 3 floats)."""
    if isinstance(points, np.ndarray):
        return points.astype('<f8', copy=False).tobytes()
    return struct.pack(f'<{3 * len(points)}d', *itertools.chain.from_iterable(points))


def _colours_bytes(colours) -> bytes:
    """std_msgs/ColorRGBA elements (r, g, b float32, alpha 1) of RGB ``colours``."""
    rgba = np.empty((len(colours), 4), '<f4')
    rgba[:, 3] = 1.0
    rgba[:, :3] = colours
    return rgba.tobytes()


def marker_specs(state: np.ndarray, wrenches: Sequence[float], prediction: Prediction,
                 params: WalkerParams) -> list[MarkerSpec]:
    """The walker and its look-ahead for RViz/Foxglove, in odom: the footprint (rear axle, frame to the
    swivel, caster arm at its swivel angle), a sphere per wheel contact coloured by its contact mode,
    the handle forces (``wrenches``: left 0:3, right 6:9, frame 1, N) as arrows at the load cells, the
    normal forces as vertical arrows at the wheels, the predicted path coloured by contact mode and the
    stop path with its end; FORCE_SCALE m per N. Raises NonFiniteOutputError."""
    require_finite('marker state', state[Q:NORMAL + 3])
    forces = np.asarray(require_finite('handle wrenches', wrenches), np.float64).tolist()
    hold = _plane_points('predicted path markers', prediction.hold_poses)
    release = _plane_points('stop path markers', prediction.release_poses)
    x_w, y_w, theta_w, theta_c = state[Q:Q + 4].tolist()
    normal = state[NORMAL:NORMAL + 3].tolist()
    pose = (x_w, y_w, math.sin(theta_w), math.cos(theta_w))
    outline = footprint(params.L, params.x_c, params.y_c, params.L_c, math.sin(theta_c), math.cos(theta_c))
    *contacts, hinge = (_point(pose, *point) for point in outline)      # contacts: N1 caster, N2 left, N3 right
    bits = slip_mode_bits(state)
    force = MARKER_COLOURS['force']
    specs = [MarkerSpec('footprint', 0, Marker.LINE_LIST, (0.0, 0.0, 0.0), _line(0.02), force,
                        (contacts[1], contacts[2], contacts[1], hinge, contacts[2], hinge, hinge, contacts[0]))]
    for i, contact in enumerate(contacts):
        sliding = bits & (CASTER_SLIDING_BIT if i == 0 else REAR_SLIDING_BIT)
        colour = MARKER_COLOURS['lifted' if normal[i] <= 0.0 else ('caster' if i == 0 else 'rear')
                                if sliding else 'rolling']
        specs.append(MarkerSpec('wheels', i, Marker.SPHERE, contact, _line(0.08), colour))
        top = (contact[0], contact[1], FORCE_SCALE * max(normal[i], 0.0))
        specs.append(MarkerSpec('normal_forces', i, Marker.ARROW, (0.0, 0.0, 0.0), _arrow(0.02), colour,
                                (contact, top)))
    for i, (sign, at) in enumerate(((-1.0, LEFT), (1.0, RIGHT))):
        cell = _point(pose, sign * params.x_lc, params.y_lc, params.h)
        fx, fy, fz = forces[at:at + 3]
        tip = _point(pose, sign * params.x_lc + FORCE_SCALE * fx, params.y_lc + FORCE_SCALE * fy,
                     params.h + FORCE_SCALE * fz)
        specs.append(MarkerSpec('handle_forces', i, Marker.ARROW, (0.0, 0.0, 0.0), _arrow(0.02), force, (cell, tip)))
    modes = _MODE_COLOURS.take(prediction.hold_poses[:, POSE_MODE].astype(np.intp) & STATE_BITS, axis=0)
    stop = MARKER_COLOURS['stop']
    specs += [MarkerSpec('predicted_path', 0, Marker.LINE_STRIP, (0.0, 0.0, 0.0), _line(0.03),
                         MARKER_COLOURS['rolling'], hold, modes),
              MarkerSpec('stop_path', 0, Marker.LINE_STRIP, (0.0, 0.0, 0.0), _line(0.02), stop, release),
              MarkerSpec('stop_path', 1, Marker.SPHERE, tuple(release[-1].tolist()), _line(0.1), stop)]
    return specs


_MODE_COLOURS = np.array([MARKER_COLOURS[mode_name(bits)] for bits in range(STATE_BITS + 1)])
"""RGB by the bits of a state's slip mode (``contacts.slip_mode_bits``)."""


def _plane_points(what: str, poses: np.ndarray) -> np.ndarray:
    """(x, y, 0) rows (m, odom) of rows of POSE_* columns; NonFiniteOutputError naming ``what`` on NaN/Inf."""
    points = np.zeros((len(poses), 3))
    points[:, :2] = poses[:, POSE_X:POSE_Y + 1]
    return require_finite(what, points)


def _point(pose: tuple[float, float, float, float], a: float, b: float, z: float = 0.0) -> tuple[float, float, float]:
    """The frame-1 point (a, b, z) (m) in odom of a walker at ``pose`` (x_w, y_w m, sin θ_w, cos θ_w; Python
    floats: numba calls ``frames.odom_point`` fastest with those)."""
    x, y = odom_point(*pose, a, b)
    return float(x), float(y), float(z)


def _line(width: float) -> tuple[float, float, float]:
    """Scale of a line, list or sphere marker: ``width`` m line width (spheres: diameter)."""
    return width, width, width


def _arrow(width: float) -> tuple[float, float, float]:
    """Scale of an arrow given by two points: shaft diameter ``width``, head diameter, head length (m)."""
    return width, 2.0 * width, 3.0 * width
