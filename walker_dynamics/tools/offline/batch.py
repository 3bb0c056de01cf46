"""offline over many bags: find them, run each as a single-bag ``offline`` run into its own subfolder
on a backend (``tools.offline.backends``), and collect one fleet-report row per bag (``tools.offline.report``).

A bag is a directory holding ``metadata.yaml`` or a bare ``.mcap``/``.db3`` file; a folder given on
the command line is searched recursively (hidden folders, ``--out`` itself and the outputs of earlier
runs skipped, unreadable folders skipped with a warning). A bag's subfolder in ``--out`` is its path
relative to the deepest folder that contains every input given, so two bags of the same name in
different folders do not collide and a name stays when bags are added. ``--out`` is held by one run
at a time (``output_dir.owned``) and is never inside an input bag.
"""
from __future__ import annotations

import ctypes
import functools
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from walker_dynamics.bags import BagReader
from walker_dynamics.interface.messages import WRENCH_TOPICS
from walker_dynamics.processes import outputs_committed, signals_held
from walker_dynamics.tools.offline import offline_run, output_dir
from walker_dynamics.tools.offline.backends import SerialBackend, positive_int
from walker_dynamics.tools.offline.report import Row, failed_row, row_of

STORAGE_SUFFIXES = ('.mcap', '.db3')
HEAP_KEPT = 128 << 20
"""Bytes of freed memory a process running bag after bag keeps for the next (glibc's trim threshold)."""
HEAP_BELOW = 32 << 20
"""Bytes: buffers smaller than this come from the heap, not from a mapping of their own (glibc's mmap threshold)."""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # glibc's mallopt parameters (malloc.h)


class BatchInputError(ValueError):
    """A command-line input that is neither a bag nor a folder of bags (exit 2)."""


@dataclass(frozen=True)
class BagJob:
    """One bag of a batch: its path and its subfolder of ``--out`` (a relative POSIX path)."""

    path: str
    name: str


@dataclass(frozen=True)
class BatchOptions:
    """What every per-bag run of a batch shares: model_node's settings and the offline options."""

    settings: object
    out: str
    storage: str = 'mcap'
    plots: bool = True
    overwrite: bool = False
    horizon: bool = False
    csv: bool = False
    horizon_threads: Optional[int] = 1
    """threads of each bag's look-ahead kernels (``offline_run.process``): 1 while the batch has several
    workers, each keeping a core busy; None (one per CPU) for a batch of one worker."""


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (it holds metadata.yaml, or one storage file and no folder), or a bare
    storage file; a folder of several storage files holds that many bare-file bags."""
    if not path.is_dir():
        return path.suffix in STORAGE_SUFFIXES
    if (path / 'metadata.yaml').is_file():
        return True
    entries = list(path.iterdir())
    return not any(e.is_dir() for e in entries) and sum(e.suffix in STORAGE_SUFFIXES for e in entries) == 1


def find_bags(inputs: Sequence[str | Path], exclude: Optional[str | Path] = None,
              warn: Callable[[str], None] = lambda text: None) -> list[BagJob]:
    """The bags of ``inputs`` (bags, or folders searched recursively), in path order, named for --out by
    their path below the deepest folder holding every input (a folder given counts as itself, a bag as its
    folder): a name does not change when bags or folders are added. The outputs of offline runs (an
    ``--out`` of a batch, a ``model_output`` bag beside its summary) are not inputs; a folder that
    cannot be read is skipped with ``warn(line)``."""
    skip = Path(exclude).resolve() if exclude is not None else None
    found: list[Path] = []
    bases: list[Path] = []
    for given in map(Path, inputs):
        try:
            if not given.exists():
                raise BatchInputError(f'{given}: no such bag or folder')
            if is_bag(given):
                found.append(given.resolve())
                bases.append(given.resolve().parent)
            elif given.is_dir():
                found += _search(given.resolve(), skip, warn)
                bases.append(given.resolve())
            else:
                raise BatchInputError(f'{given}: not a bag (a rosbag2 directory, .mcap or .db3) nor a folder')
        except OSError as error:
            raise BatchInputError(f'{given}: cannot be read ({error.strerror})') from None
    bags = sorted(dict.fromkeys(found))
    if not bags:
        return []
    root = Path(os.path.commonpath([str(p) for p in bases]))
    return [BagJob(str(p), p.relative_to(root).as_posix()) for p in bags]


def _search(folder: Path, skip: Optional[Path], warn: Callable[[str], None]) -> list[Path]:
    """The bags under ``folder`` (a bag directory is not searched further, an output folder not at all)."""
    out = []
    try:
        entries = sorted(folder.iterdir())
    except OSError as error:
        warn(f'{folder}: skipped, cannot be read ({error.strerror})')
        return out
    outputs = (folder / 'summary.txt').is_file()    # an offline --out: its model_output is no input
    for entry in entries:
        if entry.name.startswith('.') or entry == skip or outputs and entry.name == 'model_output':
            continue
        try:
            if is_bag(entry):
                out.append(entry)
            elif entry.is_dir() and not entry.is_symlink() and not _is_batch_output(entry):
                out += _search(entry, skip, warn)
        except OSError as error:
            warn(f'{entry}: skipped, cannot be read ({error.strerror})')
    return out


def _is_batch_output(folder: Path) -> bool:
    """Whether ``folder`` is the --out of a batch (its fleet report, or the lock of a run in it)."""
    from walker_dynamics.tools.offline.report import REPORT_CSV
    return (folder / REPORT_CSV).is_file() or (folder / output_dir.LOCK_FILE).exists()


def inside_bag(out: Path) -> Optional[Path]:
    """The bag that ``out`` is, or lies in (None: none)."""
    for folder in (out, *out.parents):
        try:
            if folder.is_dir() and is_bag(folder):
                return folder
        except OSError:
            continue
    return None


def inside_inputs(jobs: Sequence[BagJob], out: Path) -> Optional[str]:
    """The first bag of ``jobs`` whose outputs (``out``/name) would be inside an input bag or hold one;
    None if none."""
    bags = {Path(job.path) for job in jobs}
    holders = {parent for bag in bags for parent in bag.parents}
    for job in jobs:
        target = out / job.name
        if target in holders or any(p in bags for p in (target, *target.parents)):
            return job.name
    return None


def existing_outputs(jobs: Iterable[BagJob], out: str | Path) -> list[str]:
    """The bag subfolders of ``out`` that already hold outputs of a run."""
    return [job.name for job in jobs if output_dir.existing_outputs(Path(out) / job.name)]


@functools.lru_cache(maxsize=None)
def keep_freed_memory() -> None:
    """Let this process reuse the memory of one bag's buffers for the next (glibc; elsewhere nothing).

    By default glibc maps each large buffer (the bag, the output records: MB each) afresh and returns
    it to the kernel when freed, so every bag faults its pages in again (~1400 page faults and ~6 ms
    of system time per 10 s bag, with two workers also competing for the kernel's page zeroing):
    buffers under HEAP_BELOW now come from the heap, which keeps up to HEAP_KEPT bytes when freed."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    mallopt(_M_MMAP_THRESHOLD, HEAP_BELOW)
    mallopt(_M_TRIM_THRESHOLD, HEAP_KEPT)


def run_bag(options: BatchOptions, job: BagJob) -> Row:
    """One bag as ``offline BAG --out OUT/NAME`` does it; a bag that cannot be run is a failed row."""
    keep_freed_memory()
    try:
        with BagReader(job.path, gap_s=options.settings.runner.input_timeout) as reader:   # read once
            start_ns = reader.start_ns
            if not any(reader.topics[t].count for t in WRENCH_TOPICS.values() if t in reader.topics):
                return failed_row(job.name, 'no handle wrenches (' + ', '.join(WRENCH_TOPICS.values()) + ')')
            result = offline_run.process(reader, Path(options.out) / job.name, (), settings=options.settings,
                                         storage=options.storage, plots=options.plots, show_progress=False,
                                         overwrite=options.overwrite, horizon=options.horizon, csv=options.csv,
                                         horizon_threads=options.horizon_threads)
    except Exception as error:  # a damaged or odd bag: reported in its row, the batch goes on
        return failed_row(job.name, f'{type(error).__name__}: {error}'.splitlines()[0])
    return row_of(job.name, result, start_ns)


def lost_row(job: BagJob, reason: str) -> Row:
    """The row of a bag whose worker died on both tries."""
    return failed_row(job.name, reason)


def run_batch(jobs: Sequence[BagJob], options: BatchOptions, backend=None,
              progress: Optional[Callable[[int, int, float], None]] = None) -> list[Row]:
    """Every bag of ``jobs`` on ``backend`` (default: this process); rows in ``jobs`` order (a bag whose
    worker died twice is a failed row). ``progress(done, total, elapsed_s)`` after each bag."""
    backend = backend or SerialBackend()
    rows: list[Optional[Row]] = [None] * len(jobs)
    started = time.monotonic()
    for done, (index, row) in enumerate(backend.map(run_bag, list(jobs), shared=options, lost=lost_row), start=1):
        rows[index] = row
        if progress is not None:
            progress(done, len(jobs), time.monotonic() - started)
    return rows


def add_arguments(parser) -> None:
    """The batch options of the ``offline`` command line."""
    parser.add_argument('--jobs', type=positive_int, default=None, metavar='N',
                        help='a batch: bags run in N local worker processes (default: the cores; 1: this process)')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help='a batch: bags run on the Dask cluster whose scheduler is at ADDRESS '
                             "(tcp://host:8786; needs pip install '.[fleet]'; its workers must see the bags and --out)")
    parser.add_argument('--compare', metavar='DIR',
                        help="a batch: an earlier batch's --out; the report says what changed, changed bags first")


def remove_staging(jobs: Iterable[BagJob], out: Path) -> None:
    """Remove the staging directories that runs killed or workers lost left for ``jobs`` in ``out``."""
    for folder in {p for job in jobs for p in (out / job.name, *(out / job.name).parents) if out in (p, *p.parents)}:
        output_dir.remove_staging(folder)


def main(args, params: Sequence[Path]) -> int:
    """``offline BAG_OR_DIR... --out DIR``: every bag, then the fleet report. Exit 0 if every bag ran,
    1 if one failed (its row says why), 2 for invalid inputs or options, or an --out another run holds,
    130 on Ctrl-C or SIGTERM."""
    from walker_dynamics.exit_codes import EXIT_INTERRUPTED, EXIT_INVALID
    from walker_dynamics.parameters import ParameterError, ParamsFileError
    from walker_dynamics.tools.offline import report

    def fail(message: str, code: int) -> int:
        print(f'offline: {message}', file=sys.stderr)
        return code

    out = Path(args.out).resolve()
    reference = None
    if args.compare:
        path = Path(args.compare) / report.REPORT_CSV
        if not path.is_file():
            return fail(f'--compare {args.compare}: no {report.REPORT_CSV} of an earlier batch there', EXIT_INVALID)
        try:
            reference = report.read_csv(path)
        except (report.ReportFileError, OSError) as error:
            return fail(f'--compare {error}', EXIT_INVALID)
    try:
        jobs = find_bags(args.bags, exclude=out, warn=lambda text: print(f'offline: {text}', file=sys.stderr))
    except BatchInputError as error:
        return fail(str(error), EXIT_INVALID)
    if not jobs:
        return fail(f'no bags in {" ".join(args.bags)}', EXIT_INVALID)
    holder = inside_bag(out)
    if holder is not None:
        return fail(f'--out {out}: inside the bag {holder}; choose an --out outside the bags', EXIT_INVALID)
    clash = inside_inputs(jobs, out)
    if clash is not None:
        return fail(f'--out {out}: the outputs of {clash} would go into an input bag; choose an --out outside '
                    'the bags', EXIT_INVALID)
    try:
        output_dir.check_output_dir(out)
        settings = offline_run.load_settings(params, args.observer, args.adapt)
        with output_dir.owned(out):
            return _run(args, jobs, out, settings, reference, fail)
    except KeyboardInterrupt:
        return fail('interrupted', EXIT_INTERRUPTED)
    except (output_dir.OutputDirError, ParamsFileError) as error:
        return fail(str(error), EXIT_INVALID)
    except ParameterError as error:
        return fail(f'{" + ".join(map(str, params))}: {error}', EXIT_INVALID)


def _run(args, jobs: Sequence[BagJob], out: Path, settings, reference, fail) -> int:
    """The batch in ``out``, which this run holds; returns the exit code."""
    from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INVALID
    from walker_dynamics.optional import MissingOptionalLibraryError
    from walker_dynamics.progress import ProgressLine
    from walker_dynamics.tools.offline import backends, compile_kernels, report

    earlier = existing_outputs(jobs, out) + [n for n in report.OUTPUTS if (out / n).exists()]
    if earlier and not args.overwrite:
        listed = ', '.join(earlier[:3]) + (', ...' if len(earlier) > 3 else '')
        return fail(f'--out {out} holds the outputs of an earlier run ({listed}); pass --overwrite to replace '
                    'them, or choose another --out', EXIT_INVALID)
    # earlier outputs were refused above while this run holds out: any found from now on are this run's own
    # (a bag run again after its worker died past its commit), so the bags replace them
    try:
        runner = backends.backend(args.jobs, args.scheduler, tasks=len(jobs))
    except (MissingOptionalLibraryError, backends.SchedulerAddressError) as error:
        return fail(str(error), EXIT_INVALID)
    except backends.SchedulerUnreachableError as error:
        return fail(str(error), EXIT_FAILED)
    options = BatchOptions(settings, str(out), args.storage, not args.no_plots, True, args.horizon, args.csv,
                           None if runner.workers <= 1 else 1)
    if args.jobs is not None and not args.scheduler and runner.workers < args.jobs:
        print(f'offline: --jobs {args.jobs}: {runner.workers} worker processes ({len(jobs)} bags, '
              f'{backends.default_jobs()} cores)', file=sys.stderr)
    remove_staging(jobs, out)           # a killed run's leftovers: this run holds out
    if not args.scheduler:    # local workers load what this process compiled (a cluster's have caches of their own)
        compile_kernels.ensure('offline', lambda text: print(f'offline: {text}', file=sys.stderr, flush=True))
    bar = ProgressLine('offline', len(jobs), unit='bags', enabled=not args.quiet)
    started = time.monotonic()

    def progress(done: int, total: int, elapsed: float) -> None:
        bar.update(done, f'ETA {elapsed / done * (total - done):.0f} s')

    try:
        with runner:
            rows = run_batch(jobs, options, runner, progress)
    finally:
        remove_staging(jobs, out)   # a lost worker's
    bar.finish(len(jobs), f'in {time.monotonic() - started:.1f} s')
    if reference is not None:
        rows = report.compare(rows, reference)
    text = report.markdown(rows, compared=reference is not None)
    with signals_held():      # the report whole, or an interrupt before it
        report.write_csv(rows, out / report.REPORT_CSV)
        (out / report.REPORT_MD).write_text(text, encoding='utf-8')
        if options.plots and any(not row.failed for row in rows):
            report.plot_overview(rows, out / report.OVERVIEW_PNG)
        outputs_committed()
    print(text)
    print(f'offline: wrote {len(rows)} bags into {out}/, {report.REPORT_CSV}, {report.REPORT_MD}'
          + ('' if not options.plots else f', {report.OVERVIEW_PNG}'))
    failed = [row.bag for row in rows if row.failed]
    return fail(f'{len(failed)} of {len(rows)} bags failed: {", ".join(failed)}', EXIT_FAILED) if failed else 0
