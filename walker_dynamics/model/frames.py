"""The geometry of the walker: frame 1 of the model versus REP 103/105, the load cells' axes, and the
points of the walker (the one place that maps between them).

Frame 1: x along the rear axle to the right, y forward, z up; global frame 0 with the same axes at
θ_w = 0. REP 103 base_link: x forward, y left, z up. Hence odom (x, y, yaw) = (y_w, −x_w, θ_w): at
θ_w the walker's forward axis (−sin θ_w, cos θ_w) in frame 0 is (cos θ_w, sin θ_w) in odom, so yaw
is θ_w itself, counter-clockwise positive.

The point kernels take sines and cosines, not angles, and use only + and ·: the same kernels work on
scalars and, called from Python, elementwise on numpy arrays (the plots' columns).
"""
from __future__ import annotations

import math

from walker_dynamics.kernels.jit import kernel

from .contacts import slip_mode_bits
from .layout import FORCES, NORMAL, Q, QD, THETA_C

TICK_VALUES = ('x', 'y', 'yaw', 'qz', 'qw', 'v_forward', 'v_left', 'yaw_rate', 'theta_c', 'theta_c_rate',
               'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'slip_mode')
"""What ``tick_values`` returns, in order (m, rad, quaternion z/w, m/s, rad/s, rad, rad/s, N, N, byte); the
normal and constraint forces under the names of the CSV columns."""


@kernel
def odom_from_frame0(x0: float, y0: float) -> tuple:
    """odom (x, y) of the frame-0 point (x0, y0), m."""
    return y0, -x0


@kernel
def frame0_from_odom(x: float, y: float) -> tuple:
    """frame-0 (x0, y0) of the odom point (x, y), m (the inverse of ``odom_from_frame0``)."""
    return -y, x


@kernel
def odom_point(x_w, y_w, sin_w, cos_w, a, b) -> tuple:
    """odom (x, y) of the frame-1 point (a, b) (m) of a walker at (x_w, y_w) m, heading θ_w (its sine and
    cosine)."""
    return odom_from_frame0(x_w + cos_w * a - sin_w * b, y_w + sin_w * a + cos_w * b)


@kernel
def caster_contact(x_c, y_c, L_c, sin_c, cos_c) -> tuple:
    """frame-1 (x, y) of the caster wheel's contact, m: the swivel hinge (x_c, y_c) + L_c·(sin θ_c, cos θ_c)
    (θ_c = π trails behind the hinge)."""
    return x_c + L_c * sin_c, y_c + L_c * cos_c


@kernel
def footprint(L, x_c, y_c, L_c, sin_c, cos_c) -> tuple:
    """The walker's outline in frame 1, m: (caster contact, left rear wheel, right rear wheel, swivel hinge),
    each (x, y); the rear axle joins the wheels, the frame joins them to the hinge, the caster arm the
    hinge to the contact."""
    half = L / 2.0
    return caster_contact(x_c, y_c, L_c, sin_c, cos_c), (-half, 0.0), (half, 0.0), (x_c, y_c)


@kernel
def yaw_quaternion(yaw: float) -> tuple:
    """(z, w) of the unit quaternion of a rotation by ``yaw`` rad about z."""
    return math.sin(yaw / 2.0), math.cos(yaw / 2.0)


@kernel
def odometry_from_state(q, qd) -> tuple:
    """(x, y, yaw, v_forward, v_left, yaw_rate) of base_link (rear-axle midpoint) in odom.

    Pose in m and rad in the odom frame; twist in base_link axes, m/s and rad/s (REP 105).
    """
    x_w, y_w, th_w = q[0], q[1], q[2]
    xd, yd, thd = qd[0], qd[1], qd[2]
    s, c = math.sin(th_w), math.cos(th_w)
    v_forward = -s * xd + c * yd      # along frame-1 +y
    v_right = c * xd + s * yd         # along frame-1 +x (lateral slip of the rear axle)
    x, y = odom_from_frame0(x_w, y_w)
    return x, y, th_w, v_forward, -v_right, thd


@kernel
def tick_values(packed) -> tuple:
    """The published numbers of a packed state, as named by TICK_VALUES (odom/base_link, REP 105)."""
    x, y, yaw, v_forward, v_left, yaw_rate = odometry_from_state(packed[Q:Q + 4], packed[QD:QD + 4])
    qz, qw = yaw_quaternion(yaw)
    return (x, y, yaw, qz, qw, v_forward, v_left, yaw_rate,
            packed[Q + THETA_C], packed[QD + THETA_C], packed[NORMAL], packed[NORMAL + 1], packed[NORMAL + 2],
            packed[FORCES], packed[FORCES + 1], float(slip_mode_bits(packed)))


@kernel
def rotate_into(rotation, offset: int, wrench, out, at: int) -> None:
    """out[at:at+6] = R·force, R·torque: a load-cell wrench (Fx, Fy, Fz, Tx, Ty, Tz) into frame-1 axes.

    R = rotation[offset:offset+9], row-major 3×3, its columns the load-cell axes in frame 1. The sums
    start from 0 (as ``sum()`` does), so the identity gives exactly the input with −0.0 → 0.0.
    """
    for part in range(2):
        for i in range(3):
            total = 0.0
            for j in range(3):
                total += rotation[offset + 3 * i + j] * wrench[3 * part + j]
            out[at + 3 * part + i] = total
