"""Scripted handle wrenches over time: the input of the load-cell emulator and of ``simulate``.

A scenario file (``config/scenarios/*.yaml``) is a list of segments. Each segment ends at ``until``
(s from the start); during its first ``ramp`` seconds the wrench of each handle moves linearly from
the previous segment's value to this segment's, then holds. Wrenches are (Fx, Fy, Fz, Tx, Ty, Tz)
exerted on the walker at the load cell, in N and N·m, frame-1 axes (x right, y forward, z up), which
equal the load-cell axes with the identity mounting.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from walker_dynamics.parameters import HANDLES

FAULT_KINDS = ('garbage', 'dropout', 'overload')


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the offending entry."""


@dataclass(frozen=True)
class Segment:
    """One piece of a scenario: ramp to ``left``/``right`` over ``ramp`` s, hold until ``until`` s."""

    until: float
    ramp: float
    left: np.ndarray
    right: np.ndarray
    label: str = ''


@dataclass(frozen=True)
class Fault:
    """A fault the emulator injects: ``kind`` on ``handle`` from ``at`` for ``duration`` s."""

    at: float
    duration: float
    kind: str
    handle: str


@dataclass(frozen=True)
class Scenario:
    """A time-scripted pair of handle wrenches with optional noise and faults."""

    segments: tuple[Segment, ...]
    description: str = ''
    rate_hz: float = 1000.0
    noise: dict = field(default_factory=lambda: {'force': 0.0, 'torque': 0.0, 'seed': 0})
    faults: tuple[Fault, ...] = ()

    @property
    def duration(self) -> float:
        """Length of the scenario in s (the last segment's ``until``)."""
        return self.segments[-1].until

    @classmethod
    def from_yaml(cls, path: str | Path) -> 'Scenario':
        """Read a scenario file; raises ScenarioError naming what is wrong."""
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
        if not isinstance(data, dict) or 'segments' not in data:
            raise ScenarioError(f'{path}: expected a mapping with a "segments" list')
        return cls.from_mapping(data)

    @classmethod
    def from_mapping(cls, data: dict) -> 'Scenario':
        """Build a scenario from the parsed YAML mapping (see the module docstring)."""
        segments = []
        last_until = 0.0
        for index, entry in enumerate(data.get('segments') or []):
            where = f'segments[{index}]'
            until = _finite(entry.get('until'), f'{where}.until')
            ramp = _finite(entry.get('ramp', 0.0), f'{where}.ramp')
            if until <= last_until:
                raise ScenarioError(f'{where}.until must increase (got {until} after {last_until})')
            if not 0.0 <= ramp <= until - last_until:
                raise ScenarioError(f'{where}.ramp must lie in [0, segment length]')
            segments.append(Segment(until, ramp, _wrench(entry.get('left'), f'{where}.left'),
                                    _wrench(entry.get('right'), f'{where}.right'),
                                    str(entry.get('label', ''))))
            last_until = until
        if not segments:
            raise ScenarioError('a scenario needs at least one segment')
        noise = {'force': 0.0, 'torque': 0.0, 'seed': 0}
        noise.update(data.get('noise') or {})
        for key in ('force', 'torque'):
            if _finite(noise[key], f'noise.{key}') < 0.0:
                raise ScenarioError(f'noise.{key} must be >= 0')
        faults = tuple(_fault(entry, f'faults[{i}]') for i, entry in enumerate(data.get('faults') or []))
        rate_hz = _finite(data.get('rate_hz', 1000.0), 'rate_hz')
        if rate_hz <= 0.0:
            raise ScenarioError('rate_hz must be > 0')
        return cls(tuple(segments), str(data.get('description', '')), rate_hz, noise, faults)

    def segment_at(self, t: float) -> int:
        """Index of the segment active at time ``t`` s (the last one after the end)."""
        for index, segment in enumerate(self.segments):
            if t <= segment.until:
                return index
        return len(self.segments) - 1

    def wrench_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free (left, right) wrenches at time ``t`` s, each (6,) in N and N·m."""
        index = self.segment_at(t)
        segment = self.segments[index]
        start = self.segments[index - 1].until if index else 0.0
        if index:
            before = self.segments[index - 1]
            previous_left, previous_right = before.left, before.right
        else:
            previous_left = previous_right = np.zeros(6)
        if segment.ramp > 0.0 and t < start + segment.ramp:
            alpha = max(0.0, (t - start) / segment.ramp)
            return (previous_left + alpha * (segment.left - previous_left),
                    previous_right + alpha * (segment.right - previous_right))
        return segment.left.copy(), segment.right.copy()

    def noisy_wrench_at(self, t: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``wrench_at`` plus Gaussian noise of the scenario's standard deviations."""
        left, right = self.wrench_at(t)
        scale = np.array([self.noise['force']] * 3 + [self.noise['torque']] * 3, dtype=float)
        return left + scale * rng.standard_normal(6), right + scale * rng.standard_normal(6)

    def rng(self) -> np.random.Generator:
        """A generator seeded from the scenario's ``noise.seed`` (reproducible noise)."""
        return np.random.default_rng(int(self.noise.get('seed', 0)))

    def faults_at(self, t: float, handle: str) -> list[str]:
        """Kinds of the faults active on ``handle`` at time ``t`` s."""
        return [f.kind for f in self.faults if f.handle == handle and f.at <= t < f.at + f.duration]


def _finite(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ScenarioError(f'{name} must be a number (got {value!r})') from None
    if not math.isfinite(number):
        raise ScenarioError(f'{name} must be finite (got {value!r})')
    return number


def _wrench(value, name: str) -> np.ndarray:
    if value is None:
        return np.zeros(6)
    if not isinstance(value, (list, tuple)) or len(value) != 6:
        raise ScenarioError(f'{name} must be a list of 6 numbers [Fx, Fy, Fz, Tx, Ty, Tz]')
    return np.array([_finite(v, f'{name}[{i}]') for i, v in enumerate(value)])


def _fault(entry: dict, name: str) -> Fault:
    kind = entry.get('kind')
    if kind not in FAULT_KINDS:
        raise ScenarioError(f'{name}.kind must be one of {FAULT_KINDS} (got {kind!r})')
    handle = entry.get('handle', 'left')
    if handle not in HANDLES:
        raise ScenarioError(f'{name}.handle must be one of {HANDLES} (got {handle!r})')
    duration = _finite(entry.get('duration', 0.1), f'{name}.duration')
    if duration <= 0.0:
        raise ScenarioError(f'{name}.duration must be > 0')
    return Fault(_finite(entry.get('at'), f'{name}.at'), duration, kind, handle)
