"""The typed reading of a protocol profile's keys (YAML values), each error naming the key's path
(InvalidProfileKeyError): mappings with known keys, lists, strings, choices, booleans, integers in a
range, numbers (``parameters.check_number``), named constants."""
from __future__ import annotations

from typing import Any, Mapping

from walker_dynamics.parameters import check_number

from .errors import InvalidProfileKeyError

AXIS_COUNT = 6
"""Axes of a load cell: Fx, Fy, Fz, Tx, Ty, Tz."""


def has_bool(value: Any) -> bool:
    """True when ``value`` is a bool or a (nested) list holding one (YAML ``true`` is not a number)."""
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and any(has_bool(v) for v in value)


def mapping(key: str, value: Any, allowed: tuple[str, ...] | None) -> Mapping:
    """A mapping with string keys, each in ``allowed`` (None: any name)."""
    if not isinstance(value, Mapping):
        raise InvalidProfileKeyError(key, f'must be a mapping, got {value!r}')
    for name in value:
        path = name if key == 'profile' else f'{key}.{name}'
        if not isinstance(name, str):
            raise InvalidProfileKeyError(path, 'key must be a string')
        if allowed is not None and name not in allowed:
            raise InvalidProfileKeyError(path, f'unknown key (a typo?); one of {", ".join(allowed)}')
    return value


def or_empty(value: Any) -> Any:
    """An optional section: absent or null is an empty mapping (``false``, ``[]``, ``0`` are still wrong)."""
    return {} if value is None else value


def _instance(key: str, value: Any, kind: type, described: str) -> Any:
    """``value`` if it is a ``kind``, else InvalidProfileKeyError: ``key`` must be ``described``."""
    if not isinstance(value, kind):
        raise InvalidProfileKeyError(key, f'must be {described}, got {value!r}')
    return value


def list_of(key: str, value: Any) -> list:
    return _instance(key, value, list, 'a list')


def text(key: str, value: Any) -> str:
    return _instance(key, value, str, 'a string')


def choice(key: str, value: Any, options) -> str:
    """One of the names in ``options``."""
    if not isinstance(value, str) or value not in options:
        raise InvalidProfileKeyError(key, f'must be one of {", ".join(options)}, got {value!r}')
    return value


def boolean(key: str, value: Any) -> bool:
    return _instance(key, value, bool, 'true or false')


def integer(key: str, value: Any, low: int, high: int | None = None) -> int:
    """An integer (not a bool) within low..high."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidProfileKeyError(key, f'must be an integer, got {value!r}')
    if value < low or (high is not None and value > high):
        raise InvalidProfileKeyError(key, f'must be in {low}..{"" if high is None else high}, got {value}')
    return value


def real(key: str, value: Any) -> float:
    """A finite number (not a bool)."""
    check_number(InvalidProfileKeyError, key, value)
    return float(value)


def positive(key: str, value: Any) -> float:
    """A finite number > 0."""
    check_number(InvalidProfileKeyError, key, value, lambda v: v > 0, 'must be > 0')
    return float(value)


def fraction(key: str, value: Any) -> float:
    number = positive(key, value)
    if number > 1:
        raise InvalidProfileKeyError(key, f'must be in (0, 1] sample periods, got {number}')
    return number


def six_positive(key: str, values: Any) -> tuple[float, ...]:
    vals = tuple(positive(f'{key}[{i}]', v) for i, v in enumerate(list_of(key, values)))
    if len(vals) != AXIS_COUNT:
        raise InvalidProfileKeyError(key, f'needs {AXIS_COUNT} positive numbers, got {len(vals)}')
    return vals


def constants(data: Any) -> dict[str, float]:
    out = {}
    for key, value in mapping('constants', data, None).items():
        number = real(f'constants.{key}', value)
        if number == 0:
            raise InvalidProfileKeyError(f'constants.{key}', 'must be non-zero')
        out[key] = number
    return out


def number(key: str, value: Any, constants: Mapping[str, float]) -> float:
    """A finite number, or the name of an entry of ``constants``."""
    if isinstance(value, str):
        if value not in constants:
            raise InvalidProfileKeyError(key, f'unknown constant {value!r}')
        return constants[value]
    return real(key, value)
