"""output_dir: the ``--out`` directory of ``offline``: checked before any work, held by one run at a
time (``owned``: a lock file), the outputs made in a hidden staging directory and moved in once all are
complete (a failure or Ctrl-C leaves it as it was); folders get the user's umask."""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from walker_dynamics.processes import signals_held


STAGING_PREFIX = '.offline-partial-'
"""The name of a staging directory begins so (hidden; one left by a killed run is removed by the next)."""
LOCK_FILE = '.offline.lock'
"""The file in ``--out`` that a run holds locked (``fcntl.flock``) while it writes there."""
OUTPUTS = ('model_output', 'model_output.csv', 'trajectory.png', 'timeline.png', 'summary.txt')
"""What a run writes into ``--out DIR`` (a bag directory, then files)."""


class OutputExistsError(FileExistsError):
    """``--out`` already holds outputs of a run (or is a file); replacing them needs ``overwrite``."""


class OutputDirError(OSError):
    """``--out`` cannot be made or written (a parent is a file, no permission, a read-only file system)."""


class OutputInUseError(OutputDirError):
    """Another run holds ``--out`` (its lock file)."""


@contextlib.contextmanager
def owned(out_dir: str | Path) -> Iterator[Path]:
    """Hold ``out_dir`` (created with its parents if needed) for this run: raise OutputInUseError at once
    if another run holds it; on exit release it, and remove the folders made here if left empty."""
    out = Path(out_dir)
    created = [p for p in (out, *out.parents) if not p.exists()][::-1]
    out.mkdir(parents=True, exist_ok=True)
    lock = out / LOCK_FILE
    try:
        fd = _locked(lock)
    except OutputInUseError:
        _remove_empty(created)
        raise
    try:
        yield out
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
        os.close(fd)
        _remove_empty(created)


def _locked(lock: Path) -> int:
    """A descriptor of ``lock`` (created) locked by this process; OutputInUseError if another holds it."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode('ascii', 'replace').strip() or '?'
            os.close(fd)
            raise OutputInUseError(f'--out {lock.parent} is in use by another run (process {holder}); wait until '
                                   'it ends, or choose another --out') from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino   # not unlinked by its holder meanwhile
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f'{os.getpid()}\n'.encode('ascii'))
            return fd
        os.close(fd)


def _remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest last) from the deepest up while they are empty."""
    for folder in reversed(folders):
        try:
            folder.rmdir()
        except OSError:
            return


def remove_staging(folder: Path) -> None:
    """Remove the staging directories in ``folder`` (left by a run that was killed, or by a lost worker)."""
    with contextlib.suppress(OSError):
        for path in folder.glob(STAGING_PREFIX + '*'):
            shutil.rmtree(path, ignore_errors=True)


def user_mode() -> int:
    """The permission bits of a new folder under this process's umask (0o777 & ~umask)."""
    try:
        with open('/proc/self/status', encoding='ascii') as status:
            mask = next(int(line.split()[1], 8) for line in status if line.startswith('Umask:'))
    except (OSError, StopIteration, ValueError):
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o777 & ~mask


def check_output_dir(out_dir: str | Path, option: str = '--out') -> None:
    """Raise OutputDirError unless ``out_dir`` is a directory that can be written, or can be created:
    tried by making (and removing) a directory in it or in its nearest existing parent, before any work;
    ``option`` names it in the message."""
    out = Path(out_dir)
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        what = 'is a file' if base == out else f'cannot be created: {base} is a file'
        raise OutputDirError(f'{option} {out} {what}, not a directory; choose another {option}')
    try:
        Path(tempfile.mkdtemp(prefix='.write-test-', dir=base)).rmdir()
    except OSError as error:
        raise OutputDirError(f'{option} {out} cannot be written: {base}: {error.strerror}') from None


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
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=base))
    try:
        os.chmod(staging, user_mode())      # mkdtemp makes it 0700; renamed into out, it is the outputs' folder
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def commit_outputs(staging: Path, out: Path) -> None:
    """Move the finished outputs from ``staging`` into ``out``; earlier OUTPUTS there go into
    ``staging`` (deleted with it). SIGINT/SIGTERM wait until the renames are done."""
    with signals_held():
        if not out.exists():
            staging.rename(out)  # one atomic rename
            return
        finished = list(staging.iterdir())
        replaced = Path(tempfile.mkdtemp(prefix='replaced-', dir=staging))
        for name in existing_outputs(out):
            (out / name).rename(replaced / name)
        for path in finished:
            path.rename(out / path.name)
