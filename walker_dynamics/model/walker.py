"""The walker model: equations of motion, contact modes and a fixed-step integrator.

Equations (NOTES.md, KKT form):  M(q)·q̈ + C(q, q̇) = Q(q, q̇, wrenches) + Σ_i a_iᵀ·f_i, where the
sum runs over the five ground contacts of ``contacts.Contact``. A sticking contact adds the equation
a_i·q̈ = −ȧ_i·q̇ and its force f_i is a multiplier (λ1, λ2 for the lateral ones); a slipping contact
has the known force f_i = ±limit_i. Solving [q̈, f] together avoids the document's division by
cos θ_w (erratum 3) and covers its four cases of section 6 with one code path.

``step`` integrates one fixed time step: it settles the contact configuration at the start of the step
(stick candidates from zero crossings of the slip velocity, break-away when a sticking force exceeds
(1 + breakaway_margin)·limit), integrates a third-order Runge-Kutta step with that configuration
frozen (so no chattering inside a step), and projects q̇ onto the sticking constraints at the end (constraint
stabilisation; the constraints are nonholonomic, so positions need no correction).

Why third order: Kutta's RK3 keeps the kinetic energy of the undamped walker to 4e-9 over 60 s at
dt = 5 ms and its position within 1e-7 m of DOP853 after 10 s, far inside the 1e-6 / 1 mm the
tests demand, at three evaluations a step instead of classic RK4's four (RK2 drifts 1e-6).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import contacts, linalg, terms
from .contacts import ALL, Mode
from .params import WalkerParams


class NonFiniteInputError(ValueError):
    """A wrench, state or time step handed to the model holds NaN or Inf (or the wrong length)."""


class NonFiniteStateError(ArithmeticError):
    """Integration produced a non-finite state (an absurd input); the input state is unchanged."""


@dataclass(frozen=True, slots=True)
class WalkerState:
    """A state of the walker and what the ground did to reach it.

    ``lam``, ``contact_forces`` and ``normal_forces`` are those of the step that produced the state
    (evaluated at its start, with its wrenches).
    """

    q: np.ndarray
    """[x_w, y_w, θ_w, θ_c]: rear-axle midpoint in the global frame (m), heading and swivel (rad)."""
    qd: np.ndarray
    """time derivative of q (m/s, m/s, rad/s, rad/s)."""
    mode: Mode
    """which lateral constraints slide."""
    lam: np.ndarray
    """[λ1, λ2], N: lateral ground force on the rear axle along +x1 and on the caster along +y2."""
    normal_forces: np.ndarray
    """[N1 caster, N2 left rear, N3 right rear], N (quasi-static; negative = lifting)."""
    lifted: bool
    """some wheel has N_i <= 0: the three-wheel model does not hold there (friction uses max(N, 0))."""
    sticking: tuple[bool, ...]
    """per ``Contact``: the contact is a constraint (rolls without slip / holds the wheel at rest)."""
    slip_direction: tuple[float, ...]
    """per ``Contact``: sign of the friction force of a slipping contact (+1, −1; 0 = no force)."""
    contact_forces: np.ndarray
    """the five contact forces, N, ordered as ``Contact`` (the first two are ``lam``)."""


LIFTED_BIT = 4
"""bit of the slip-mode byte that says a wheel has lifted (bits 0 and 1 are ``Mode``)."""


def slip_mode_byte(state: WalkerState) -> int:
    """The /walker/slip_mode byte: bit 0 rear axle sliding, bit 1 caster sliding, bit 2 a wheel lifted."""
    return int(state.mode) | (LIFTED_BIT if state.lifted else 0)


class WalkerModel:
    """The constrained planar walker of walker-derivation.txt, corrected as in NOTES.md."""

    def __init__(self, params: WalkerParams):
        params.validate()
        self.params = params
        self._c = terms.Constants.of(params)

    # -- the terms of the equations, as numpy arrays ---------------------------------------------
    def mass_matrix(self, q: Sequence[float]) -> np.ndarray:
        """M(q), 4×4 (eq. 16)."""
        return np.array(terms.terms(self._c, _vec(q, 4, 'q'), (0.0,) * 4).mass)

    def coupling(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """C(q, q̇), 4 (eq. 17): velocity-product terms, N / N·m."""
        return np.array(terms.terms(self._c, _vec(q, 4, 'q'), _vec(qd, 4, 'qd')).coupling)

    def constraint_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """A(q), 2×4: rows = rear-axle and caster lateral no-slip constraints (eqs. 44, 45)."""
        return self.contact_jacobian(q)[:2]

    def contact_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """All five contact rows, 5×4, ordered as ``Contact`` (lateral rows, then rolling rows)."""
        return np.array(terms.terms(self._c, _vec(q, 4, 'q'), (0.0,) * 4).rows)

    def normal_forces(self, q: Sequence[float], wrench_left: Sequence[float],
                      wrench_right: Sequence[float]) -> np.ndarray:
        """(N1, N2, N3), N: caster, left rear, right rear (eq. 31 with errata 1 and 2)."""
        return np.array(self._loads(_vec(q, 4, 'q'), wrench_left, wrench_right).normal)

    def generalized_forces(self, q: Sequence[float], qd: Sequence[float], wrench_left: Sequence[float],
                           wrench_right: Sequence[float]) -> np.ndarray:
        """Q without Aᵀλ (eq. 47): handles + rolling resistance (sign of the rolling speed) + damping."""
        q, qd = _vec(q, 4, 'q'), _vec(qd, 4, 'qd')
        loads = self._loads(q, wrench_left, wrench_right)
        t = terms.terms(self._c, q, qd)
        limit = contacts.limits(self.params.mu, self.params.mu_n, loads.normal)
        forces = [0.0, 0.0] + [-limit[i] * _sign(linalg.dot4(t.rows[i], qd)) for i in contacts.ROLLING]
        return np.array(self._applied(t, loads, qd, (False,) * 5, forces))

    def accelerations(self, q: Sequence[float], qd: Sequence[float], wrench_left: Sequence[float],
                      wrench_right: Sequence[float], mode: Mode = Mode(0)) -> tuple[np.ndarray, np.ndarray]:
        """(q̈, [λ1, λ2]) in the given slip mode (document section 6, solved as one KKT system).

        A lateral contact that ``mode`` marks sliding carries λ = −μ_n·N·sign(slip speed) (erratum 6);
        rolling resistance is −μ·N_i·sign(rolling speed), zero at zero speed. ``step`` refines both
        at zero speed (stiction); this is the smooth right-hand side in between.
        """
        q, qd = _vec(q, 4, 'q'), _vec(qd, 4, 'qd')
        loads = self._loads(q, wrench_left, wrench_right)
        t = terms.terms(self._c, q, qd)
        limit = contacts.limits(self.params.mu, self.params.mu_n, loads.normal)
        mode = Mode(mode)
        sticking = (Mode.REAR_SLIDING not in mode, Mode.CASTER_SLIDING not in mode, False, False, False)
        directions = [-_sign(linalg.dot4(row, qd)) for row in t.rows]
        qdd, forces = self._solve(t, loads, qd, sticking, [limit[i] * directions[i] for i in ALL])
        return np.array(qdd), np.array(forces[:2])

    def kinetic_energy(self, q: Sequence[float], qd: Sequence[float]) -> float:
        """½·q̇ᵀ·M(q)·q̇, J."""
        qd = _vec(qd, 4, 'qd')
        mass = terms.terms(self._c, _vec(q, 4, 'q'), qd).mass
        return 0.5 * sum(qd[i] * linalg.dot4(mass[i], qd) for i in range(4))

    def constraint_residual(self, state: WalkerState) -> float:
        """max |a_i·q̇| over the sticking contacts, m/s (0 when none sticks)."""
        t = terms.terms(self._c, tuple(state.q), tuple(state.qd))
        return max((abs(linalg.dot4(t.rows[i], state.qd)) for i in ALL if state.sticking[i]), default=0.0)

    # -- states and time stepping ----------------------------------------------------------------
    def initial_state(self, x_w: float = 0.0, y_w: float = 0.0, theta_w: float = 0.0,
                      theta_c: float = math.pi, speed: float = 0.0, yaw_rate: float = 0.0) -> WalkerState:
        """A consistent state with no hands on the walker: at rest by default.

        Pose in m and rad; ``speed`` (m/s, forward along frame-1 +y) and ``yaw_rate`` (rad/s) start it
        rolling, with the caster's swivel rate that the rolling constraints (24) and (30) demand.
        Contacts that do not move stick; moving wheels roll against their rolling resistance.
        """
        q = _vec((x_w, y_w, theta_w, theta_c), 4, 'initial pose')
        speed, yaw_rate = _vec((speed, yaw_rate), 2, 'initial speed and yaw rate')
        p, c = self.params, self._c
        sw, cw = math.sin(theta_w), math.cos(theta_w)
        arm = p.x_c * math.sin(theta_c) + p.y_c * math.cos(theta_c) + p.L_c
        qd = (-sw * speed, cw * speed, yaw_rate, (speed * math.sin(theta_c) + yaw_rate * arm) / p.L_c)
        zero = (0.0,) * 6
        loads = terms.loads(c, q, zero, zero)
        limit = contacts.limits(p.mu, p.mu_n, loads.normal)
        t = terms.terms(c, q, qd)
        sticking, directions = self._candidates((False,) * 5, (0.0,) * 5, t, qd, limit)
        _, forces = self._solve(t, loads, qd, sticking, [limit[i] * directions[i] for i in ALL])
        return self._state(q, qd, loads, tuple(sticking), tuple(directions), forces)

    def step(self, state: WalkerState, wrench_left: Sequence[float], wrench_right: Sequence[float],
             dt: float) -> WalkerState:
        """The state ``dt`` seconds later under constant handle wrenches (N, N·m, frame-1 axes)."""
        left = _vec(wrench_left, 6, 'wrench_left')
        right = _vec(wrench_right, 6, 'wrench_right')
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise NonFiniteInputError(f'dt must be a finite number > 0 s, got {dt!r}')
        p, c = self.params, self._c
        q, qd = tuple(float(v) for v in state.q), tuple(float(v) for v in state.qd)
        loads = terms.loads(c, q, left, right)
        limit = contacts.limits(p.mu, p.mu_n, loads.normal)
        t = terms.terms(c, q, qd)
        sticking, directions = self._candidates(state.sticking, state.slip_direction, t, qd, limit)
        if any(s and not before for s, before in zip(sticking, state.sticking)):
            qd = self._project(t, sticking, qd)
            t = terms.terms(c, q, qd)
        if not any(qd) and _spans_all_coordinates([t.rows[i] for i in ALL if sticking[i]]):
            held = self._hold(t, loads, limit, sticking)
            if held is not None:                      # statically held: exactly at rest, no creep
                return self._state(q, qd, loads, tuple(sticking), (0.0,) * 5, held)
        qdd, forces = self._settle(t, loads, qd, limit, sticking, directions)

        def rate(qs: tuple, qds: tuple) -> tuple[tuple, list]:
            stage_loads = terms.loads(c, qs, left, right)
            stage_limit = contacts.limits(p.mu, p.mu_n, stage_loads.normal)
            fixed = [stage_limit[i] * directions[i] for i in _INDICES]
            return qds, self._solve(terms.terms(c, qs, qds), stage_loads, qds, sticking, fixed)[0]

        # Kutta's third-order Runge-Kutta: k1 at the start, k2 at the midpoint, k3 at the end.
        h = 0.5 * dt
        k2q, k2v = rate(tuple(q[i] + h * qd[i] for i in range(4)), tuple(qd[i] + h * qdd[i] for i in range(4)))
        k3q, k3v = rate(tuple(q[i] + dt * (2.0 * k2q[i] - qd[i]) for i in range(4)),
                        tuple(qd[i] + dt * (2.0 * k2v[i] - qdd[i]) for i in range(4)))
        w = dt / 6.0
        q_new = tuple(q[i] + w * (qd[i] + 4.0 * k2q[i] + k3q[i]) for i in range(4))
        qd_new = tuple(qd[i] + w * (qdd[i] + 4.0 * k2v[i] + k3v[i]) for i in range(4))
        if any(sticking):
            qd_new = self._project(terms.terms(c, q_new, qd_new), sticking, qd_new)
        if not math.isfinite(sum(q_new) + sum(qd_new) + sum(forces)):      # NaN and ±Inf propagate
            raise NonFiniteStateError('integration diverged (absurd wrench?); state left unchanged')
        return self._state(q_new, qd_new, loads, tuple(sticking), tuple(directions), forces)

    # -- internals -------------------------------------------------------------------------------
    def _loads(self, q: tuple[float, ...], wrench_left: Sequence[float], wrench_right: Sequence[float]) -> terms.Loads:
        """Handle loads and normal forces for checked wrenches (NonFiniteInputError names a bad one)."""
        return terms.loads(self._c, q, _vec(wrench_left, 6, 'wrench_left'), _vec(wrench_right, 6, 'wrench_right'))

    def _applied(self, t: terms.Terms, loads: terms.Loads, qd: Sequence[float], sticking: Sequence[bool],
                 fixed_forces: Sequence[float]) -> list[float]:
        """Q: handle loads, swivel damping and the known forces of the slipping contacts, N / N·m."""
        rhs = list(loads.handle)
        rhs[3] -= self.params.k * qd[3]
        for i in _INDICES:
            f = fixed_forces[i]
            if not sticking[i] and f != 0.0:
                row = t.rows[i]
                for j in range(4):
                    rhs[j] += f * row[j]
        return rhs

    def _solve(self, t: terms.Terms, loads: terms.Loads, qd: Sequence[float], sticking: Sequence[bool],
               fixed_forces: Sequence[float]) -> tuple[list[float], list[float]]:
        """(q̈, five contact forces) with the sticking contacts as constraints."""
        rhs = self._applied(t, loads, qd, sticking, fixed_forces)
        c = t.coupling
        rhs[0] -= c[0]
        rhs[1] -= c[1]
        rhs[2] -= c[2]
        rhs[3] -= c[3]
        active = [i for i in _INDICES if sticking[i]]
        qdd, multipliers = linalg.constrained_solve(
            linalg.factor4(t.mass), rhs, [t.rows[i] for i in active],
            [-t.rows_dot_qd[i] for i in active], self.params.regularization)
        forces = [0.0 if sticking[i] else fixed_forces[i] for i in _INDICES]
        for i, f in zip(active, multipliers):
            forces[i] = f
        return qdd, forces

    def _project(self, t: terms.Terms, sticking: Sequence[bool], qd: Sequence[float]) -> tuple[float, ...]:
        """q̇ minus its M-orthogonal component that violates the sticking constraints (0 if they lock all)."""
        rows = [t.rows[i] for i in _INDICES if sticking[i]]
        if _spans_all_coordinates(rows):
            return (0.0, 0.0, 0.0, 0.0)
        return tuple(linalg.project_velocity(linalg.factor4(t.mass), rows, qd, self.params.regularization))

    def _candidates(self, was_sticking: Sequence[bool], was_direction: Sequence[float], t: terms.Terms,
                    qd: Sequence[float], limit: Sequence[float]) -> tuple[list[bool], list[float]]:
        """Which contacts try to stick this step, and the force direction of the others.

        ``was_sticking`` and ``was_direction`` are the contact memory of the previous state; a
        contact with no memory (direction 0) sticks when it is slower than ``stick_velocity``.
        """
        sticking, directions = [False] * 5, [0.0] * 5
        for i in ALL:
            if limit[i] <= 0.0:
                continue
            speed = linalg.dot4(t.rows[i], qd)
            previous = was_direction[i]
            if was_sticking[i]:
                sticking[i] = True
            elif previous == 0.0:
                if abs(speed) <= self.params.stick_velocity:
                    sticking[i] = True
                else:
                    directions[i] = -_sign(speed)
            elif _sign(speed) != -previous:
                sticking[i] = True                   # the slip speed reached or crossed zero
            else:
                directions[i] = previous
        return sticking, directions

    def _settle(self, t: terms.Terms, loads: terms.Loads, qd: Sequence[float], limit: Sequence[float],
                sticking: list[bool], directions: list[float]) -> tuple[list[float], list[float]]:
        """Release sticking contacts that need more than their break-away force, worst first."""
        margin = 1.0 + self.params.breakaway_margin
        while True:
            fixed = [limit[i] * directions[i] for i in ALL]
            qdd, forces = self._solve(t, loads, qd, sticking, fixed)
            worst = _worst_breakaway(forces, sticking, limit, margin)
            if worst is None:
                return qdd, forces
            sticking[worst] = False
            directions[worst] = _sign(forces[worst])

    def _hold(self, t: terms.Terms, loads: terms.Loads, limit: Sequence[float],
              sticking: Sequence[bool]) -> list[float] | None:
        """Contact forces within the limits that keep a walker at rest, or None if it must move.

        At rest, the sticking contacts may be statically indeterminate (five contacts, four
        coordinates). Contacts over their break-away force are clamped to their limit one by one,
        worst first; while the others still lock every coordinate, the walker does not move.
        """
        margin = 1.0 + self.params.breakaway_margin
        clamped = [0.0] * 5
        active = list(sticking)
        while True:
            _, forces = self._solve(t, loads, (0.0,) * 4, active, clamped)
            worst = _worst_breakaway(forces, active, limit, margin)
            if worst is None:
                return forces
            active[worst] = False
            clamped[worst] = limit[worst] * _sign(forces[worst])
            if not _spans_all_coordinates([t.rows[i] for i in ALL if active[i]]):
                return None

    def _state(self, q: Sequence[float], qd: Sequence[float], loads: terms.Loads, sticking: tuple,
               directions: tuple, forces: Sequence[float]) -> WalkerState:
        values = np.array((*q, *qd, *loads.normal, *forces), dtype=float)   # one buffer, read-only views
        values.flags.writeable = False
        return WalkerState(
            q=values[0:4], qd=values[4:8], mode=contacts.mode_from_sticking(sticking),
            lam=values[11:13], normal_forces=values[8:11],
            lifted=min(loads.normal) <= 0.0, sticking=tuple(bool(s) for s in sticking),
            slip_direction=tuple(float(d) for d in directions), contact_forces=values[11:16])


_INDICES = tuple(int(i) for i in ALL)     # plain ints: indexing with IntEnum members is slower


def _worst_breakaway(forces: Sequence[float], sticking: Sequence[bool], limit: Sequence[float],
                     margin: float) -> int | None:
    """The sticking contact whose force exceeds margin·limit by the largest ratio, or None."""
    worst, ratio = None, margin
    for i in _INDICES:
        if sticking[i] and abs(forces[i]) > ratio * limit[i]:
            worst, ratio = i, abs(forces[i]) / limit[i]
    return worst


def _spans_all_coordinates(rows: Sequence[Sequence[float]], tolerance: float = 1e-9) -> bool:
    """True when the rows (contact constraints) have rank 4, i.e. they forbid every motion."""
    if len(rows) < 4:
        return False
    basis: list[list[float]] = []
    for row in rows:
        v = list(row)
        scale = math.sqrt(linalg.dot4(v, v))
        for b in basis:
            c = linalg.dot4(v, b)
            v = [v[i] - c * b[i] for i in range(4)]
        norm = math.sqrt(linalg.dot4(v, v))
        if norm > tolerance * scale:
            basis.append([x / norm for x in v])
    return len(basis) == 4


def _sign(value: float) -> float:
    return 1.0 if value > 0.0 else (-1.0 if value < 0.0 else 0.0)


def _vec(values: Sequence[float], n: int, name: str) -> tuple[float, ...]:
    """``values`` as a tuple of n finite floats, or NonFiniteInputError naming ``name``."""
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise NonFiniteInputError(f'{name} must be {n} numbers, got {values!r}') from None
    if len(out) != n:
        raise NonFiniteInputError(f'{name} must have {n} entries, got {len(out)}')
    if not math.isfinite(sum(out)):                    # NaN and ±Inf propagate through the sum
        raise NonFiniteInputError(f'{name} must be finite, got {out!r}')
    return out
