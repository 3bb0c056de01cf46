"""The one geometry of the walker (model/frames.py): its point kernels give, elementwise on arrays (the plots),
what they give on scalars (the markers, the model), and the frame maps invert each other."""
from __future__ import annotations

import math

import numpy as np

from walker_dynamics.interface.lookahead_messages import _point
from walker_dynamics.model import WalkerParams
from walker_dynamics.model.frames import (
    caster_contact, footprint, frame0_from_odom, odom_from_frame0, odom_point, odometry_from_state, yaw_quaternion)
from walker_dynamics.tools.offline.plots import _outline, _to_odom

from ros_fixtures import REPO

PARAMS = WalkerParams.from_yaml(REPO / 'config' / 'walker.yaml')
RNG = np.random.default_rng(19)
POSES = {'x_w': RNG.uniform(-3.0, 3.0, 40), 'y_w': RNG.uniform(-3.0, 3.0, 40),
         'theta_w': RNG.uniform(-7.0, 7.0, 40), 'theta_c': RNG.uniform(-7.0, 7.0, 40)}


def test_the_point_kernels_on_arrays_equal_them_on_scalars_bit_for_bit():
    theta_c, theta_w = POSES['theta_c'], POSES['theta_w']
    outline = footprint(PARAMS.L, PARAMS.x_c, PARAMS.y_c, PARAMS.L_c, np.sin(theta_c), np.cos(theta_c))
    for k in range(len(theta_c)):
        scalar = footprint(PARAMS.L, PARAMS.x_c, PARAMS.y_c, PARAMS.L_c, math.sin(theta_c[k]), math.cos(theta_c[k]))
        for (xs, ys), (x, y) in zip(outline, scalar):
            assert (np.broadcast_to(xs, theta_c.shape)[k], np.broadcast_to(ys, theta_c.shape)[k]) == (x, y)
    a, b = RNG.uniform(-1.0, 1.0, 40), RNG.uniform(-1.0, 1.0, 40)
    xs, ys = odom_point(POSES['x_w'], POSES['y_w'], np.sin(theta_w), np.cos(theta_w), a, b)
    for k in range(len(a)):
        assert (xs[k], ys[k]) == odom_point(POSES['x_w'][k], POSES['y_w'][k], math.sin(theta_w[k]),
                                            math.cos(theta_w[k]), a[k], b[k])


def test_the_markers_and_the_plots_draw_the_same_walker():
    """The footprint points of the RViz markers (scalars, one state) and of the plots (columns) agree."""
    outline = _outline(POSES, PARAMS)
    for k in range(len(POSES['x_w'])):
        x_w, y_w, theta_w, theta_c = (float(POSES[name][k]) for name in ('x_w', 'y_w', 'theta_w', 'theta_c'))
        scalar = footprint(PARAMS.L, PARAMS.x_c, PARAMS.y_c, PARAMS.L_c, math.sin(theta_c), math.cos(theta_c))
        for point, (a, b) in zip(outline, scalar):
            xs, ys = _to_odom(POSES, point)
            assert _point((x_w, y_w, math.sin(theta_w), math.cos(theta_w)), a, b) == (xs[k], ys[k], 0.0)


def test_a_trailing_caster_touches_the_ground_behind_its_hinge_and_a_turned_one_beside_it():
    x, y = caster_contact(0.1, 0.5, 0.05, math.sin(math.pi), math.cos(math.pi))
    assert y == 0.45 and abs(x - 0.1) < 1e-16
    x, y = caster_contact(0.1, 0.5, 0.05, 1.0, 0.0)          # θ_c = π/2: the wheel to the right of the hinge
    assert (x, y) == (0.15000000000000002, 0.5)


def test_frame0_and_odom_map_into_each_other_as_the_odometry_does():
    for x0, y0, theta in zip(POSES['x_w'], POSES['y_w'], POSES['theta_w']):
        x, y = odom_from_frame0(x0, y0)
        assert frame0_from_odom(x, y) == (x0, y0)
        assert odometry_from_state((x0, y0, theta, 0.0), (0.0, 0.0, 0.0, 0.0))[0:2] == (x, y)
        assert (x, y) == (y0, -x0)                          # REP 103: odom x along frame-0 y, odom y = −x0
        qz, qw = yaw_quaternion(theta)
        yaw = 2.0 * math.atan2(qz, qw)
        assert math.isclose(qz * qz + qw * qw, 1.0) and math.isclose(math.cos(yaw), math.cos(theta), abs_tol=1e-12)
        assert math.isclose(math.sin(yaw), math.sin(theta), abs_tol=1e-12)
