"""Helpers of the batch fault tests: the processes a run leaves (from /proc), staging folders, and task
functions that local pool workers import by name (a spawned worker cannot take a test's closure)."""
import os
import signal
import time
from pathlib import Path


def children(pid: int) -> list[int]:
    """The live descendants of process ``pid`` (Linux /proc), zombies excluded."""
    parents = {}
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / 'stat').read_text().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if fields[0] != 'Z':
                parents[int(entry.name)] = int(fields[1])
    out, frontier = [], {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier}
        out += sorted(frontier)
    return out


def pool_workers(pid: int) -> list[int]:
    """The worker processes of the local pools of process ``pid`` (not their resource tracker)."""
    workers = []
    for child in children(pid):
        try:
            if b'spawn_main' in (Path('/proc') / str(child) / 'cmdline').read_bytes():
                workers.append(child)
        except OSError:
            pass
    return workers


def alive(pids) -> list[int]:
    """Those of ``pids`` still running, after up to 10 s for them to go (zombies do not count)."""
    deadline = time.monotonic() + 10.0
    while True:
        left = []
        for pid in pids:
            try:
                if (Path('/proc') / str(pid) / 'stat').read_text().rsplit(')', 1)[1].split()[0] != 'Z':
                    left.append(pid)
            except OSError:
                pass
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.1)


def partial_folders(root: Path) -> list[Path]:
    """The staging folders of offline runs under ``root``."""
    return sorted(root.rglob('.offline-partial-*'))


def wait_for(predicate, timeout: float = 120.0, step: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout`` s passed (a bound for a hung run, not a timing)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(step)
    return True


def die_on(task: str) -> str:
    """A task that kills its own worker process when it is ``'die'`` (as the kernel's OOM killer would)."""
    if task == 'die':
        os.kill(os.getpid(), signal.SIGKILL)
    return task.upper()


def die_once(marker: str, task: str) -> str:
    """A task whose first try kills its worker (the file ``marker`` remembers it), the second returns."""
    if task == 'die' and not os.path.exists(marker):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return task.upper()
