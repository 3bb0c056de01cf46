"""output_dir: the ``--out`` directory of ``offline``: checked before any work, the outputs made in a
hidden staging directory and moved in once all are complete (a failure or Ctrl-C leaves it as it was)."""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Iterator

from walker_dynamics.processes import STOP_SIGNALS


OUTPUTS = ('model_output', 'model_output.csv', 'trajectory.png', 'timeline.png', 'summary.txt')
"""What a run writes into ``--out DIR`` (a bag directory, then files)."""


class OutputExistsError(FileExistsError):
    """``--out`` already holds outputs of a run (or is a file); replacing them needs ``overwrite``."""


class OutputDirError(OSError):
    """``--out`` cannot be made or written (a parent is a file, no permission, a read-only file system)."""


def check_output_dir(out_dir: str | Path) -> None:
    """Raise OutputDirError unless ``out_dir`` is a directory that can be written, or can be created:
    tried by making (and removing) a directory in it or in its nearest existing parent, before any work."""
    out = Path(out_dir)
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        what = 'is a file' if base == out else f'cannot be created: {base} is a file'
        raise OutputDirError(f'--out {out} {what}, not a directory; choose another --out')
    try:
        Path(tempfile.mkdtemp(prefix='.write-test-', dir=base)).rmdir()
    except OSError as error:
        raise OutputDirError(f'--out {out} cannot be written: {base}: {error.strerror}') from None


def existing_outputs(out_dir: str | Path) -> list[str]:
    """The OUTPUTS an earlier run left in ``out_dir`` (none if it does not exist)."""
    out = Path(out_dir)
    return [name for name in OUTPUTS if os.path.lexists(out / name)]


@contextlib.contextmanager
def staging_dir(out: Path) -> Iterator[Path]:
    """A new hidden directory inside ``out`` (or beside it if ``out`` does not exist yet), so that
    its entries can be renamed into ``out``; removed with whatever is left in it on exit."""
    base = out if out.is_dir() else out.parent
    base.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix='.offline-partial-', dir=base))
    try:
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def commit_outputs(staging: Path, out: Path) -> None:
    """Move the finished outputs from ``staging`` into ``out``; earlier OUTPUTS there go into
    ``staging`` (deleted with it). SIGINT/SIGTERM wait until the renames are done."""
    with _signals_held():
        if not out.exists():
            staging.rename(out)  # one atomic rename
            return
        finished = list(staging.iterdir())
        replaced = Path(tempfile.mkdtemp(prefix='replaced-', dir=staging))
        for name in existing_outputs(out):
            (out / name).rename(replaced / name)
        for path in finished:
            path.rename(out / path.name)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Block SIGINT and SIGTERM in this thread; a signal that came meanwhile is handled on exit."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
