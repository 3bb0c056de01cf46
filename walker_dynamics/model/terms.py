"""The terms of the equations of motion, M(q) q̈ + C(q, q̇) = Q + Σ a_iᵀ f_i, in plain floats.

Derived from first principles (positions of the two centres of mass, the contact points and the
load cells as functions of q = [x_w, y_w, θ_w, θ_c]) and checked against a sympy Lagrangian in the
tests; they agree with the paper's eqs. 16 (M), 17 (C), 44/45 (A) and 47 (Q). Everything here is
float arithmetic on tuples, compiled by numba (``jit.kernel``): the hot path of the integrator.

Geometry (frame 1, docs/model.md): body-2 axes are frame-1 axes rotated by π/2 − θ_c; the caster
wheel contact sits at hinge + L_c·(sin θ_c, cos θ_c) (``frames.caster_contact``), so θ_c = π trails
behind the hinge.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from walker_dynamics.kernels.jit import kernel

from .frames import caster_contact
from .linalg import dot4
from .params import WalkerParams


class Terms(NamedTuple):
    """Velocity-level terms at one state; rows are indexed by ``contacts.Contact``."""

    mass: tuple[tuple[float, ...], ...]
    """M(q), 4×4, kg / kg·m / kg·m²."""
    coupling: tuple[float, ...]
    """C(q, q̇), 4, the velocity-product (centripetal/Coriolis) terms, N / N·m."""
    rows: tuple[tuple[float, ...], ...]
    """a_i(q), 5×4: slip velocity of contact i is a_i·q̇ (m/s)."""
    rows_dot_qd: tuple[float, ...]
    """ȧ_i·q̇, 5, m/s²: the velocity-product part of the contacts' slip acceleration."""
    kinematics: tuple
    """``com_kinematics`` at the same (q, q̇): its sines and cosines serve ``loads_at`` and the load transfer."""


class Loads(NamedTuple):
    """What the hands do: generalized handle forces and the quasi-static normal forces."""

    handle: tuple[float, float, float, float]
    """generalized force of both handle wrenches, N / N / N·m / N·m."""
    normal: tuple[float, float, float]
    """(N1 caster, N2 left rear, N3 right rear), N; negative = that wheel would lift."""


class Constants(NamedTuple):
    """The parameters the kernels use, by name (a compiled kernel reads them as a struct of floats)."""

    m1: float
    m2: float
    u1: float
    v1: float
    u2: float
    v2: float
    x_c: float
    y_c: float
    L_c: float
    I1: float
    I2: float
    L: float
    x_lc: float
    y_lc: float
    h: float
    g: float
    mu: float
    mu_n: float
    k: float
    breakaway_margin: float
    stick_velocity: float
    regularization: float
    z1: float
    z2: float

    @classmethod
    def of(cls, p: WalkerParams) -> 'Constants':
        """The constants of validated parameters ``p``."""
        return cls(*(float(getattr(p, name)) for name in cls._fields))

    @classmethod
    def array(cls, p: WalkerParams) -> np.ndarray:
        """The constants of ``p`` as the float64 array that the compiled entry points take."""
        return np.array(cls.of(p), dtype=np.float64)


@kernel
def constants(p) -> Constants:
    """Constants from their array (``Constants.array``)."""
    return Constants(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12],
                     p[13], p[14], p[15], p[16], p[17], p[18], p[19], p[20], p[21], p[22], p[23])


@kernel
def com_kinematics(c: Constants, q: Sequence[float], qd: Sequence[float]) -> tuple:
    """The kinematics of the two centres of mass at (q, q̇), global axes: sin/cos of θ_w, θ_c and
    θ_c − θ_w; ∂(COM 1)/∂θ_w (g1); ∂(COM 2)/∂θ_w (j2, hinge plus caster-COM part) and −∂(COM 2)/∂θ_c (e);
    the velocity-product accelerations J̇·q̇ of COM 1 (a1) and COM 2 (b2)."""
    _, _, th_w, th_c = q
    _, _, thd_w, thd_c = qd
    sw, cw = math.sin(th_w), math.cos(th_w)
    sc, cc = math.sin(th_c), math.cos(th_c)
    sd = sc * cw - cc * sw          # sin(θ_c − θ_w)
    cd = cc * cw + sc * sw          # cos(θ_c − θ_w)
    u1, v1, u2, v2, xc, yc = c.u1, c.v1, c.u2, c.v2, c.x_c, c.y_c
    g1x, g1y = -u1 * sw - v1 * cw, u1 * cw - v1 * sw
    hx, hy = -xc * sw - yc * cw, xc * cw - yc * sw
    ex, ey = -u2 * cd - v2 * sd, u2 * sd - v2 * cd
    w2 = thd_w * thd_w
    rel_w = thd_w - thd_c
    a2 = rel_w * rel_w
    a1x, a1y = -w2 * (u1 * cw - v1 * sw), -w2 * (u1 * sw + v1 * cw)
    b2x = -w2 * (xc * cw - yc * sw) - a2 * (u2 * sd - v2 * cd)
    b2y = -w2 * (xc * sw + yc * cw) - a2 * (u2 * cd + v2 * sd)
    return sw, cw, sc, cc, sd, cd, g1x, g1y, hx + ex, hy + ey, ex, ey, a1x, a1y, b2x, b2y


@kernel
def equations(c: Constants, q: Sequence[float], qd: Sequence[float]) -> Terms:
    """M, C and the contact rows at (q, q̇)."""
    xd, yd, thd_w, thd_c = qd
    sw, cw, sc, cc, sd, cd, g1x, g1y, j2x, j2y, ex, ey, a1x, a1y, b2x, b2y = com_kinematics(c, q, qd)
    m1, m2, u2, v2, xc, yc, lc = c.m1, c.m2, c.u2, c.v2, c.x_c, c.y_c, c.L_c
    inertia1, inertia2, track = c.I1, c.I2, c.L
    i2_com = inertia2 - m2 * (u2 * u2 + v2 * v2)

    m = m1 + m2
    m13 = m1 * g1x + m2 * j2x
    m23 = m1 * g1y + m2 * j2y
    m14 = -m2 * ex
    m24 = -m2 * ey
    m33 = inertia1 + m2 * (j2x * j2x + j2y * j2y) + i2_com
    m34 = -m2 * (j2x * ex + j2y * ey) - i2_com
    m44 = m2 * (ex * ex + ey * ey) + i2_com
    mass = ((m, 0.0, m13, m14), (0.0, m, m23, m24), (m13, m23, m33, m34), (m14, m24, m34, m44))

    # C = Σ m Jᵀ (J̇ q̇): the centripetal accelerations (a1, b2) of the two centres of mass.
    coupling = (m1 * a1x + m2 * b2x,
                m1 * a1y + m2 * b2y,
                m1 * (g1x * a1x + g1y * a1y) + m2 * (j2x * b2x + j2y * b2y),
                -m2 * (ex * b2x + ey * b2y))

    arm = xc * sc + yc * cc + lc     # moment arm of the caster's lateral force about the origin
    roll_arm = xc * cc - yc * sc
    half = 0.5 * track
    rows = ((cw, sw, 0.0, 0.0),
            (-cd, sd, arm, -lc),
            (sd, cd, roll_arm, 0.0),
            (-sw, cw, -half, 0.0),
            (-sw, cw, half, 0.0))
    rel = thd_c - thd_w
    rear_dot = -thd_w * (cw * xd + sw * yd)
    rows_dot_qd = (thd_w * (-sw * xd + cw * yd),
                   rel * (sd * xd + cd * yd) + roll_arm * thd_c * thd_w,
                   rel * (cd * xd - sd * yd) - (xc * sc + yc * cc) * thd_c * thd_w,
                   rear_dot,
                   rear_dot)
    return Terms(mass, coupling, rows, rows_dot_qd, (sw, cw, sc, cc, sd, cd, g1x, g1y, j2x, j2y, ex, ey,
                                                     a1x, a1y, b2x, b2y))


@kernel
def loads(c: Constants, q: Sequence[float], left: Sequence[float], right: Sequence[float]) -> Loads:
    """Generalized handle forces and normal forces for the two handle wrenches (frame-1 axes)."""
    th_w, th_c = q[2], q[3]
    return loads_at(c, (math.sin(th_w), math.cos(th_w), math.sin(th_c), math.cos(th_c)), left, right)


@kernel
def loads_at(c: Constants, kinematics: tuple, left: Sequence[float], right: Sequence[float]) -> Loads:
    """``loads`` with sin, cos of θ_w and θ_c given (the first four of ``com_kinematics``)."""
    sw, cw, sc, cc = kinematics[0], kinematics[1], kinematics[2], kinematics[3]
    m1, m2, u1, v1, u2, v2, xc, yc, lc = c.m1, c.m2, c.u1, c.v1, c.u2, c.v2, c.x_c, c.y_c, c.L_c
    track, xl, yl, h, g = c.L, c.x_lc, c.y_lc, c.h, c.g
    fx1, fy1, fz1, tx1, ty1, tz1 = left
    fx2, fy2, fz2, tx2, ty2, tz2 = right
    fx, fy = fx1 + fx2, fy1 + fy2
    handle = (cw * fx - sw * fy,
              sw * fx + cw * fy,
              -yl * fx + xl * (fy2 - fy1) + tz1 + tz2,
              0.0)

    # Quasi-static vertical balance (eq. 31, exact caster-contact geometry and caster COM):
    # weight·(COM x, y) = g·(m1·(u1, v1) + m2·(caster COM)), caster contact at (x_p, y_p).
    gx = g * (m1 * u1 + m2 * (xc + u2 * sc - v2 * cc))
    gy = g * (m1 * v1 + m2 * (yc + u2 * cc + v2 * sc))
    x_p, y_p = caster_contact(xc, yc, lc, sc, cc)
    moment_x = yl * (fz1 + fz2) - h * fy + tx1 + tx2            # about the rear axle (frame-1 x)
    moment_y = h * fx + xl * (fz1 - fz2) + ty1 + ty2            # about frame-1 y through the origin
    n1 = (gy - moment_x) / y_p
    rear_sum = (m1 + m2) * g - fz1 - fz2 - n1
    rear_diff = (2.0 / track) * (x_p * n1 - moment_y - gx)      # N2 − N3
    return Loads(handle, (n1, 0.5 * (rear_sum + rear_diff), 0.5 * (rear_sum - rear_diff)))


@kernel
def load_transfer(c: Constants, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float],
                  normal: tuple[float, float, float]) -> tuple[float, float, float]:
    """The normal forces ``normal`` (quasi-static, from ``loads``) with the d'Alembert forces −m_i·a_Gi of
    both bodies added at their heights z1, z2 (N): the same vertical-force and tipping-moment balances
    as ``loads`` (eq. 31), a_Gi the accelerations of the centres of mass at (q, q̇, q̈), in frame-1 axes.

    Horizontal forces change no vertical balance: N1 + N2 + N3 stays. A forward acceleration takes
    load off the caster onto the rear wheels, a turn moves it to the outer rear wheel.
    """
    return transferred(c, com_kinematics(c, q, qd), qdd, normal)


@kernel
def transferred(c: Constants, kinematics: tuple, qdd: Sequence[float],
                normal: tuple[float, float, float]) -> tuple[float, float, float]:
    """``load_transfer`` with ``kinematics = com_kinematics(c, q, q̇)`` given."""
    kx, ky, k0x, k0y = inertia_moments(c, kinematics)
    ux, uy = transfer_columns(c, kinematics)
    mx, my = dot4(kx, qdd) + k0x, dot4(ky, qdd) + k0y
    return (normal[0] + ux[0] * mx + uy[0] * my, normal[1] + ux[1] * mx + uy[1] * my,
            normal[2] + ux[2] * mx + uy[2] * my)


@kernel
def inertia_moments(c: Constants, kinematics: tuple) -> tuple:
    """(kx, ky, k0x, k0y): the moments of the d'Alembert forces −m_i·a_Gi at heights z_i about the rear
    axle (frame-1 x) and about frame-1 y through the origin are kx·q̈ + k0x and ky·q̈ + k0y, N·m.

    a_Gi = J_i·q̈ + J̇_i·q̇ (the Jacobians of ``equations``), so both are affine in q̈: kx, ky are 4-vectors,
    k0x, k0y the velocity-product parts (the centripetal accelerations of ``com_kinematics``)."""
    sw, cw, _, _, _, _, g1x, g1y, j2x, j2y, ex, ey, c1x, c1y, c2x, c2y = kinematics
    w1, w2 = c.z1 * c.m1, c.z2 * c.m2
    w = w1 + w2
    # moment_x = Σ w_i·(forward component of a_Gi), moment_y = −Σ w_i·(axle component of a_Gi)
    kx = (-sw * w, cw * w, w1 * (cw * g1y - sw * g1x) + w2 * (cw * j2y - sw * j2x), w2 * (sw * ex - cw * ey))
    ky = (-cw * w, -sw * w, -(w1 * (cw * g1x + sw * g1y) + w2 * (cw * j2x + sw * j2y)), w2 * (cw * ex + sw * ey))
    k0x = w1 * (cw * c1y - sw * c1x) + w2 * (cw * c2y - sw * c2x)
    k0y = -(w1 * (cw * c1x + sw * c1y) + w2 * (cw * c2x + sw * c2y))
    return kx, ky, k0x, k0y


@kernel
def transfer_columns(c: Constants, kinematics: tuple) -> tuple:
    """(ux, uy): the change of (N1, N2, N3) per N·m of the inertial moments about the rear axle (moment_x)
    and about frame-1 y (moment_y) of ``inertia_moments``, 1/m. N1 carries moment_x over the caster
    contact's arm y_p; N2 − N3 the rest about frame-1 y (the balances of ``loads``); N1 + N2 + N3 stays."""
    sc, cc = kinematics[2], kinematics[3]
    x_p, y_p = caster_contact(c.x_c, c.y_c, c.L_c, sc, cc)
    dn1 = -1.0 / y_p
    across = 1.0 / c.L                      # half of 2/L: N2 and N3 each take half of the change of N2 − N3
    return ((dn1, -0.5 * dn1 + across * x_p * dn1, -0.5 * dn1 - across * x_p * dn1), (0.0, -across, across))
