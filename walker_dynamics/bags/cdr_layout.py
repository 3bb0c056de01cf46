"""CDR message layouts derived from the message definitions (ROS-free): the one source of every fast
encoder and decoder of the package (``bags.cdr``, ``bags.bulk``, ``interface.messages``,
``interface.lookahead_messages``).

``message_layout(definitions, msgtype, shape)`` flattens a message definition into its leaves (named
by their path: ``header.stamp.sec``, ``poses[2].pose.position.x``, ``len(poses)`` for a sequence's
count; an array or sequence of a primitive type is one leaf of n values, ``pose.covariance``, and so
is a sequence of messages made of one primitive type, ``points[:].(x,y,z)`` of n × 3 values) with
their offsets in the serialized bytes, by the rules of XCDR1 as rmw_fastrtps/cyclonedds write it:
little endian, a 4-byte encapsulation header (leaf ``encapsulation``), each primitive aligned to its
size relative to the payload after that header; a string is a uint32 length including the NUL, the UTF-8 bytes and the
NUL; a sequence is its uint32 count, then its elements; an array only its elements. Strings and
sequence lengths vary from one message to the next, so a layout is made for one ``shape``: a mapping of
field paths to a string's text (a constant of the layout) or its length in bytes (a variable), a
sequence's count or a list of its elements' shapes (strings, or mappings relative to the element); a
string not named is '' and a sequence not named is empty.

``definitions`` is a function from a type name (``pkg/msg/Name``) to its fields in the form of
rosbags' type store (``typestore_definitions``; ``interface.message_definitions`` gives rclpy's own in the
same form). A ``Packer`` sets every numeric leaf, either as a constant or as an argument, or refuses
at its construction: a changed definition stops the encoder at start-up instead of writing wrong
bytes; ``CdrLayout.check`` does the same for a decoder's expectations.
"""
from __future__ import annotations

import functools
import operator
import struct
from collections import Counter
from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np
from rosbags.interfaces import Nodetype

Definitions = Callable[[str], Sequence[tuple[str, tuple]]]
"""Type name → its fields as rosbags' ``Typestore.fielddefs[name][1]``: (name, (Nodetype, details))."""
PAYLOAD = 4
"""Bytes of the encapsulation header before the CDR payload (alignment counts from there)."""
LITTLE_ENDIAN_HEADER = b'\x00\x01\x00\x00'
"""The encapsulation header of little-endian CDR (what rclpy writes on x86 and ARM)."""
PRIMITIVES = {'bool': 'B', 'byte': 'B', 'char': 'B', 'uint8': 'B', 'int8': 'b', 'uint16': 'H', 'int16': 'h',
              'uint32': 'I', 'int32': 'i', 'uint64': 'Q', 'int64': 'q', 'float32': 'f', 'float64': 'd'}
"""struct code of each primitive type of a definition (a bool is one byte, 0 or 1)."""


class LayoutError(ValueError):
    """A message definition is not what an encoder or decoder was written for (or a shape is wrong)."""


class Leaf(NamedTuple):
    """One struct argument of a layout: its path, struct code ('d', 'I', '12s': a string with its
    length prefix), offset in the serialized bytes and, for strings of a known text and sequence
    counts, its value."""

    name: str
    code: str
    offset: int
    value: object = None


def typestore_definitions(typestore) -> Definitions:
    """The definitions of a rosbags type store (e.g. ``get_typestore(Stores.ROS2_JAZZY)``)."""
    return lambda msgtype: typestore.fielddefs[msgtype][1]


def cdr_string(text: str) -> bytes:
    """A CDR string as one struct argument (code ``{len}s``): uint32 length including the NUL, bytes, NUL."""
    data = text.encode('utf-8') + b'\x00'
    return struct.pack('<I', len(data)) + data


class CdrLayout:
    """The leaves of one message shape, compiled into a ``struct.Struct`` and a numpy dtype."""

    def __init__(self, msgtype: str, leaves: Sequence[Leaf], size: int):
        self.msgtype, self.leaves, self.size = msgtype, tuple(leaves), size
        self.names = tuple(leaf.name for leaf in self.leaves)
        self.offsets = {leaf.name: leaf.offset for leaf in self.leaves}
        self.codes = {leaf.name: leaf.code for leaf in self.leaves}

    def format(self, order: str = '<') -> str:
        """The struct format (byte order ``order``) of the leaves with their padding."""
        parts, at = [order], 0
        for leaf in self.leaves:
            if leaf.offset > at:
                parts.append(f'{leaf.offset - at}x')
            parts.append(leaf.code)
            at = leaf.offset + _size(leaf.code)
        if self.size > at:
            parts.append(f'{self.size - at}x')
        return ''.join(parts)

    def dtype(self) -> np.dtype:
        """A little-endian numpy dtype with one field per leaf (named as the leaf) at its offset."""
        return np.dtype({'names': list(self.names), 'formats': [_numpy_code(leaf.code) for leaf in self.leaves],
                         'offsets': [leaf.offset for leaf in self.leaves], 'itemsize': self.size})

    def check(self, names: Sequence[str]) -> CdrLayout:
        """This layout, or LayoutError unless its leaves are ``names`` in this order (what a decoder reads)."""
        if tuple(names) != self.names:
            raise LayoutError(f'{self.msgtype}: fields {list(self.names)}, not the expected {list(names)}')
        return self

    def packer(self, arguments: Sequence[str], constants: Mapping[str, object] = {}) -> Packer:
        """The encoder of messages of this shape; see Packer."""
        return Packer(self, arguments, constants)


class Packer:
    """Encodes messages of one layout from ``arguments`` (leaf names, in the order their values are
    given); ``constants`` sets the other numeric leaves (a leaf or, with a sequence of values, an
    array's elements: ``'pose.covariance': 36 values``). Every numeric leaf must be set exactly once,
    else LayoutError at construction; strings of a known text and counts come from the layout.

    The constant bytes between two arguments (padding included) are packed once, as one struct
    argument: a message is one ``struct.pack`` of a few arguments."""

    def __init__(self, layout: CdrLayout, arguments: Sequence[str], constants: Mapping[str, object] = {}):
        fixed = {layout.names[0]: LITTLE_ENDIAN_HEADER}
        fixed.update((leaf.name, leaf.value) for leaf in layout.leaves if leaf.value is not None)
        fixed.update(constants)
        given = [*fixed, *arguments]
        counts = Counter(given)
        unknown = sorted(set(counts) - set(layout.names))
        twice = sorted(name for name, count in counts.items() if count > 1)
        unset = [name for name in layout.names if name not in counts]
        if unknown or twice or unset:
            raise LayoutError(f'{layout.msgtype}: the encoder does not match the definition: '
                              f'unknown fields {unknown}, set twice {twice}, not set {unset}')
        self.layout, self.size, self._arguments = layout, layout.size, tuple(arguments)
        values: list = []
        for leaf in layout.leaves:
            width, value = _width(leaf.code), fixed.get(leaf.name, b'' if leaf.code.endswith('s') else 0)
            if _is_run(leaf.code):
                value = list(value) if leaf.name in fixed else [0] * width
                if len(value) != width:
                    raise LayoutError(f'{layout.msgtype}: {leaf.name} has {width} values, not {len(value)}')
                values += value
            else:
                values.append(value)
        template = self._template = struct.pack(layout.format(), *values)
        leaves = {leaf.name: leaf for leaf in layout.leaves}
        start, first = {}, 0                  # each argument's first value in ``values`` of pack
        for name in self._arguments:
            start[name], first = first, first + _width(leaves[name].code)
        parts, blobs, order, at = ['<'], [], [], 0
        for leaf in sorted((leaves[name] for name in self._arguments), key=lambda leaf: leaf.offset):
            if leaf.offset > at:
                parts.append(f'{leaf.offset - at}s')
                order.append(-1 - len(blobs))
                blobs.append(template[at:leaf.offset])
            parts.append(leaf.code)
            order.extend(range(start[leaf.name], start[leaf.name] + _width(leaf.code)))
            at = leaf.offset + _size(leaf.code)
        if self.size > at:
            parts.append(f'{self.size - at}s')
            order.append(-1 - len(blobs))
            blobs.append(template[at:])
        self.struct = struct.Struct(''.join(parts))
        self._blobs = tuple(reversed(blobs))        # values + blobs: blob k at index -1 - k
        index = [k if k >= 0 else first + len(blobs) + k for k in order]
        self._order = operator.itemgetter(*index) if len(index) > 1 else lambda row: (row[index[0]],)

    @functools.lru_cache(maxsize=None)
    def _dtype(self) -> np.dtype:
        return self.layout.dtype()

    def pack(self, values: tuple) -> bytes:
        """One message: ``values`` of the arguments, in their order (a tuple; an argument of n values
        gives its n values in a row)."""
        return self.struct.pack(*self._order(values + self._blobs))

    def pack_rows(self, columns: Sequence) -> np.ndarray:
        """Many messages: per argument a 1-D array (one value per message; of n values: rows of n)
        or a scalar (the same in every message); their bytes, one uint8 row of ``size`` bytes per message."""
        if len(columns) != len(self._arguments):
            raise ValueError(f'{len(columns)} columns for {len(self._arguments)} arguments')
        count = max((len(c) for c in columns if isinstance(c, np.ndarray)), default=1)
        rows = np.tile(np.frombuffer(self._template, np.uint8), count)     # padding bytes included
        table = rows.view(self._dtype())
        for name, column in zip(self._arguments, columns):
            table[name] = column
        return rows.reshape(count, self.size)


def message_layout(definitions: Definitions, msgtype: str, shape: Mapping[str, object] = {}) -> CdrLayout:
    """The layout of ``msgtype`` in the given ``shape`` (module doc)."""
    leaves: list[Leaf] = [Leaf('encapsulation', '4s', 0)]
    used: set[str] = set()
    end = _message(definitions, msgtype, '', dict(shape), leaves, PAYLOAD, used)
    unknown = sorted(set(_shape_paths(shape)) - used)
    if unknown:
        raise LayoutError(f'{msgtype}: no such string or sequence field {unknown}')
    return CdrLayout(msgtype, leaves, end)


def _message(definitions, msgtype, prefix, shape, leaves, at, used) -> int:
    """Append the leaves of one message; returns the offset after it."""
    try:
        fields = definitions(msgtype)
    except (KeyError, LookupError) as error:
        raise LayoutError(f'no definition of message type {msgtype}: {error}') from None
    for name, (kind, detail) in fields:
        at = _field(definitions, kind, detail, prefix + name, shape, leaves, at, used)
    return at


def _field(definitions, kind, detail, path, shape, leaves, at, used) -> int:
    if kind == Nodetype.NAME:
        return _message(definitions, detail, path + '.', shape, leaves, at, used)
    if kind == Nodetype.BASE:
        return _base(detail[0], path, shape, leaves, at, used)
    (inner_kind, inner), bound = detail
    if kind == Nodetype.ARRAY:
        elements = [None] * bound
    else:
        spec = shape.get(path, 0)
        used.add(path)
        elements = [None] * spec if isinstance(spec, int) else list(spec)
        at = _primitive('I', f'len({path})', leaves, at, len(elements))
    if elements and inner_kind == Nodetype.BASE and inner[0] != 'string':
        return _run(PRIMITIVES.get(inner[0]), len(elements), path, leaves, at)
    laid: dict[tuple, tuple] = {}     # (element shape, alignment phase) → its leaves and fields used, relative
    for i, element in enumerate(elements):
        item = f'{path}[{i}]'
        if inner_kind != Nodetype.NAME:
            if element is not None:
                shape[item] = element
            at = _field(definitions, inner_kind, inner, item, shape, leaves, at, used)
            continue
        key = (repr(element), (at - PAYLOAD) % 8)
        if key not in laid:       # lay out the element once per shape and phase, then copy it
            mine, uses = [], set()
            sub = {f'{item}.{name}': value for name, value in (element or {}).items()}
            end = _message(definitions, inner, item + '.', sub, mine, at, uses)
            unknown = sorted(set(_shape_paths(element or {}, item + '.')) - uses)
            if unknown:
                raise LayoutError(f'{path}: no such string or sequence field {unknown}')
            laid[key] = ([(leaf.name.replace(item, '\0', 1), leaf.code, leaf.offset - at, leaf.value)
                          for leaf in mine], end - at)
        relative, size = laid[key]
        run = _message_run(relative, size) if i == 0 and all(e is None for e in elements) else None
        if run is not None:              # n messages of k values of one primitive type: one leaf
            code, fields = run
            return _run(code, len(elements) * len(fields), f'{path}[:].({",".join(fields)})', leaves, at)
        leaves.extend(Leaf(name.replace('\0', item, 1), code, at + offset, value)
                      for name, code, offset, value in relative)
        at += size
    return at


def _base(typename, path, shape, leaves, at, used) -> int:
    if typename == 'string':
        text = shape.get(path, '')
        used.add(path)
        data = cdr_string(text) if isinstance(text, str) else None
        length = len(data) if data is not None else 4 + int(text) + 1
        at = _align(at, 4)
        leaves.append(Leaf(path, f'{length}s', at, data))
        return at + length
    code = PRIMITIVES.get(typename)
    if code is None:
        raise LayoutError(f'{path}: type {typename} has no CDR layout here')
    return _primitive(code, path, leaves, at)


def _primitive(code, path, leaves, at, value=None) -> int:
    size = _size(code)
    at = _align(at, size)
    leaves.append(Leaf(path, code, at, value))
    return at + size


def _run(code, count, name, leaves, at) -> int:
    """Append ``count`` values of a primitive ``code`` as one leaf."""
    if code is None:
        raise LayoutError(f'{name}: a type that has no CDR layout here')
    at = _align(at, _size(code))
    leaves.append(Leaf(name, f'{count}{code}', at))
    return at + count * _size(code)


def _message_run(relative, size):
    """(code, field names) if an element's leaves are k primitives of one code, in a row from its start."""
    codes = {code for _, code, _, value in relative}
    if len(codes) != 1 or any(value is not None for *_, value in relative):
        return None
    (code,) = codes
    pad = relative[0][2]                 # the first element's alignment (the others follow without)
    if code not in PRIMITIVES.values() or [offset for _, _, offset, _ in relative] != \
            [pad + k * _size(code) for k in range(len(relative))] or size != pad + len(relative) * _size(code):
        return None
    return code, [name[2:] for name, *_ in relative]      # '\0.x' → 'x'


def _align(at: int, size: int) -> int:
    return at + (-(at - PAYLOAD) % size)


def _shape_paths(shape: Mapping, prefix: str = '') -> list[str]:
    """The paths ``shape`` names (the elements given as mappings are checked where they are laid out)."""
    paths = []
    for key, value in shape.items():
        paths.append(prefix + key)
        if isinstance(value, (list, tuple)):
            paths += (f'{prefix}{key}[{i}]' for i, element in enumerate(value) if not isinstance(element, Mapping))
    return paths


@functools.lru_cache(maxsize=None)
def _size(code: str) -> int:
    return struct.calcsize('<' + code)


def _is_run(code: str) -> bool:
    """Whether a leaf holds n values of a primitive ('36d'; a string '9s' is one value)."""
    return not code.endswith('s') and bool(code[:-1])


@functools.lru_cache(maxsize=None)
def _width(code: str) -> int:
    """Values of a leaf: n for a run ('36d'), else 1."""
    return int(code[:-1]) if _is_run(code) else 1


@functools.lru_cache(maxsize=None)
def _numpy_code(code: str):
    if code.endswith('s'):
        return f'S{code[:-1]}'
    base = np.dtype('<' + code[-1])
    return np.dtype((base, (_width(code),))) if _is_run(code) and _width(code) > 1 else base
