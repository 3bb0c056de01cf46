"""Child processes that never outlive their parent: the demo's model_node, the tests' nodes.

``start`` asks the kernel (Linux ``prctl(PR_SET_PDEATHSIG)``) to SIGKILL the child when the process
that started it dies, however it dies (SIGKILL, a ``timeout`` command, a crash), so a ``replay --loop``
or a ``model_node`` cannot keep running after a killed test run or demo. ``stop`` ends a child the
way Ctrl-C would (SIGINT, clean rclpy shutdown), then SIGKILL after a grace period.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import signal
import subprocess
import sys
from typing import Any, Callable, Iterator, Optional, Sequence

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that stop a process cleanly (Ctrl-C, ``kill``): what ``stop`` sends, what the nodes and
tools handle, and what they hold while they commit outputs."""
PR_SET_PDEATHSIG = 1
"""prctl option: the signal the kernel sends a process when its parent dies (linux/prctl.h)."""


def _parent_death_hook() -> Optional[Callable[[], None]]:
    """A ``preexec_fn`` that sets the parent-death signal (Linux only; None elsewhere).

    libc's ``prctl`` is looked up here, in the parent, so the hook run between fork and exec only
    calls it (no dlopen or lock there, safe with the threads rclpy starts).
    """
    if not sys.platform.startswith('linux'):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def hook() -> None:
        """Runs in the child between fork and exec."""
        prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:  # the parent died before prctl: nobody would kill us later
            os._exit(1)
        _default_stop_signals()
    return hook


def _default_stop_signals() -> None:
    """SIGINT and SIGTERM at their defaults and unblocked in the child (exec keeps an ignored signal and the
    mask): ``stop`` relies on them, whatever the parent inherited (a shell's background job ignores SIGINT;
    in the full test suite the children of its process sat out SIGINT until SIGKILL)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_DFL)


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux; elsewhere nothing): for a
    worker that a pool started (``multiprocessing`` runs no ``preexec_fn``)."""
    if sys.platform.startswith('linux'):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))


def interrupt_on_stop_signals() -> None:
    """SIGINT and SIGTERM both raise KeyboardInterrupt in this process's main thread, also when it was
    started with SIGINT ignored or blocked (a shell's background job): a tool ends the same way on
    either (exit 130, its children stopped, no half-written output), until ``outputs_committed``."""
    global _committed, _pending
    _committed = _pending = False
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    for signum in STOP_SIGNALS:
        signal.signal(signum, _interrupt)


_committed = False
"""Whether this run's outputs are complete (``outputs_committed``): a stop signal then changes nothing."""
_held = 0
"""How many ``signals_held`` blocks are open: a stop signal waits for the last to close."""
_pending = False
"""Whether a stop signal came while held (raised as KeyboardInterrupt when the last hold ends)."""


def _interrupt(signum: int, frame: object) -> None:
    """The stop signals' handler of a tool: KeyboardInterrupt, deferred while held, none once committed."""
    global _pending
    if _committed:
        return
    if _held:
        _pending = True
        return
    raise KeyboardInterrupt


def outputs_committed() -> None:
    """The run's outputs are complete: a stop signal from now on is ignored and the run ends with its own
    exit code (a finished run is never reported interrupted)."""
    global _committed
    _committed = True


def command(main: Callable[[Optional[Sequence[str]]], int]) -> Callable[[Optional[Sequence[str]]], int]:
    """A tool's ``main(argv) -> exit code`` as a command. Run as one (``argv`` None: the console script,
    ``python -m``) it leaves SIGINT and SIGTERM ignored when it returns (the interpreter's exit restores
    the default handler of a signal it handled, not of an ignored one: a late stop signal killed a
    finished run, exit -15) and exits with main's code. Called in-process (argv given) it restores the
    handlers it found."""
    @functools.wraps(main)
    def run(argv: Optional[Sequence[str]] = None) -> int:
        handlers = [signal.getsignal(signum) for signum in STOP_SIGNALS]
        try:
            return main(argv)
        finally:
            for signum, handler in zip(STOP_SIGNALS, handlers):
                signal.signal(signum, signal.SIG_IGN if argv is None else handler)
            if argv is None:
                # CPython exits by SIGINT (-2, not 130) once a KeyboardInterrupt left code that an extension
                # ran through PyRun_String (seen in interrupted imports), even if caught later: running a
                # statement through the public PyRun_SimpleString clears that mark, so main's code stands
                ctypes.pythonapi.PyRun_SimpleString(b'pass')
    return run


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Block SIGINT and SIGTERM in this thread and defer a tool's KeyboardInterrupt (``_interrupt``; the
    kernel may hand a signal to another thread) until the block ends. A process started meanwhile
    inherits the mask: it starts with them blocked."""
    global _held, _pending
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    _held += 1
    try:
        yield
    finally:
        _held -= 1
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        if not _held and _pending:
            _pending = False
            if not _committed:
                raise KeyboardInterrupt


def start(command: Sequence[str], **popen_kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(command, **popen_kwargs)`` whose child is SIGKILLed when this process dies."""
    return subprocess.Popen(list(command), preexec_fn=_parent_death_hook(), **popen_kwargs)


def stop(process: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT (as Ctrl-C), wait up to ``timeout`` s, then SIGKILL; returns the exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode
