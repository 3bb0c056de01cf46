"""Frame 1 of the model versus REP 103/105 (the one place that maps between them).

Frame 1: x along the rear axle to the right, y forward, z up; global frame 0 with the same axes at
θ_w = 0. REP 103 base_link: x forward, y left, z up. Hence odom (x, y, yaw) = (y_w, −x_w, θ_w): at
θ_w the walker's forward axis (−sin θ_w, cos θ_w) in frame 0 is (cos θ_w, sin θ_w) in odom, so yaw
is θ_w itself, counter-clockwise positive.
"""
from __future__ import annotations

import math
from typing import Sequence


def odometry_from_state(q: Sequence[float], qd: Sequence[float]) -> tuple[float, float, float, float, float, float]:
    """(x, y, yaw, v_forward, v_left, yaw_rate) of base_link (rear-axle midpoint) in odom.

    Pose in m and rad in the odom frame; twist in base_link axes, m/s and rad/s (REP 105).
    """
    x_w, y_w, th_w = float(q[0]), float(q[1]), float(q[2])
    xd, yd, thd = float(qd[0]), float(qd[1]), float(qd[2])
    s, c = math.sin(th_w), math.cos(th_w)
    v_forward = -s * xd + c * yd      # along frame-1 +y
    v_right = c * xd + s * yd         # along frame-1 +x (lateral slip of the rear axle)
    return y_w, -x_w, th_w, v_forward, -v_right, thd


def wrench_to_frame1(rotation: Sequence[Sequence[float]], wrench: Sequence[float]) -> list[float]:
    """Rotate a load-cell wrench (Fx, Fy, Fz, Tx, Ty, Tz) from its own axes into frame-1 axes.

    ``rotation`` is the 3×3 matrix whose columns are the load-cell axes expressed in frame 1.
    """
    force = [sum(rotation[i][j] * wrench[j] for j in range(3)) for i in range(3)]
    torque = [sum(rotation[i][j] * wrench[3 + j] for j in range(3)) for i in range(3)]
    return force + torque
