"""The walker model: equations of motion, contact modes and a fixed-step integrator.

Equations (docs/model.md, KKT form):  M(q)·q̈ + C(q, q̇) = Q(q, q̇, wrenches) + Σ_i a_iᵀ·f_i, where the
sum runs over the five ground contacts of ``contacts.Contact``. A sticking contact adds the equation
a_i·q̈ = −ȧ_i·q̇ and its force f_i is a multiplier (λ1, λ2 for the lateral ones); a slipping contact
has the known force f_i = ±limit_i. Solving [q̈, f] together avoids the paper's division by
cos θ_w and covers its four cases of section 6 with one code path.

``step`` integrates one fixed time step (``integrator.advance``, a compiled kernel): it settles the
contact configuration at the start of the step (stick candidates from zero crossings of the slip
velocity, break-away when a sticking force exceeds (1 + breakaway_margin)·limit), integrates a
third-order Runge-Kutta step with that configuration frozen (so no chattering inside a step), and
projects q̇ onto the sticking constraints at the end (constraint stabilisation; the constraints are
nonholonomic, so positions need no correction). A step splits itself where its own error estimate
is too large (violent handling) and where a slipping contact's slip would reverse (friction never
does positive work).

Why third order: Kutta's RK3 keeps the kinetic energy of the undamped walker to 4e-9 over 60 s at
dt = 5 ms and its position within 1e-7 m of DOP853 after 10 s, far inside the 1e-6 / 1 mm the
tests demand, at three evaluations a step instead of classic RK4's four (RK2 drifts 1e-6).
"""
from __future__ import annotations

import math
import numbers
from typing import Sequence

import numpy as np

from walker_dynamics.kernels import jit

from . import contact_solve, contacts, integrator, linalg, terms
from .contacts import CASTER_LATERAL, LATERAL_BITS, LIFTED_BIT, REAR_LATERAL, Mode, slip_mode_bits
from .layout import DIRECTIONS, FORCES, NORMAL, Q, QD, STATE_SIZE, STICKING, SUBSTEPS
from .params import WalkerParams

_Q, _QD, _NORMAL, _FORCES, _STICKING, _DIRECTIONS = (
    slice(Q, Q + 4), slice(QD, QD + 4), slice(NORMAL, NORMAL + 3), slice(FORCES, FORCES + 5),
    slice(STICKING, STICKING + 5), slice(DIRECTIONS, DIRECTIONS + 5))
_LAMBDA = slice(FORCES + REAR_LATERAL, FORCES + CASTER_LATERAL + 1)


class NonFiniteInputError(ValueError):
    """A wrench, state or time step handed to the model holds NaN or Inf (or the wrong length)."""


class NonFiniteStateError(ArithmeticError):
    """Integration produced a non-finite state (an absurd input); the input state is unchanged."""


class WalkerState:
    """A state of the walker and what the ground did to reach it (immutable).

    ``lam``, ``contact_forces`` and ``normal_forces`` are those of the step that produced the state
    (evaluated at its start, or at the start of its last sub-step when the step split itself).
    All arrays are read-only views of one packed buffer (``layout.STATE_SIZE`` floats) that the state
    owns (``WalkerState(packed)`` copies ``packed``).
    """

    __slots__ = ('_data', '_view')

    def __init__(self, packed: np.ndarray):
        self._data = np.array(packed, dtype=np.float64)     # its own copy: nothing else can change it
        self._view = None

    @classmethod
    def _owning(cls, data: np.ndarray) -> 'WalkerState':
        """The state of ``data`` (STATE_SIZE float64 that nothing else holds: a kernel's output), no copy."""
        state = _new_state(cls)
        state._data, state._view = data, None
        return state

    @property
    def packed(self) -> np.ndarray:
        """the packed state (``model.layout``), read-only (made read-only on first use: that costs more than
        a step's Python call)."""
        view = self._view
        if view is None:
            view = self._view = self._data.view()
            view.setflags(write=False)
        return view

    @property
    def q(self) -> np.ndarray:
        """[x_w, y_w, θ_w, θ_c]: rear-axle midpoint in the global frame (m), heading and swivel (rad)."""
        return self.packed[_Q]

    @property
    def qd(self) -> np.ndarray:
        """time derivative of q (m/s, m/s, rad/s, rad/s)."""
        return self.packed[_QD]

    @property
    def mode(self) -> Mode:
        """which lateral constraints slide."""
        return Mode(slip_mode_bits(self.packed) & LATERAL_BITS)

    @property
    def lam(self) -> np.ndarray:
        """[λ1, λ2], N: lateral ground force on the rear axle along +x1 and on the caster along +y2."""
        return self.packed[_LAMBDA]

    @property
    def normal_forces(self) -> np.ndarray:
        """[N1 caster, N2 left rear, N3 right rear], N (quasi-static; negative = lifting)."""
        return self.packed[_NORMAL]

    @property
    def lifted(self) -> bool:
        """some wheel has N_i <= 0: the three-wheel model does not hold there (friction uses max(N, 0))."""
        return bool(slip_mode_bits(self.packed) & LIFTED_BIT)

    @property
    def sticking(self) -> tuple[bool, ...]:
        """per ``Contact``: the contact is a constraint (rolls without slip / holds the wheel at rest)."""
        return tuple(bool(s) for s in self.packed[_STICKING])

    @property
    def slip_direction(self) -> tuple[float, ...]:
        """per ``Contact``: sign of the friction force of a slipping contact (+1, −1; 0 = no force)."""
        return tuple(self.packed[_DIRECTIONS].tolist())

    @property
    def substeps(self) -> int:
        """sub-steps the step that made this state took (1: not split; 0: an initial state)."""
        return int(self.packed[SUBSTEPS])

    @property
    def contact_forces(self) -> np.ndarray:
        """the five contact forces, N, ordered as ``Contact`` (the first two are ``lam``)."""
        return self.packed[_FORCES]

    def __repr__(self) -> str:
        return (f'WalkerState(q={self.q.tolist()}, qd={self.qd.tolist()}, mode={self.mode!r}, '
                f'lam={self.lam.tolist()}, normal_forces={self.normal_forces.tolist()}, lifted={self.lifted})')


def slip_mode_byte(state: WalkerState) -> int:
    """The /walker/slip_mode byte of a state: its ``Mode`` bits REAR_SLIDING, CASTER_SLIDING, LIFTED."""
    return int(slip_mode_bits(state.packed))


class WalkerModel:
    """The constrained planar walker of docs/model.md."""

    def __init__(self, params: WalkerParams):
        params.validate()
        self.params = params
        self._c = terms.Constants.of(params)
        self.constants = terms.Constants.array(params)
        """the parameters as the float64 array of the compiled entry points (read-only)."""
        self.constants.flags.writeable = False

    # -- the terms of the equations, as numpy arrays ---------------------------------------------
    def mass_matrix(self, q: Sequence[float]) -> np.ndarray:
        """M(q), 4×4 (eq. 16)."""
        return np.array(terms.equations(self._c, _vec(q, 4, 'q'), (0.0,) * 4).mass)

    def coupling(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """C(q, q̇), 4 (eq. 17): velocity-product terms, N / N·m."""
        return np.array(terms.equations(self._c, _vec(q, 4, 'q'), _vec(qd, 4, 'qd')).coupling)

    def constraint_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """A(q), 2×4: rows = rear-axle and caster lateral no-slip constraints (eqs. 44, 45)."""
        return self.contact_jacobian(q)[:2]

    def contact_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """All five contact rows, 5×4, ordered as ``Contact`` (lateral rows, then rolling rows)."""
        return np.array(terms.equations(self._c, _vec(q, 4, 'q'), (0.0,) * 4).rows)

    def normal_forces(self, q: Sequence[float], wrench_left: Sequence[float], wrench_right: Sequence[float],
                      qd: Sequence[float] | None = None, qdd: Sequence[float] | None = None) -> np.ndarray:
        """(N1, N2, N3), N: caster, left rear, right rear (eq. 31 as corrected in docs/model.md).

        Quasi-static, as in the paper; given the velocities and accelerations (q̇, q̈), with the
        load transfer of the bodies' inertia at heights z1, z2 (``terms.load_transfer``).
        """
        q = _vec(q, 4, 'q')
        normal = self._loads(q, wrench_left, wrench_right).normal
        if qd is not None or qdd is not None:
            zero = (0.0,) * 4
            normal = terms.load_transfer(self._c, q, zero if qd is None else _vec(qd, 4, 'qd'),
                                         zero if qdd is None else _vec(qdd, 4, 'qdd'), normal)
        return np.array(normal)

    def generalized_forces(self, q: Sequence[float], qd: Sequence[float], wrench_left: Sequence[float],
                           wrench_right: Sequence[float]) -> np.ndarray:
        """Q without Aᵀλ (eq. 47): handles + rolling resistance (sign of the rolling speed) + damping."""
        q, qd = _vec(q, 4, 'q'), _vec(qd, 4, 'qd')
        loads = self._loads(q, wrench_left, wrench_right)
        eq = terms.equations(self._c, q, qd)
        limit = contacts.limits(self.params.mu, self.params.mu_n, loads.normal)
        forces = [0.0, 0.0] + [-limit[i] * linalg.sign(linalg.dot4(eq.rows[i], qd)) for i in contacts.ROLLING]
        return np.array(contact_solve.applied(self._c, eq, loads.handle, qd, (False,) * 5, tuple(forces)))

    def accelerations(self, q: Sequence[float], qd: Sequence[float], wrench_left: Sequence[float],
                      wrench_right: Sequence[float], mode: Mode = Mode(0)) -> tuple[np.ndarray, np.ndarray]:
        """(q̈, [λ1, λ2]) in the given slip mode (the paper's section 6, solved as one KKT system).

        A lateral contact that ``mode`` marks sliding carries λ = −μ_n·N·sign(slip speed);
        rolling resistance is −μ·N_i·sign(rolling speed), zero at zero speed. ``step`` refines both
        at zero speed (stiction); this is the smooth right-hand side in between.
        """
        qdd, forces, _, _ = self.contact_solution(q, qd, wrench_left, wrench_right, mode)
        return qdd, forces[:2]

    def contact_solution(self, q: Sequence[float], qd: Sequence[float], wrench_left: Sequence[float],
                         wrench_right: Sequence[float], mode: Mode = Mode(0)) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray, bool]:
        """(q̈, the five contact forces (N), [N1, N2, N3] (N), planar) of ``accelerations``: N and q̈ solved
        together (load transfer). ``planar`` False: no consistent planar state exists (the walker tips;
        the wheel that lifts reports N = 0, ``contact_solve.transfer_solve``)."""
        q, qd = _vec(q, 4, 'q'), _vec(qd, 4, 'qd')
        loads = self._loads(q, wrench_left, wrench_right)
        eq = terms.equations(self._c, q, qd)
        mode = Mode(mode)
        sticking = (Mode.REAR_SLIDING not in mode, Mode.CASTER_SLIDING not in mode, False, False, False)
        directions = tuple(-linalg.sign(linalg.dot4(row, qd)) for row in eq.rows)
        qdd, forces, normal, planar = contact_solve.loaded(self._c, qd, eq, loads, sticking, directions)
        if not math.isfinite(sum(qdd) + sum(forces)):
            raise linalg.SingularSystemError(f'the KKT system at q={q}, qd={qd} is singular')
        return np.array(qdd), np.array(forces), np.array(normal), bool(planar)

    def kinetic_energy(self, q: Sequence[float], qd: Sequence[float]) -> float:
        """½·q̇ᵀ·M(q)·q̇, J."""
        qd = _vec(qd, 4, 'qd')
        mass = terms.equations(self._c, _vec(q, 4, 'q'), qd).mass
        return 0.5 * sum(qd[i] * linalg.dot4(mass[i], qd) for i in range(4))

    def constraint_residual(self, state: WalkerState) -> float:
        """max abs(a_i·q̇) over the sticking contacts, m/s (0 when none sticks)."""
        return float(integrator.constraint_residual(self.constants, state.packed))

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
        out = np.empty(STATE_SIZE)
        integrator.initial_packed(self.constants, np.array(q), speed, yaw_rate, out)
        return WalkerState._owning(out)

    def step(self, state: WalkerState, wrench_left: Sequence[float], wrench_right: Sequence[float],
             dt: float) -> WalkerState:
        """The state ``dt`` seconds later under constant handle wrenches (N, N·m, frame-1 axes)."""
        out = _empty(STATE_SIZE)
        status = _NOT_TRIED
        if _ONE_FORM[0] and type(wrench_left) is _NDARRAY and type(wrench_right) is _NDARRAY and type(dt) is float:
            try:            # the kernel's one compiled form (``_one_form``) checks lengths, dt and finiteness
                status = _step_pair(self.constants, state._data, wrench_left, wrench_right, dt, out)
            except TypeError:   # not 6 writable contiguous float64 each: converted below
                pass
        if status == _OK:
            return WalkerState._owning(out)
        left, right = _wrench(wrench_left, 'wrench_left'), _wrench(wrench_right, 'wrench_right')
        dt = _time_step(dt)
        if status == _NOT_TRIED:
            _one_form(self.constants, state._data, left, right, dt, out)
            status = _step_pair(self.constants, state._data, left, right, dt, out)
        if status == _OK:
            return WalkerState._owning(out)
        if status == integrator.BAD_INPUT:
            for name, values in (('wrench_left', left), ('wrench_right', right)):
                if not np.all(np.isfinite(values)):
                    raise NonFiniteInputError(f'{name} must be finite, got {tuple(values.tolist())!r}')
            raise NonFiniteInputError(f'state must be finite, got {state!r}')
        raise NonFiniteStateError('integration diverged (absurd wrench?); state left unchanged')

    # -- internals -------------------------------------------------------------------------------
    def _loads(self, q: tuple[float, ...], wrench_left: Sequence[float], wrench_right: Sequence[float]) -> terms.Loads:
        """Handle loads and normal forces for checked wrenches (NonFiniteInputError names a bad one)."""
        return terms.loads(self._c, q, _vec(wrench_left, 6, 'wrench_left'), _vec(wrench_right, 6, 'wrench_right'))


_NDARRAY, _NOT_TRIED = np.ndarray, -1
_empty, _new_state, _step_pair, _OK = np.empty, object.__new__, integrator.step_pair, integrator.OK
"""What ``WalkerModel.step`` looks up on every call, bound once (each global or attribute look-up costs)."""
_ONE_FORM = [False]
"""[True] once ``_one_form`` made ``integrator.step_pair``'s only compiled form (never when the kernels run
interpreted: then every call is checked and converted, the reference)."""


def _one_form(*arguments) -> None:
    """Make ``_step_pair`` ``integrator.step_pair``'s compiled form for the types of ``arguments`` (float64 C
    arrays, wrenches writable, and a float) and for nothing else: called with any other type it then
    raises TypeError (``WalkerModel.step`` converts and calls again) instead of compiling a variant, so
    the fast path needs no checks of dtype, layout or flags in Python (0.5 µs of a step)."""
    global _step_pair
    if jit.COMPILED and not _ONE_FORM[0]:
        _step_pair = jit.one_form(integrator.step_pair, *arguments)
        _ONE_FORM[0] = True


def _wrench(values: Sequence[float], name: str) -> np.ndarray:
    """``values`` as a new array of 6 float64, or NonFiniteInputError naming ``name`` (finiteness: the kernel)."""
    try:
        if len(values) != 6:
            raise NonFiniteInputError(f'{name} must have 6 entries, got {len(values)}')
        return np.array(values, dtype=np.float64).reshape(6)
    except (TypeError, ValueError) as error:
        if isinstance(error, NonFiniteInputError):
            raise
        raise NonFiniteInputError(f'{name} must be 6 numbers, got {values!r}') from None


def _time_step(dt) -> float:
    """``dt`` as a float > 0 s, or NonFiniteInputError."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not math.isfinite(dt) or not dt > 0.0:
        raise NonFiniteInputError(f'dt must be a finite real number > 0 s, got {dt!r}')
    return float(dt)


def _vec(values: Sequence[float], n: int, name: str) -> tuple[float, ...]:
    """``values`` as a tuple of n finite floats, or NonFiniteInputError naming ``name``."""
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise NonFiniteInputError(f'{name} must be {n} numbers, got {values!r}') from None
    if len(out) != n:
        raise NonFiniteInputError(f'{name} must have {n} entries, got {len(out)}')
    if not all(map(math.isfinite, out)):
        raise NonFiniteInputError(f'{name} must be finite, got {out!r}')
    return out
