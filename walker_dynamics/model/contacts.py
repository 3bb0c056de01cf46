"""The five ground contacts of the walker and the slip-mode flags.

Each contact is one direction in which the ground can push on a wheel: a row ``a`` of the contact
Jacobian (the contact's slip velocity is ``a·q̇``, its force enters the equations as ``aᵀ·f``) and a
friction limit. A contact *sticks* (it is a constraint ``a·q̇ = 0`` whose force must stay within the
limit) or *slips* (its force is the limit, opposing the slip).

- REAR_LATERAL, CASTER_LATERAL: the paper's two nonholonomic constraints (eqs. 24, 30) with the
  multipliers λ1, λ2 and limits μ_n·(N2+N3), μ_n·N1. Sliding sideways = the constraint is dropped.
- CASTER_ROLL, LEFT_ROLL, RIGHT_ROLL: rolling resistance μ·N_i along each wheel's rolling direction
  (eqs. 36, 40, 41). A wheel that rolls feels μ·N_i against its motion; a wheel at rest holds up to
  μ·N_i, so a walker pushed below break-away stays put.
"""
from __future__ import annotations

from enum import IntEnum, IntFlag

from walker_dynamics.kernels.jit import kernel

from .layout import NORMAL, STICKING


class Mode(IntFlag):
    """The bits of the /walker/slip_mode byte. REAR_SLIDING and CASTER_SLIDING: which lateral constraints
    are broken (0 = both rolling, the paper's case 1; 3 = both sliding); LIFTED: some N_i <= 0 (the
    three-wheel model does not hold there); SLIDE_PREDICTED, LIFT_PREDICTED: the look-ahead's hold path
    (or trend roll-out) slides an axle, lifts a wheel (``engine.lookahead``); PREDICTION_STALE: those two
    come from a prediction more than two look-ahead periods old (model_node: a newer one is overdue)."""

    REAR_SLIDING = 1
    CASTER_SLIDING = 2
    LIFTED = 4
    SLIDE_PREDICTED = 8
    LIFT_PREDICTED = 16
    PREDICTION_STALE = 32


REAR_SLIDING_BIT = int(Mode.REAR_SLIDING)
CASTER_SLIDING_BIT = int(Mode.CASTER_SLIDING)
LIFTED_BIT = int(Mode.LIFTED)
SLIDE_PREDICTED_BIT = int(Mode.SLIDE_PREDICTED)
LIFT_PREDICTED_BIT = int(Mode.LIFT_PREDICTED)
PREDICTION_STALE_BIT = int(Mode.PREDICTION_STALE)
"""The bits of ``Mode`` as plain ints, for the kernels (numba reads module ints as constants)."""
LATERAL_BITS = REAR_SLIDING_BIT | CASTER_SLIDING_BIT
"""The bits of the lateral constraints that slide."""
STATE_BITS = LATERAL_BITS | LIFTED_BIT
"""The bits a state has by itself (``slip_mode_bits``); the others are the look-ahead's."""


class Contact(IntEnum):
    """Index of a contact in the arrays the model uses (rows of ``contact_rows``)."""

    REAR_LATERAL = 0
    CASTER_LATERAL = 1
    CASTER_ROLL = 2
    LEFT_ROLL = 3
    RIGHT_ROLL = 4


ROLLING = (Contact.CASTER_ROLL, Contact.LEFT_ROLL, Contact.RIGHT_ROLL)
REAR_LATERAL, CASTER_LATERAL = int(Contact.REAR_LATERAL), int(Contact.CASTER_LATERAL)
"""``Contact`` indices as plain ints, for the kernels."""


@kernel
def slip_mode_bits(state) -> int:
    """The ``Mode`` bits of a packed state (``layout``): REAR_SLIDING, CASTER_SLIDING, LIFTED."""
    bits = 0
    if state[STICKING + REAR_LATERAL] == 0.0:
        bits |= REAR_SLIDING_BIT
    if state[STICKING + CASTER_LATERAL] == 0.0:
        bits |= CASTER_SLIDING_BIT
    if min(state[NORMAL], min(state[NORMAL + 1], state[NORMAL + 2])) <= 0.0:
        bits |= LIFTED_BIT
    return bits


@kernel
def limits(mu: float, mu_n: float, normal: tuple[float, float, float]) -> tuple[float, ...]:
    """Friction limit of each contact in N from the normal forces (N1, N2, N3); a lifted wheel gives 0."""
    return wheel_friction(mu, mu_n, max(normal[0], 0.0), max(normal[1], 0.0), max(normal[2], 0.0))


@kernel
def wheel_friction(mu: float, mu_n: float, n1: float, n2: float, n3: float) -> tuple[float, ...]:
    """Friction limit of each contact in N for wheel loads n1 (caster), n2, n3 (left, right rear), N."""
    return (mu_n * (n2 + n3), mu_n * n1, mu * n1, mu * n2, mu * n3)
