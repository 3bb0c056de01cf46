"""Child processes that never outlive their parent: the demo's model_node, the tests' nodes.

``start`` asks the kernel (Linux ``prctl(PR_SET_PDEATHSIG)``) to SIGKILL the child when the process
that started it dies, however it dies (SIGKILL, a ``timeout`` command, a crash), so a ``replay --loop``
or a ``model_node`` cannot keep running after a killed test run or demo. ``stop`` ends a child the
way Ctrl-C would (SIGINT, clean rclpy shutdown), then SIGKILL after a grace period.
"""
from __future__ import annotations

import contextlib
import ctypes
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
    either (exit 130, its children stopped, no half-written output)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.default_int_handler)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Block SIGINT and SIGTERM in this thread; a signal that came meanwhile is handled on exit. A process
    started meanwhile inherits the mask: it starts with them blocked."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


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
