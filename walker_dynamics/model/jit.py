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

A cold compile costs what numba does per kernel: it links every callee's module into each caller,
optimises the whole tree there and emits its machine code, at every level of the call tree, and gives
every kernel a Python wrapper. So a kernel called from another kernel is compiled as a *twin*
(``kernel``): no Python wrapper, no machine code of its own and no module passes (its code is only
linked into its callers); the kernels that Python calls optimise and emit their whole tree once
(bench/bench_startup.py; bench/bench_model_ab.py: the same results bit for bit). Two exceptions: the
twin of a *standalone* kernel (``kernel(standalone=True)``: the step, which both ``rules.period`` and
``lookahead.predict`` hold) is optimised and emitted once, as a function of its own that its callers
call by symbol, not inline (a cached caller loads it first); a *cold* kernel (``kernel(cold=True)``:
one Python calls rarely, ``rules.reset``) links its tree's code as the twins made it, not optimised
again (``COLD_MODULE_OPT``). The callees' code linked into a library that is made into machine code is
that library's own (internal, under names of its own: ``_internalize``), never bound to another library's
copy; LLVM inlines such a copy called once however large it is.
"""
from __future__ import annotations

import functools
import hashlib
import importlib
import os
import shutil
import time
import uuid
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
            self._py_file = py_file              # numba's warning of an uncachable kernel names it
            try:
                self.ensure_cache_path()
            except OSError:
                return None                      # no writable cache directory: numba's own fallbacks
            return self

    _LOCATORS = getattr(getattr(caching, 'CacheImpl', None), '_locator_classes', None)
    if _LOCATORS is not None and not os.environ.get('NUMBA_CACHE_DIR') and _KernelLocator not in _LOCATORS:
        _LOCATORS.insert(0, _KernelLocator)

INLINE_THRESHOLD = 3000
"""LLVM's inlining threshold for the kernels (numba's default: 275). At 275 a step calls ~30 kernels out of
line, each call passing its tuples as ~20-100 scalars; at 3000 most are inlined: the same results
(inlining changes no floating-point operation), the step ~1.5x faster, the cold compile of model_node's
kernels within ~1 CPU s of 275's (13-16 s either way; it was 2-8 s longer while ``rules.period`` and
``lookahead.predict`` each inlined the whole step, which is now standalone; bench/bench_startup.py,
bench/bench_model_ab.py, issues 16 and 18). It holds for every numba kernel of the process whose code
generator this module creates (the first to compile)."""

COMPILED = numba is not None and not numba.config.DISABLE_JIT
"""True when the kernels run as machine code (numba present and NUMBA_DISABLE_JIT unset)."""

if COMPILED:
    import types as pytypes

    from numba.core import types
    from numba.core.codegen import JITCodeLibrary
    from numba.core.registry import CPUDispatcher, cpu_target

    IN_KERNELS = '.in_kernels'
    """Suffix of the qualified name of a kernel's twin: the copy that other kernels call (``kernel``)."""
    STANDALONE = '.standalone'
    """Suffix of the qualified name of a standalone kernel's twin (``kernel(standalone=True)``)."""
    COLD = '.cold'
    """Suffix of the qualified name of a cold kernel's Python dispatcher (``kernel(cold=True)``)."""
    COLD_MODULE_OPT = 0
    """LLVM level of a cold kernel's module passes: its callees' code is linked in as their twins made it
    (``TWIN_FUNCTION_OPT``), not inlined nor optimised again."""
    CALLS = '+calls'
    """Suffix of a cached library's kind when its code calls standalone twins (``_Library``)."""
    TWIN_FUNCTION_OPT = 1
    """LLVM level of a twin's function passes; its caller that Python calls optimises the whole tree at
    numba's (3). 3 here costs 2-3 s more of a cold compile for no faster code (bench/bench_model_ab.py)."""

    class _Kernel(CPUDispatcher):
        """numba's dispatcher, except that a kernel called from another one is compiled for the plain
        types of its arguments: numba would compile one specialisation per literal argument (``-1``,
        ``0``, ``True``, a tuple of ``False``), the same machine code several times over."""

        def get_call_template(self, args, kws):
            return super().get_call_template(tuple(types.unliteral(a) for a in args),
                                             {k: types.unliteral(v) for k, v in kws.items()})

        def add_overload(self, cres):
            super().add_overload(cres)
            if getattr(cres.library, 'standalone', False):
                qualname = self.py_func.__qualname__[:-len(STANDALONE)]
                cres.library.origin = (self.py_func.__module__, qualname, tuple(cres.signature.args))

    class _PythonKernel(_Kernel):
        """The dispatcher Python calls; inside a kernel its name stands for ``twin`` (``kernel``)."""

        twin = None

        @property
        def _numba_type_(self):
            return types.Dispatcher(self.twin if self.twin is not None else self)

    class _Library(JITCodeLibrary):
        """numba's code library, except that a twin's (``IN_KERNELS``) is only ever linked into its
        callers: never turned into machine code of its own, and optimised only once, whole, in the kernel
        that Python calls (the twin's functions get ``TWIN_FUNCTION_OPT``'s function passes, which shrink
        them for linking, and no module passes). numba emitted machine code for every kernel and ran the
        module passes at every level of the call tree over all the callees' code linked in again.

        A standalone twin's (``STANDALONE``) is emitted as numba does, but never linked into its
        callers: they keep its declaration, which the JIT resolves to its machine code, and list it in
        ``calls``, which their cache entries name so that loading one first loads these (``CALLS``). A
        cold kernel's (``COLD``) gets the twins' function passes and ``COLD_MODULE_OPT``'s module passes."""

        def __init__(self, codegen, name, **kwargs):
            super().__init__(codegen, name, **kwargs)
            self.link_only = name.endswith(IN_KERNELS)
            self.standalone = name.endswith(STANDALONE)
            self.cold = name.endswith(COLD)
            self.origin = None          # a standalone twin's (module, qualname of its kernel, argument types)
            self.calls = []             # the standalone twins' libraries that this code calls by symbol

        def add_linking_library(self, library):
            if getattr(library, 'standalone', False):
                library._ensure_finalized()             # its machine code: this code calls it by symbol
                called = [library]
            else:
                super().add_linking_library(library)
                called = getattr(library, 'calls', ())
            self.calls += [c for c in called if c not in self.calls]

        def _optimize_functions(self, ll_module):
            if not (self.link_only or self.cold):
                super()._optimize_functions(ll_module)
                return
            ll_module.data_layout = self._codegen._data_layout
            for function in ll_module.functions:
                passes, builder = self._codegen._function_pass_manager(opt=TWIN_FUNCTION_OPT)
                passes.run(function, builder)

        def _optimize_final_module(self):
            if self.link_only:
                return
            _internalize(self._final_module)
            if self.cold:
                passes, builder = self._codegen._module_pass_manager(opt=COLD_MODULE_OPT, loop_vectorize=False,
                                                                     slp_vectorize=False)
                passes.run(self._final_module, builder)
            else:
                super()._optimize_final_module()

        def _finalize_final_module(self):
            if not self.link_only:
                super()._finalize_final_module()
                _set_pending_environments()
                return
            self._finalize_dynamic_globals()
            self._verify_declare_only_symbols()
            self._finalized = True

        def serialize_using_object_code(self):
            name, kind, data = (self.serialize_using_bitcode() if self.link_only
                                else super().serialize_using_object_code())
            if not self.calls:
                return name, kind, data
            return name, kind + CALLS, (data, [called.origin for called in self.calls])

        @classmethod
        def _unserialize(cls, codegen, state):
            name, kind, data = state
            if not kind.endswith(CALLS):
                return super()._unserialize(codegen, state)
            data, origins = data
            calls = [_standalone_library(*origin) for origin in origins]    # loaded first: symbols to link to
            self = super()._unserialize(codegen, (name, kind[:-len(CALLS)], data))
            self.calls = calls
            return self

    def _internalize(module) -> None:
        """Make the callees' functions linked into ``module`` (numba's linkonce_odr copies) its own: internal,
        under names of this module's own.

        A copy left weak is a global symbol that the JIT binds to the first library that defined it, so
        a step emitted after a cold kernel called that kernel's unoptimised copies of the functions it
        did not inline (2.9 instead of 1.4 µs a step; issue 16). Internal copies called once are inlined
        as well, however large, as a C compiler treats static functions: the step ~15 % faster, its
        compile ~0.9 s longer; LLVM may change the arguments of those it keeps. Hence the names: MCJIT
        resolves a name to any module loaded that defines it, whatever its linkage, and a weak call of
        the same name elsewhere called such a copy with the arguments it had before (a crash, issue 18)."""
        tag = uuid.uuid4().hex[:16]
        for function in module.functions:
            if not function.is_declaration and function.linkage == llvmlite.binding.Linkage.linkonce_odr:
                function.linkage = 'internal'
                function.name = f'{function.name}.{tag}'

    def _standalone_library(module: str, qualname: str, args: tuple):
        """The library of the standalone twin of kernel ``module.qualname`` for ``args``, compiled or loaded."""
        found = importlib.import_module(module)
        for part in qualname.split('.'):
            found = getattr(found, part)
        found.twin.compile(args)
        return found.twin.overloads[args].library

    import llvmlite.binding

    llvmlite.binding.set_option('walker_dynamics', f'-inline-threshold={INLINE_THRESHOLD}')   # before the codegen
    _CODEGEN = cpu_target.target_context.codegen()
    _CODEGEN._library_class = _Library
    _SET_ENVIRONMENT = _CODEGEN.set_env
    _PENDING = {}

    def _set_environment(name, environment) -> None:
        """numba's ``set_env``, deferred while no machine code holds ``name`` yet (a twin's)."""
        if _CODEGEN._engine.get_global_value_address(name):
            _SET_ENVIRONMENT(name, environment)
        else:
            _PENDING[name] = environment

    def _set_pending_environments() -> None:
        for name in [n for n in _PENDING if _CODEGEN._engine.get_global_value_address(n)]:
            _SET_ENVIRONMENT(name, _PENDING.pop(name))

    _CODEGEN.set_env = _set_environment

    def _twin(function, suffix: str):
        """A copy of ``function`` (same code and globals) named ``<qualname><suffix>``."""
        twin = pytypes.FunctionType(function.__code__, function.__globals__, function.__name__,
                                    function.__defaults__, function.__closure__)
        functools.update_wrapper(twin, function)
        twin.__qualname__ = function.__qualname__ + suffix
        return twin


_OPTIONS = {'nopython': True, 'boundscheck': None, 'nogil': True, 'error_model': 'numpy'}
"""numba.njit's options of every kernel. error_model='numpy': a float division by zero gives ±inf/NaN
(caught as a non-finite result) instead of a branch per division; every division of the kernels has a
guarded denominator."""


def kernel(function=None, *, standalone: bool = False, cold: bool = False):
    """Compile ``function`` with numba (nopython, cached, GIL released), or return it unchanged.

    Compiled, Python calls one dispatcher and other kernels call its twin, a second dispatcher of the
    same function without a Python wrapper whose code is only linked into its callers (``_Library``);
    the two are cached apart. A kernel called both ways compiles once each way. ``standalone``: the
    twin is machine code of its own, optimised once, that its callers call by symbol (for a big tree
    that several kernels hold, called once per long piece of work: the step). ``cold``: the code
    Python calls is not optimised as a whole (for a kernel that runs rarely: half the compile).
    """
    if function is None:
        return functools.partial(kernel, standalone=standalone, cold=cold)
    if not COMPILED:
        return function
    dispatcher = _PythonKernel(py_func=_twin(function, COLD) if cold else function, locals={},
                               targetoptions=dict(_OPTIONS))
    dispatcher.enable_caching()
    dispatcher.twin = _Kernel(py_func=_twin(function, STANDALONE if standalone else IN_KERNELS), locals={},
                              targetoptions={**_OPTIONS, 'no_cpython_wrapper': True, 'no_cfunc_wrapper': True})
    dispatcher.twin.enable_caching()
    return dispatcher


@kernel
def copy_into(out, values) -> None:
    """``out[i] = values[i]`` for every i of ``values`` (1-D arrays): a kernel's ``out[:] = values``
    compiles numba's shape-mismatch message, string formatting (~4 s CPU, once a process); this does not."""
    for i in range(len(values)):
        out[i] = values[i]


def only_form(compiled, *arguments) -> None:
    """Compile the kernel ``compiled`` (or load it from the cache) for the types of ``arguments``, and for
    no other: called with other types it then raises TypeError instead of compiling a variant (seconds
    on a call path), so its caller need not check dtypes, layouts and flags in Python. Compiled only."""
    compiled.compile(tuple(numba.typeof(a) for a in arguments))
    compiled.disable_compile()
