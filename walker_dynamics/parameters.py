"""What every layer says about its parameters the same way: the handle names, the error of a bad
parameter, and the reading of a ROS 2 parameters file (without rclpy)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import yaml

HANDLES = ('left', 'right')
"""The two handles (load cells), in the order of every pair the package keeps."""


class ParameterError(ValueError):
    """A parameter is missing, unknown, of the wrong type or out of range.

    ``name`` is the parameter as in the YAML file (``model.mu_n``, ``left.base_id``, ``rate_hz``),
    ``reason`` what is wrong with it. Each layer raises its own subclass; a shell catches this one.
    """

    def __init__(self, name: str, reason: str):
        super().__init__(f'invalid parameter {name!r}: {reason}')
        self.name = name
        self.reason = reason


def check_number(error: type[ParameterError], name: str, value,
                 condition: Callable[[float], bool] | None = None, message: str = '') -> None:
    """Raise ``error(name, …)`` unless ``value`` is a finite real number (a bool is not one) for which
    ``condition(value)`` holds (called only once ``value`` is a number); ``message`` says what it must be."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise error(name, f'must be a finite number, got {value!r}')
    if condition is not None and not condition(value):
        raise error(name, f'{message}, got {value!r}')


class ParamsFileError(ValueError):
    """A ROS 2 parameters file that cannot be used: unreadable, not YAML, not a mapping of node
    sections, or without a section for the node; the message names the file."""


WILDCARD_SECTIONS = ('/**', '**')
"""Section names of a parameters file that apply to every node."""


def read_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """The parameters a ROS 2 parameters file gives node ``node_name``, flat (``model.mu``, ``left_handle.
    mounting_rotation``), as rcl reads ``--params-file``: the sections ``/**``, ``node_name``,
    ``/node_name`` and ``/**/node_name``, in file order (a later one overrides), each holding
    ``ros__parameters``; nested mappings name parameters joined with dots. Raises ParamsFileError."""
    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except OSError as error:
        raise ParamsFileError(f'{path}: cannot read it ({error.strerror})') from None
    except yaml.YAMLError as error:
        where = getattr(error, 'problem_mark', None)
        line = f' (line {where.line + 1})' if where is not None else ''
        raise ParamsFileError(f'{path}: not valid YAML{line}: {getattr(error, "problem", None) or error}') from None
    if not isinstance(data, dict):
        raise ParamsFileError(f'{path} holds {type(data).__name__}, not a parameters file '
                              f'({node_name}: ros__parameters: ...)')
    names = {*WILDCARD_SECTIONS, node_name, f'/{node_name}', f'/**/{node_name}'}
    sections = [key for key in data if key in names]
    if not sections:
        raise ParamsFileError(f'{path} has no {node_name} section (its sections: '
                              f'{", ".join(map(str, data)) or "none"})')
    values: dict[str, Any] = {}
    for key in sections:
        section = data[key]
        if not isinstance(section, dict) or not isinstance(section.get('ros__parameters'), dict):
            raise ParamsFileError(f'{path}: section {key} holds no ros__parameters mapping')
        values.update(_flat(section['ros__parameters']))
    return values


def _flat(mapping: dict, prefix: str = '') -> dict[str, Any]:
    """Nested parameter mappings as one flat mapping, names joined with dots."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f'{prefix}{key}'
        out.update(_flat(value, name + '.') if isinstance(value, dict) else {name: value})
    return out
