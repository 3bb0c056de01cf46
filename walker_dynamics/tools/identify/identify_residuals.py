"""identify_residuals: truth − model over the segments of a bag, scaled, with the start-state directions
projected out.

Open-loop drift must not dominate the residuals, so the bag is cut into segments of a few seconds, each
started from the measured state (pose and speed from a local linear fit of the truth around its start,
the caster trailing the last measured direction of travel). Residuals are the differences truth −
model at every truth sample of a segment, in pose (x, y, yaw) and, where the truth has a twist, in
velocity (v_forward, v_left, yaw_rate), each divided by its SCALES entry; the directions in which a
segment's residuals move with its (noisy) start state are projected out (START_STEPS)."""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from walker_dynamics.engine.loop import tick_values_of
from walker_dynamics.engine.rules import integrate
from walker_dynamics.model import WalkerModel
from walker_dynamics.model.frames import TICK_VALUES
from walker_dynamics.model.layout import STATE_SIZE
from walker_dynamics.tools.identify.identify_data import BagData


SCALES = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.02])
"""What one unit of residual is worth: x, y (m), yaw (rad), v_forward, v_left (m/s), yaw_rate (rad/s)."""


ERROR_COLUMNS = ('x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate')


START_STEPS = (0.005, 0.005, 0.005, 0.01, 0.01)
"""Steps of a start state's x_w, y_w (m), θ_w (rad), speed (m/s) and yaw rate (rad/s) whose effect on its
segment the fit projects out of the residuals: the measured start state is noisy, and the parameters must
not be bent to explain its errors (computed once, with the start parameters)."""


def segment_errors(model: WalkerModel, bag: BagData, segment: int, start: Optional[Sequence[float]] = None
                   ) -> np.ndarray:
    """truth − model (rows of ERROR_COLUMNS) at the truth samples of one segment, the model started from
    the segment's start state (or ``start``) and stepped on the bag's tick grid with the wrenches each
    tick used."""
    a, b, i0, i1, measured = bag.segments[segment]
    start = measured if start is None else start
    state = model.initial_state(*start).packed.copy()
    states = np.empty((b - a + 1, STATE_SIZE))
    states[0] = state
    p, dt, used, steps = model.constants, bag.dt, bag.used, bag.steps
    for row in range(1, b - a + 1):
        integrate(p, state, used[a + row], dt, int(steps[a + row]))      # the runner's rule of a period
        states[row] = state
    values = tick_values_of(states)
    times = bag.t[a:b + 1]
    model_at = np.column_stack([np.interp(bag.truth.t[i0:i1], times, values[:, TICK_VALUES.index(name)])
                                for name in ERROR_COLUMNS])
    errors = np.column_stack((bag.truth.pose[i0:i1], bag.truth.twist[i0:i1])) - model_at
    errors[:, 2] = (errors[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return errors


def start_sensitivity(model: WalkerModel, bag: BagData, segment: int, columns: Sequence[int]) -> np.ndarray:
    """An orthonormal basis (rows × ≤ 5) of the ways the segment's scaled residuals move when its start
    state moves by START_STEPS (forward differences)."""
    start = bag.segments[segment][4]
    reference = (segment_errors(model, bag, segment) / SCALES)[:, columns].ravel()
    moves = []
    for index, step in zip((0, 1, 2, 4, 5), START_STEPS):
        moved = list(start)
        moved[index] += step
        moves.append(((segment_errors(model, bag, segment, moved) / SCALES)[:, columns].ravel() - reference) / step)
    u, singular, _ = np.linalg.svd(np.column_stack(moves), full_matrices=False)
    return u[:, singular > 1e-6 * max(singular.max(), 1e-300)]


def bag_errors(model: WalkerModel, bag: BagData, segments: Sequence[int]) -> np.ndarray:
    """``segment_errors`` of the given segments, stacked."""
    return np.concatenate([segment_errors(model, bag, k) for k in segments]) if len(segments) else np.zeros((0, 6))


def full_errors(model: WalkerModel, bag: BagData) -> np.ndarray:
    """truth − model at every truth sample of a bag (NaN rows outside the segments), for reports and plots."""
    return spread(bag, bag_errors(model, bag, range(len(bag.segments))))


def spread(bag: BagData, stacked: np.ndarray) -> np.ndarray:
    """The stacked errors of all a bag's segments on the rows of its truth samples (NaN outside)."""
    out = np.full((len(bag.truth.t), 6), np.nan)
    at = 0
    for _, _, i0, i1, _ in bag.segments:
        out[i0:i1] = stacked[at:at + i1 - i0]
        at += i1 - i0
    return out


def residual_columns(bag: BagData) -> list[int]:
    """Error columns that count: the pose, and the twist where it is measured."""
    return [0, 1, 2, 3, 4, 5] if bag.truth.has_twist else [0, 1, 2]


def rms(errors: Sequence[np.ndarray]) -> dict[str, float]:
    """RMS position (m), heading (rad) and speed (v_forward, m/s) error over the segment samples of all bags."""
    e = np.concatenate(errors)
    e = e[~np.isnan(e[:, 0])]
    return {'position': float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
            'heading': float(np.sqrt(np.mean(e[:, 2] ** 2))), 'speed': float(np.sqrt(np.mean(e[:, 3] ** 2)))}
