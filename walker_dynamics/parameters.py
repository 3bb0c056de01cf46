"""What every layer says about its parameters the same way: the handle names, the error of a bad
parameter, the one number check, the declarative ``Spec`` of a node parameter (from which the nodes
declare, validate, print ``--help`` and the docs tables), and the reading of a ROS 2 parameters file
(without rclpy)."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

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


class UnknownParameterError(ParameterError):
    """A parameter was given (params file, ``-p``, overrides) that the node does not declare."""

    def __init__(self, name: str, node_name: str):
        super().__init__(name, f'unknown parameter of {node_name} (a typo?)')


def check_number(error: type[ParameterError], name: str, value,
                 condition: Callable[[float], bool] | None = None, message: str = '') -> None:
    """Raise ``error(name, …)`` unless ``value`` is a finite real number (a bool is not one) for which
    ``condition(value)`` holds (called only once ``value`` is a number); ``message`` says what it must be."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise error(name, f'must be a finite number, got {value!r}')
    if condition is not None and not condition(value):
        raise error(name, f'{message}, got {value!r}')


KINDS = ('float', 'int', 'bool', 'str', 'floats', 'ints')
"""Kinds of a Spec: a number (ints are fine for a float), an integer, true/false, a string, or an array
of numbers/integers (of ``length`` entries)."""
_RANGE = re.compile(r'^(?:(?P<side>>=|>|<=|<) *(?P<bound>\S+)'
                    r'|(?P<open>[(\[]) *(?P<low>[^,]+), *(?P<high>[^)\]]+?) *(?P<close>[)\]]))$')


@dataclass(frozen=True)
class Spec:
    """One parameter of a node, declared, validated, listed by ``--help`` and in the docs from this.

    ``kind`` one of KINDS (arrays: ``length`` entries, None: any); ``default`` None: no default (given in
    the parameters file, or ``unset`` when ``optional``); ``unit`` SI unit of the value ('' none);
    ``range`` of each number, ``'(0, 1000]'``, ``'[1, 10000]'``, ``'> 0'``, ``'>= 0'`` ('' any; a rule
    that needs another parameter is said in ``description`` and checked by the settings it builds);
    ``live``: a change is applied at run time, else it is read-only; ``empty``: a string may be ''.
    """

    name: str
    kind: str
    default: Any
    description: str
    unit: str = ''
    range: str = ''
    live: bool = False
    length: int | None = None
    optional: bool = False
    empty: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f'{self.name}: kind {self.kind!r} is not one of {KINDS}')
        if self.range and not _RANGE.match(self.range):
            raise ValueError(f'{self.name}: range {self.range!r} is not (a, b], [a, b), > a, >= a, ...')

    def check(self, error: type[ParameterError], value: Any) -> Any:
        """``value`` checked (kind, length, range) and converted (ints to float for a float; arrays
        as lists); raises ``error(name, ...)``. None (not set) is refused unless ``optional``."""
        if value is None:
            if self.optional:
                return None
            hint = ' (no default: give it in the parameters file)' if self.default is None else ''
            raise error(self.name, f'is not set{hint}')
        if self.kind in ('float', 'int'):
            return self._number(error, self.name, value)
        if self.kind == 'bool':
            if not isinstance(value, bool):
                raise error(self.name, f'must be true or false, got {value!r}')
            return value
        if self.kind == 'str':
            if not isinstance(value, str) or not (value or self.empty):
                raise error(self.name, f'must be a{"" if self.empty else " non-empty"} string, got {value!r}')
            return value
        items = list(value) if not isinstance(value, (str, bytes)) and isinstance(value, Iterable) else None
        if items is None or (self.length is not None and len(items) != self.length):
            count = f'{self.length} ' if self.length is not None else ''
            raise error(self.name, f'needs {count}{"finite numbers" if self.kind == "floats" else "integers"}, '
                                   f'got {value!r}')
        return [self._number(error, f'{self.name}[{i}]', item, value) for i, item in enumerate(items)]

    def _number(self, error: type[ParameterError], where: str, value: Any, whole: Any = None) -> float | int:
        """One number of the parameter checked against kind and range; ``whole`` the array it is in."""
        shown = value if whole is None else whole
        if self.kind in ('int', 'ints'):
            if isinstance(value, bool) or not isinstance(value, int):
                raise error(self.name, f'must be {"integers" if whole is not None else "an integer"}, got {shown!r}')
        else:
            check_number(error, self.name, value)
            value = float(value)
        if self.range and not in_range(self.range, value):
            raise error(self.name, f'{range_text(self.range)}, got {shown!r}')
        return value


AUTOSTART = Spec('autostart', 'bool', True, 'configure and activate at start-up (false: wait for lifecycle '
                 'transitions on ~/change_state; see "Lifecycle")')
"""The ``autostart`` parameter of the managed nodes."""
PARAMETER_PREFIXES_OF_ROS = ('qos_overrides.',)
"""Parameters rclpy reads itself (QoS overrides), not declared by the node."""


def in_range(text: str, value: float) -> bool:
    """Whether ``value`` lies in the range ``text`` of a Spec."""
    match = _RANGE.match(text)
    if match['side']:
        bound = float(match['bound'])
        return {'>': value > bound, '>=': value >= bound, '<': value < bound, '<=': value <= bound}[match['side']]
    low, high = float(match['low']), float(match['high'])
    return ((low < value) if match['open'] == '(' else (low <= value)) and \
        ((value < high) if match['close'] == ')' else (value <= high))


def range_text(text: str) -> str:
    """What a value outside range ``text`` is told: 'must be > 0', 'must lie in [1, 10000]'."""
    return f'must be {text}' if text[0] in '<>' else f'must lie in {text}'


def spec_text(spec: Spec) -> str:
    """One line about ``spec``: unit, description, range, (read-only)."""
    parts = [spec.unit, spec.description, spec.range and f'range {spec.range}']
    return ', '.join(part for part in parts if part) + ('' if spec.live else ' (read-only)')


def default_text(spec: Spec, default: Any = None) -> str:
    """The default of ``spec`` as --help and the docs show it (``default`` when it has none; 'unset')."""
    value = spec.default if spec.default is not None else default
    return 'unset' if value is None else repr(value)


def help_table(specs: Sequence[Spec], defaults: dict[str, Any] | None = None) -> str:
    """The ``--help`` lines of ``specs``: name, text (unit, description, range), default; ``defaults``
    shows a value for specs without a default (the shipped parameters file's)."""
    width = max(len(spec.name) for spec in specs)
    defaults = defaults or {}
    return '\n'.join(f'  {spec.name:{width}s}  {spec_text(spec)} '
                     f'(default: {default_text(spec, defaults.get(spec.name))})' for spec in specs)


def markdown_table(specs: Sequence[Spec], defaults: dict[str, Any] | None = None) -> str:
    """The docs table of ``specs`` (GitHub markdown): name, kind, default, unit, range, live, meaning."""
    defaults = defaults or {}
    rows = ['| name | type | default | unit | range | at run time | meaning |', '|---|---|---|---|---|---|---|']
    for spec in specs:
        kind = f'{spec.kind}[{spec.length}]' if spec.length else spec.kind
        cells = (f'`{spec.name}`', kind, f'`{default_text(spec, defaults.get(spec.name))}`', spec.unit or '—',
                 spec.range or '—', 'live' if spec.live else 'read-only', spec.description.replace('|', '\\|'))
        rows.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(rows)


def check_all(error: type[ParameterError], specs: Iterable[Spec], values: dict[str, Any]) -> dict[str, Any]:
    """name -> value of every spec, each checked (``Spec.check``); raises ``error`` naming the first bad one."""
    return {spec.name: spec.check(error, values.get(spec.name)) for spec in specs}


class ParamsFileError(ValueError):
    """A ROS 2 parameters file that cannot be used: unreadable, not YAML, not a mapping of node
    sections, or without a section for the node; the message names the file."""


WILDCARD_SECTIONS = ('/**', '**')
"""Section names of a parameters file that apply to every node."""


def read_params_files(paths: Sequence[str | Path], node_name: str) -> dict[str, Any]:
    """The parameters that ROS 2 parameters files (``--params-file`` each, in this order) give node
    ``node_name``, flat (``model.mu``, ``left_handle.mounting_rotation``; nested mappings name parameters
    joined with dots), as rcl gives them to the node: of the sections ``/**``, ``node_name`` (=
    ``/node_name``) and ``/**/node_name``, each holding ``ros__parameters``, rcl keeps one per section
    name, in the order the names first appear in the files; a later file updates the values of a
    section; then the sections apply in that order, a later one overriding. So a ``/**`` first met in
    a later file than ``node_name`` overrides it. Raises ParamsFileError (a file without any section
    for the node is one)."""
    sections: dict[str, dict[str, Any]] = {}
    for path in paths:
        for name, values in _node_sections(path, node_name):
            sections.setdefault(name, {}).update(values)
    return {name: value for values in sections.values() for name, value in values.items()}


def read_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """The parameters one ROS 2 parameters file gives node ``node_name`` (``read_params_files``)."""
    return read_params_files([path], node_name)


def _node_sections(path: str | Path, node_name: str) -> list[tuple[str, dict[str, Any]]]:
    """(section name with a leading '/', its flat parameters) of each section of file ``path`` that
    applies to ``node_name``, in file order; raises ParamsFileError."""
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
    out = []
    for key in sections:
        section = data[key]
        if not isinstance(section, dict) or not isinstance(section.get('ros__parameters'), dict):
            raise ParamsFileError(f'{path}: section {key} holds no ros__parameters mapping')
        out.append(('/' + key.lstrip('/'), _flat(section['ros__parameters'])))
    return out


def _flat(mapping: dict, prefix: str = '') -> dict[str, Any]:
    """Nested parameter mappings as one flat mapping, names joined with dots."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f'{prefix}{key}'
        out.update(_flat(value, name + '.') if isinstance(value, dict) else {name: value})
    return out
