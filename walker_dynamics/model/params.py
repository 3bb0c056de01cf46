"""Physical and numerical parameters of the walker model, validated, from a ROS 2 parameters file.

Symbols are those of docs/model.md: body 1 is the frame with the rear
wheels, body 2 the swivel caster. Positions are in frame 1 (origin at the rear-axle midpoint, +x right
along the axle, +y forward, z up) unless said otherwise; SI units throughout.
"""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from walker_dynamics.parameters import ParameterError, check_number, read_params_files


class InvalidParameterError(ParameterError):
    """A walker parameter is missing, unknown, non-finite or out of its physical range.

    ``name`` is the parameter's name, as in the YAML file and WalkerParams.
    """


@dataclass(frozen=True, slots=True)
class WalkerParams:
    """The walker's physical constants (required) and numerical settings (with defaults)."""

    m1: float
    """kg, mass of body 1 (frame, rear wheels, electronics)."""
    u1: float
    """m, body-1 centre of mass, x in frame 1."""
    v1: float
    """m, body-1 centre of mass, y in frame 1."""
    I1: float
    """kg·m², body-1 yaw inertia about the rear-axle midpoint (not about its COM)."""
    m2: float
    """kg, mass of body 2 (the swivel caster)."""
    u2: float
    """m, caster centre of mass along its trail arm (frame 2 x, from the swivel axis)."""
    v2: float
    """m, caster centre of mass across its trail arm (frame 2 y)."""
    I2: float
    """kg·m², caster yaw inertia about the swivel axis (not about its COM)."""
    L: float
    """m, rear track: distance between the rear wheels A (left) and B (right)."""
    x_c: float
    """m, swivel axis x in frame 1."""
    y_c: float
    """m, swivel axis y in frame 1 (the wheelbase when x_c = 0)."""
    L_c: float
    """m, caster trail: horizontal distance from the swivel axis to the wheel contact."""
    x_lc: float
    """m, load cells at (-x_lc, y_lc) (left) and (+x_lc, y_lc) (right) in frame 1."""
    y_lc: float
    """m, load-cell y in frame 1."""
    h: float
    """m, load-cell height above the ground."""
    g: float
    """m/s², gravitational acceleration."""
    mu: float
    """rolling-resistance coefficient of all three wheels (force = mu·N along the rolling direction), [0, 1]."""
    mu_n: float
    """lateral friction coefficient: a wheel slides sideways once it needs more than mu_n·N."""
    k: float
    """N·m·s/rad, viscous damping of the caster swivel."""
    z1: float = 0.0
    """m, height of body 1's centre of mass above the floor, [0, h] (load transfer; 0 with z2 = 0: quasi-static N)."""
    z2: float = 0.0
    """m, height of the caster's centre of mass above the floor (load transfer)."""
    breakaway_margin: float = 1e-3
    """relative: a contact at rest breaks away above (1 + margin)·limit (stick-slip hysteresis)."""
    stick_velocity: float = 1e-6
    """m/s: a contact with no slip history counts as at rest below this speed."""
    regularization: float = 1e-10
    """relative constraint-force mixing; keeps redundant stuck contacts solvable."""

    @property
    def m(self) -> float:
        """kg, total mass m1 + m2."""
        return self.m1 + self.m2

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """All parameter names, physical ones first."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def required_names(cls) -> tuple[str, ...]:
        """The physical parameters, which have no default."""
        return tuple(f.name for f in fields(cls) if f.default is MISSING)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> 'WalkerParams':
        """Validated parameters from a flat mapping name → number; raises InvalidParameterError."""
        known = set(cls.names())
        for name in values:
            if name not in known:
                raise InvalidParameterError(str(name), f'unknown parameter (known: {", ".join(cls.names())})')
        for name in cls.required_names():
            if name not in values:
                raise InvalidParameterError(name, 'missing')
        numbers = {name: _number(name, value) for name, value in values.items()}
        params = cls(**numbers)
        params.validate()
        return params

    @classmethod
    def from_yaml(cls, path: str | Path, *overlays: str | Path, node_name: str = 'model_node') -> 'WalkerParams':
        """Read ``config/walker.yaml``: ``<node_name>: ros__parameters: model: {...}``.

        Later ``overlays`` (files of the same layout holding some parameters) override earlier
        values, as repeated ``--params-file`` arguments do for a ROS 2 node: the files are read as rcl
        reads them for the node (``parameters.read_params_files``: ``/**`` sections too); raises
        ParamsFileError for a file that is not one.
        """
        values = read_params_files([path, *overlays], node_name)
        return cls.from_mapping({name[len('model.'):]: value for name, value in values.items()
                                 if name.startswith('model.')})

    def validate(self) -> None:
        """Raise InvalidParameterError for the first non-physical value."""
        for name in self.names():
            if not math.isfinite(getattr(self, name)):
                raise InvalidParameterError(name, f'must be finite, got {getattr(self, name)!r}')
        for name in ('m1', 'm2', 'L', 'L_c', 'g'):
            if getattr(self, name) <= 0.0:
                raise InvalidParameterError(name, f'must be > 0, got {getattr(self, name)!r}')
        for name in ('mu', 'mu_n', 'k', 'h', 'x_lc', 'z1', 'z2', 'breakaway_margin', 'stick_velocity'):
            if getattr(self, name) < 0.0:
                raise InvalidParameterError(name, f'must be >= 0, got {getattr(self, name)!r}')
        if self.I1 <= self.m1 * (self.u1 ** 2 + self.v1 ** 2):
            raise InvalidParameterError(
                'I1', f'must exceed m1·(u1²+v1²) = {self.m1 * (self.u1 ** 2 + self.v1 ** 2):.6g} '
                      '(it is the inertia about the rear-axle midpoint, not about the COM)')
        if self.I2 <= self.m2 * (self.u2 ** 2 + self.v2 ** 2):
            raise InvalidParameterError(
                'I2', f'must exceed m2·(u2²+v2²) = {self.m2 * (self.u2 ** 2 + self.v2 ** 2):.6g} '
                      '(it is the inertia about the swivel axis, not about the COM)')
        for name in ('z1', 'z2'):
            if getattr(self, name) > self.h:
                raise InvalidParameterError(name, f'must not exceed h = {self.h!r} (a centre of mass above the '
                                                  f'handles), got {getattr(self, name)!r}')
        if self.mu > 1.0:
            raise InvalidParameterError('mu', f'must be <= 1 (a rolling resistance, not a brake), got {self.mu!r}')
        if self.y_c <= self.L_c:
            raise InvalidParameterError(
                'y_c', f'must exceed L_c = {self.L_c!r} so the caster contact stays ahead of the rear axle')
        if not 0.0 < self.regularization < 1e-3:
            raise InvalidParameterError('regularization', f'must lie in (0, 1e-3), got {self.regularization!r}')


def _number(name: str, value: Any) -> float:
    """``value`` as a float once ``parameters.check_number`` has found it a finite real number."""
    check_number(InvalidParameterError, name, value)
    return float(value)
