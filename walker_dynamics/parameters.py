"""What every layer says about its parameters the same way: the handle names, and the error of a bad parameter."""
from __future__ import annotations

import math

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


def check_number(error: type[ParameterError], name: str, value, condition: bool, message: str) -> None:
    """Raise ``error(name, …)`` unless ``value`` is a finite real number (a bool is not one) for which
    ``condition`` holds; ``message`` says what it must be."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise error(name, f'must be a finite number, got {value!r}')
    if not condition:
        raise error(name, f'{message}, got {value!r}')
