"""Exceptions of the CAN decoding layer (python-can style: specific classes, ValueError based)."""
from walker_dynamics.parameters import ParameterError


class CanProfileError(ValueError):
    """A protocol profile (YAML/DBC) or a per-sensor setting is invalid.

    ``name`` is the offending key or parameter (for example ``frames[1].signals[0].type``).
    """

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f'{name}: {reason}')
        self.name = name
        self.reason = reason


class InvalidCanParameterError(ParameterError):
    """A node parameter is invalid; ``name`` is the parameter (for example ``left.base_id``)."""


class InvalidProfileKeyError(CanProfileError):
    """One key of a protocol profile is missing, mistyped or out of range.

    ``key`` (= ``name``) is the key path, for example ``frames[0].signals[2].divisor``.
    """

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(key, reason)
        self.key = key
