"""The one switch between compiled and interpreted kernels.

Every float kernel of the package (the model's terms, loads, contact rules, KKT solve and integrator,
the runner's rules and loop, the bulk bag codecs) is plain Python decorated with :func:`kernel`. With
numba installed they are compiled by ``numba.njit`` once and then loaded from a cache; with
``NUMBA_DISABLE_JIT=1`` (or without numba) the very same functions run interpreted, which is the
reference the tests compare the compiled kernels with.

The cache is ``CACHE_DIR``: ``$WALKER_DYNAMICS_CACHE`` or the per-user cache directory
(``$XDG_CACHE_HOME`` or ``~/.cache``)/walker_dynamics, in a subdirectory named after a hash of every
kernel source file, which is also the freshness stamp of each entry. So a read-only install still
caches; every copy of the same sources (the source tree, a pip or colcon install) shares one compiled
cache; and a changed kernel is never served from a stale cache (numba itself checks only the calling
function's own file, by time stamp). ``NUMBA_CACHE_DIR``, when set, wins (numba's own setting).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import time
from pathlib import Path

try:
    import numba
except ImportError:  # pragma: no cover - numba is a runtime dependency; this keeps the reference runnable
    numba = None

_PACKAGE = Path(__file__).resolve().parent.parent
KERNEL_SOURCES = ('model', 'engine', 'bags')
"""Where the kernels live, relative to the package: the cache key hashes every .py file there."""


def _digest() -> str:
    digest = hashlib.sha256()
    for name in KERNEL_SOURCES:
        path = _PACKAGE / name
        for source in sorted(path.glob('*.py')) if path.is_dir() else [path]:
            digest.update(source.name.encode() + b'\0' + source.read_bytes())
    return digest.hexdigest()[:16]


SOURCES_DIGEST = _digest()
"""Hash of every kernel source file."""
CACHE_DIR = Path(os.environ.get('WALKER_DYNAMICS_CACHE') or Path(
    os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache') / 'walker_dynamics') / f'kernels-{SOURCES_DIGEST}'
"""Where the compiled kernels are cached."""
STALE_AFTER = 86400.0
"""s: caches of other kernel sources unused for this long are removed when a new one is made."""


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


_prune()


if numba is not None:
    from numba.core import caching

    class _KernelLocator(caching._CacheLocator):
        """numba cache locator of this package's kernels: CACHE_DIR/<module path>, stamped by the sources' hash."""

        def __init__(self, py_func, relative: Path):
            self._lineno = py_func.__code__.co_firstlineno
            self._path = CACHE_DIR / relative.parent / relative.stem

        def get_cache_path(self) -> str:
            return str(self._path)

        def get_source_stamp(self) -> str:
            return SOURCES_DIGEST

        def get_disambiguator(self) -> str:
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func, py_file):
            try:
                relative = Path(py_file).resolve().relative_to(_PACKAGE)
            except ValueError:
                return None                      # not a kernel of this package: numba's own locators
            self = cls(py_func, relative)
            try:
                self.ensure_cache_path()
            except OSError:
                return None                      # no writable cache directory: numba's own fallbacks
            return self

    _LOCATORS = getattr(getattr(caching, 'CacheImpl', None), '_locator_classes', None)
    if _LOCATORS is not None and not os.environ.get('NUMBA_CACHE_DIR') and _KernelLocator not in _LOCATORS:
        _LOCATORS.insert(0, _KernelLocator)

COMPILED = numba is not None and not numba.config.DISABLE_JIT
"""True when the kernels run as machine code (numba present and NUMBA_DISABLE_JIT unset)."""

if COMPILED:
    from numba.core import types
    from numba.core.registry import CPUDispatcher

    class _Kernel(CPUDispatcher):
        """numba's dispatcher, except that a kernel called from another one is compiled for the plain
        types of its arguments: numba would compile one specialisation per literal argument (``-1``,
        ``0``, ``True``, a tuple of ``False``), the same machine code several times over."""

        def get_call_template(self, args, kws):
            return super().get_call_template(tuple(types.unliteral(a) for a in args),
                                             {k: types.unliteral(v) for k, v in kws.items()})


def kernel(function):
    """Compile ``function`` with numba (nopython, cached, GIL released), or return it unchanged."""
    if not COMPILED:
        return function
    # error_model='numpy': a float division by zero gives ±inf/NaN (caught as a non-finite result)
    # instead of a branch per division; every division of the kernels has a guarded denominator.
    dispatcher = _Kernel(py_func=function, locals={}, targetoptions={
        'nopython': True, 'boundscheck': None, 'nogil': True, 'error_model': 'numpy'})
    dispatcher.enable_caching()
    return dispatcher


@kernel
def copy_into(out, values) -> None:
    """``out[i] = values[i]`` for every i of ``values`` (1-D arrays): a kernel's ``out[:] = values``
    compiles numba's shape-mismatch message, string formatting (~4 s CPU, once a process); this does not."""
    for i in range(len(values)):
        out[i] = values[i]
