"""Shared helpers for the model tests: parameters and a fixed-step run loop."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from walker_dynamics.model import WalkerModel, WalkerParams

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'walker.yaml'


def shipped_params(**changes) -> WalkerParams:
    """The shipped config/walker.yaml parameters with some fields replaced."""
    return dataclasses.replace(WalkerParams.from_yaml(CONFIG), **changes)


def asymmetric_params(**changes) -> WalkerParams:
    """Parameters with every offset non-zero, so that no term hides behind a zero."""
    return shipped_params(**{**dict(u1=0.02, v1=0.18, x_c=0.03, u2=0.025, v2=0.006, I2=0.002), **changes})


def run(model: WalkerModel, state, wrenches, duration: float, dt: float):
    """Step for ``duration`` s; ``wrenches(t)`` gives (left, right). Returns the list of states."""
    states = [state]
    for n in range(int(round(duration / dt))):
        left, right = wrenches(n * dt)
        state = model.step(state, left, right, dt)
        states.append(state)
    return states


def wrench(fx=0.0, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0) -> np.ndarray:
    """A handle wrench (N, N·m), frame-1 axes."""
    return np.array([fx, fy, fz, tx, ty, tz], dtype=float)


def compiled_signatures() -> dict[str, int]:
    """Signatures compiled (or loaded from the cache) so far in this process, per kernel of the package."""
    from numba.core.registry import CPUDispatcher
    return {f'{name}.{attr}': len(value.overloads) for name, module in list(sys.modules.items())
            if name.startswith('walker_dynamics') for attr, value in list(vars(module).items())
            if isinstance(value, CPUDispatcher)}
