"""Say when the kernels compile: at once, with the expected time and the cache location, then progress.

``announced(what, say)`` wraps code that may compile kernels (a node's start, ``offline``,
``compile_kernels``). Loading from the cache is silent; the first kernel that numba actually compiles
makes ``say`` print one line naming ``what``, how long the last full compile of ``what`` took on this
machine (or ``EXPECTED_S`` before any) and ``jit.CACHE_DIR``, then a progress line every
``PROGRESS_EVERY`` s and a closing one. The duration and the number of compiled signatures are kept
in ``RECORD`` (beside the caches) for the next estimate: the first compile with new kernel sources (a
new, empty cache), or one that compiled more; a later partial compile (a signature or two added to a
full cache) does not make the next full one announce a fraction of its time.
"""
from __future__ import annotations

import contextlib
import json
import threading
import time
from typing import Callable, Iterator

from walker_dynamics.kernels import jit

if jit.COMPILED:
    from numba.core.event import Listener, install_listener
else:
    Listener = object

BAG_RECORDER = 'the bag recorder'
"""What a live recorder (the demo's) announces while its bag writer's kernels compile (an empty cache)."""
EXPECTED_S = {'model_node': 40.0, 'offline': 20.0, BAG_RECORDER: 3.0}
"""s, the compile time assumed before one was measured on this machine (model_node: about 40 s measured
on a 2-core x86 machine with numba 0.58.1 and 0.68.1, bench/bench_startup.py)."""
PROGRESS_EVERY = 3.0
"""s between two progress lines while compiling."""
RECORD = jit.CACHE_DIR.parent / 'compile-times.json'
"""{what: [s, signatures], what + CACHE_KEY: cache} of the last complete compile of each ``what`` (``cache``:
the name of ``jit.CACHE_DIR``, one per kernel sources), for the next estimate; every installed version of
the package shares the file, and those before the cache's entry read [s, signatures] only."""
CACHE_KEY = ' cache'
"""What a ``what`` of RECORD is suffixed with for the kernel cache its compile filled."""
BUILD_COMMAND = 'compile_kernels'
"""The build step that compiles everything in advance (the README's set-up and colcon build run it)."""


def _records() -> dict:
    try:
        return json.loads(RECORD.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {}


def expected(what: str) -> tuple[float, int]:
    """(s, signatures) the compile of ``what`` took last time here; (EXPECTED_S, 0) before any."""
    seconds, count = _records().get(what, (EXPECTED_S.get(what, 30.0), 0))
    return float(seconds), int(count)


class _Announcer(Listener):
    """numba compile-event listener behind ``announced``."""

    def __init__(self, what: str, say: Callable[[str], None]):
        self.what, self.say = what, say
        self.started = None
        self.compiled = 0
        self._depth = 0
        self._last = 0.0
        self._lock = threading.Lock()
        self.seconds, self.count = expected(what)

    def on_start(self, event) -> None:
        with self._lock:
            self._depth += 1
            if self.started is None:
                self.started = self._last = time.monotonic()
                self.say(f'compiling the kernels of {self.what}: about {self.seconds:.0f} s here (first start '
                         f'with these kernel sources), cached in {jit.CACHE_DIR}; `{BUILD_COMMAND}` compiles '
                         'them in advance')

    def on_end(self, event) -> None:
        with self._lock:
            self._depth -= 1
            self.compiled += 1
            now = time.monotonic()
            if now - self._last >= PROGRESS_EVERY:
                self._last = now
                of = f'/~{self.count}' if self.count else ''
                self.say(f'compiling the kernels of {self.what}: {self.compiled}{of} signatures, '
                         f'{now - self.started:.0f} s')


@contextlib.contextmanager
def announced(what: str, say: Callable[[str], None]) -> Iterator[None]:
    """Run the block; if it compiles a kernel, ``say`` so at once and show progress (module doc)."""
    if not jit.COMPILED:
        yield
        return
    announcer = _Announcer(what, say)
    with install_listener('numba:compile', announcer):
        yield
    if announcer.started is not None:
        seconds = time.monotonic() - announcer.started
        say(f'compiled the kernels of {what}: {announcer.compiled} signatures in {seconds:.1f} s')
        records = _records()
        partial = records.get(what + CACHE_KEY) == jit.CACHE_DIR.name and announcer.compiled < announcer.count
        if not partial:            # a signature or two added to a full cache: the full compile stays the estimate
            records[what], records[what + CACHE_KEY] = [round(seconds, 1), announcer.compiled], jit.CACHE_DIR.name
            with contextlib.suppress(OSError):
                RECORD.parent.mkdir(parents=True, exist_ok=True)
                RECORD.write_text(json.dumps(records, indent=1) + '\n', encoding='utf-8')
