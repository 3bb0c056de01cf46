"""The one switch between compiled and interpreted kernels, on numba's public API only.

Every float kernel of the package (the model's terms, loads, contact rules, KKT solve and integrator,
the runner's rules and loop, the bulk bag codecs) is plain Python decorated with :func:`kernel`. With
numba installed it is ``numba.njit(cache=True)``: compiled once, then loaded from a cache; with
``NUMBA_DISABLE_JIT=1`` (or without numba) the very same function runs interpreted, the reference the
tests compare the compiled kernels with.

The cache. numba keys a cached kernel by the path and time stamp of its source file, and checks only
that file. So each kernel is compiled from a copy of its module written once into ``SOURCE_COPY`` (its
code object names that copy as its file), in ``CACHE_DIR``, a folder named after a hash of numba's
version and every kernel source: every copy of the same sources (the source tree, a pip or colcon
install) finds the same cache entries; a changed source or another numba is a new folder, never a
stale entry; and the folder is the user's, so a read-only install caches too. numba puts the entries
beside the copy (``__pycache__``), or under ``NUMBA_CACHE_DIR`` when the user sets it.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import time
import types
from pathlib import Path

try:
    import numba
except ImportError:  # pragma: no cover - numba is a runtime dependency; this keeps the reference runnable
    numba = None

_PACKAGE = Path(__file__).resolve().parent.parent
KERNEL_SOURCES = ('kernels', 'model', 'engine', 'bags')
"""Where the kernels live, relative to the package: the cache key hashes every .py file there."""


def _sources() -> list[Path]:
    return [source for name in KERNEL_SOURCES for source in sorted((_PACKAGE / name).glob('*.py'))]


def _digest() -> str:
    digest = hashlib.sha256(numba.__version__.encode() if numba is not None else b'')
    for source in _sources():
        digest.update(f'{source.parent.name}/{source.name}'.encode() + b'\0' + source.read_bytes())
    return digest.hexdigest()[:16]


SOURCES_DIGEST = _digest()
"""Hash of numba's version and every kernel source file."""
CACHE_DIR = Path(os.environ.get('WALKER_DYNAMICS_CACHE') or Path(
    os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache') / 'walker_dynamics') / f'kernels-{SOURCES_DIGEST}'
"""Where the compiled kernels are cached."""
SOURCE_COPY = CACHE_DIR / 'sources'
"""The copy of the kernel sources that the kernels are compiled from (the module doc)."""
STALE_AFTER = 86400.0
"""s: caches of other kernel sources unused for this long are removed when a new one is made."""
COMPILED = numba is not None and not numba.config.DISABLE_JIT
"""True when the kernels run as machine code (numba present and NUMBA_DISABLE_JIT unset)."""
OPTIONS = {'nogil': True, 'error_model': 'numpy'}
"""numba.njit's options of every kernel. error_model='numpy': a float division by zero gives ±inf/NaN
(caught as a non-finite result) instead of a branch per division; every division of the kernels has a
guarded denominator."""


def _prune() -> None:
    """Remove the caches of other kernel sources that nothing used for STALE_AFTER (old versions)."""
    if CACHE_DIR.exists() or not CACHE_DIR.parent.is_dir():
        return
    for old in CACHE_DIR.parent.glob('kernels-*'):
        try:
            if time.time() - old.stat().st_mtime > STALE_AFTER:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            pass


def _copy_sources() -> dict[str, str]:
    """{source file: its copy in SOURCE_COPY}, each copy written once (linked into place whole, so that
    concurrent processes never rewrite one: its time stamp is part of numba's cache key); {} where the
    cache folder is not writable (numba then caches beside the sources, if it can)."""
    copies = {}
    try:
        for source in _sources():
            copy = SOURCE_COPY / source.parent.name / source.name
            if not copy.is_file():
                copy.parent.mkdir(parents=True, exist_ok=True)
                partial = copy.with_name(f'.{copy.name}.{os.getpid()}')
                partial.write_bytes(source.read_bytes())
                try:
                    os.link(partial, copy)
                except FileExistsError:
                    pass
                finally:
                    partial.unlink()
            copies[str(source)] = str(copy)
    except OSError:
        return {}
    return copies


if COMPILED:
    _prune()
    _COPIES = _copy_sources()


def _from_copy(function):
    """``function`` with its code naming its module's copy in SOURCE_COPY as its file (same code, globals,
    defaults and names), or ``function`` itself if it has no copy."""
    copy = _COPIES.get(str(Path(function.__code__.co_filename).resolve()))
    if copy is None:
        return function
    moved = types.FunctionType(function.__code__.replace(co_filename=copy), function.__globals__,
                               function.__name__, function.__defaults__, function.__closure__)
    moved.__qualname__, moved.__doc__, moved.__kwdefaults__ = (function.__qualname__, function.__doc__,
                                                               function.__kwdefaults__)
    return moved


INLINE_LINES = 30
"""A kernel of at most this many lines of code is inlined into the kernels that call it (numba's
``forceinline``: LLVM's always-inline), as a C compiler inlines a small static function: a call passes
its tuples as tens of scalars. Larger kernels are called."""


def kernel(function):
    """``function`` compiled by ``numba.njit`` (nopython, cached, GIL released), or unchanged."""
    if not COMPILED:
        return function
    small = len({line for *_, line in function.__code__.co_lines() if line}) <= INLINE_LINES
    return numba.njit(cache=True, forceinline=small, **OPTIONS)(_from_copy(function))


def one_form(compiled, *arguments):
    """The kernel ``compiled`` for the types of ``arguments`` only (compiled now or loaded from the cache):
    called with other types it raises TypeError instead of compiling a variant (seconds on a call path),
    so its caller need not check dtypes, layouts and flags in Python. ``compiled`` itself if interpreted."""
    if not COMPILED:
        return compiled
    return numba.njit([tuple(numba.typeof(a) for a in arguments)], cache=True, **OPTIONS)(compiled.py_func)


@kernel
def copy_into(out, values) -> None:
    """``out[i] = values[i]`` for every i of ``values`` (1-D arrays): a kernel's ``out[:] = values``
    compiles numba's shape-mismatch message, string formatting (~4 s CPU, once a process); this does not."""
    for i in range(len(values)):
        out[i] = values[i]
