"""The packed state: one float64 array of STATE_SIZE per state, as every kernel and the Python around
them read it (``WalkerState.packed``, the rows of offline's and the look-ahead's paths).

Offsets are module-level ints: a compiled kernel reads them as constants (``state[QD + THETA_C]``).
``FIELDS`` lists each part as (offset, length) (``test_layouts.py`` checks they tile the array).
"""
from __future__ import annotations

Q = 0
"""q (4): x_w, y_w (m, rear-axle midpoint in frame 0), θ_w, θ_c (rad): offsets X_W … THETA_C."""
QD = 4
"""q̇ (4): m/s, m/s, rad/s, rad/s, in the order of q."""
NORMAL = 8
"""normal forces (3), N: N1 caster, N2 left rear, N3 right rear (negative: that wheel would lift)."""
FORCES = 11
"""contact forces (5), N, ordered as ``contacts.Contact``: λ1, λ2 first (the lateral contacts)."""
STICKING = 16
"""sticking flags (5) as 1.0 / 0.0, ordered as ``contacts.Contact``."""
DIRECTIONS = 21
"""friction directions (5) of the slipping contacts: +1, −1 (0: no force), ordered as ``contacts.Contact``."""
SUBSTEPS = 26
"""sub-steps of the step that made the state (1: not split; 0: an initial state)."""
STATE_SIZE = 27
"""floats in a packed state."""

FIELDS = ((Q, 4), (QD, 4), (NORMAL, 3), (FORCES, 5), (STICKING, 5), (DIRECTIONS, 5), (SUBSTEPS, 1))
"""(offset, length) of every part."""

X_W, Y_W, THETA_W, THETA_C = 0, 1, 2, 3
"""Offsets inside q and q̇."""
COORDINATES = ((X_W, 1), (Y_W, 1), (THETA_W, 1), (THETA_C, 1))
"""(offset, length) inside q (4 coordinates)."""
