"""Frame 1 of the model versus REP 103/105, and the load cells' axes (the one place that maps between them).

Frame 1: x along the rear axle to the right, y forward, z up; global frame 0 with the same axes at
θ_w = 0. REP 103 base_link: x forward, y left, z up. Hence odom (x, y, yaw) = (y_w, −x_w, θ_w): at
θ_w the walker's forward axis (−sin θ_w, cos θ_w) in frame 0 is (cos θ_w, sin θ_w) in odom, so yaw
is θ_w itself, counter-clockwise positive.
"""
from __future__ import annotations

import math

from .contacts import slip_mode_bits
from .jit import kernel
from .layout import FORCES, NORMAL, Q, QD, THETA_C

TICK_VALUES = ('x', 'y', 'yaw', 'qz', 'qw', 'v_forward', 'v_left', 'yaw_rate', 'theta_c', 'theta_c_rate',
               'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'slip_mode')
"""What ``tick_values`` returns, in order (m, rad, quaternion z/w, m/s, rad/s, rad, rad/s, N, N, byte); the
normal and constraint forces under the names of the CSV columns."""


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
    return y_w, -x_w, th_w, v_forward, -v_right, thd


@kernel
def tick_values(packed) -> tuple:
    """The published numbers of a packed state, as named by TICK_VALUES (odom/base_link, REP 105)."""
    x, y, yaw, v_forward, v_left, yaw_rate = odometry_from_state(packed[Q:Q + 4], packed[QD:QD + 4])
    return (x, y, yaw, math.sin(yaw / 2.0), math.cos(yaw / 2.0), v_forward, v_left, yaw_rate,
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
