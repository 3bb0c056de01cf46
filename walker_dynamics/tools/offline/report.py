"""The fleet report of a batch ``offline`` run: one row per bag, as CSV (``fleet_report.csv``, exact
numbers, read back by ``--compare``), Markdown (``fleet_report.md``, also printed) and one overview plot
(``fleet_overview.png``: slide time and lift-offs per bag over the bags' start times).

The figures of a row are those of the bag's own ``summary.txt`` (``events.summarize``); with a
reference batch (``--compare DIR``) the "what changed" column names what moved beyond
POSE_TOLERANCE / YAW_TOLERANCE or which event counts differ, and the changed bags come first.
"""
from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from walker_dynamics.model.contacts import CASTER_SLIDING_BIT, REAR_SLIDING_BIT
from walker_dynamics.tools.offline.events import summarize
from walker_dynamics.tools.offline.offline_run import OfflineResult

REPORT_CSV, REPORT_MD, OVERVIEW_PNG = 'fleet_report.csv', 'fleet_report.md', 'fleet_overview.png'
OUTPUTS = (REPORT_CSV, REPORT_MD, OVERVIEW_PNG)
"""What a batch writes into ``--out`` besides the bags' subfolders."""
POSE_TOLERANCE = 0.01
"""m: an end position that moved more than this (vs ``--compare``) is a change."""
YAW_TOLERANCE = 0.01
"""rad: an end heading that turned more than this is a change."""
EVENTS = ('rear_slides', 'caster_slides', 'lift_offs')
"""Event counts whose change (vs ``--compare``) is a change."""
ESTIMATE_FIELDS = ('est_mu', 'est_mu_sd', 'est_m1', 'est_m1_sd', 'est_mu_n', 'est_mu_n_sd')
"""The columns of the observer's final estimates (the CSV columns of the same names, their last row)."""


@dataclass(frozen=True)
class Row:
    """One bag of a batch: s, m, m/s, N; odom end pose (m, rad); NaN where the bag gave no figure."""

    bag: str
    status: str = 'ok'
    start_time: str = ''
    start_ns: int = 0
    duration: float = math.nan
    distance: float = math.nan
    max_speed: float = math.nan
    rear_sliding_time: float = math.nan
    caster_sliding_time: float = math.nan
    rear_slides: int = 0
    caster_slides: int = 0
    lift_offs: int = 0
    min_n1: float = math.nan
    min_n2: float = math.nan
    min_n3: float = math.nan
    stop_distance: float = math.nan
    dropped_samples: int = 0
    late_samples: int = 0
    end_x: float = math.nan
    end_y: float = math.nan
    end_yaw: float = math.nan
    bag_problems: int = 0
    est_mu: float = math.nan
    est_mu_sd: float = math.nan
    est_m1: float = math.nan
    est_m1_sd: float = math.nan
    est_mu_n: float = math.nan
    est_mu_n_sd: float = math.nan
    """the observer's final estimates and their sd (``offline --adapt``; NaN: not adapted)."""
    error: str = ''
    changed: str = ''

    @property
    def failed(self) -> bool:
        return self.status != 'ok'


FIELDS = tuple(f.name for f in dataclasses.fields(Row))
_TYPES = {f.name: f.type for f in dataclasses.fields(Row)}


def _onsets(mode: np.ndarray, bit: int) -> int:
    """How often ``bit`` of the slip mode rises."""
    on = (mode.astype(int) & bit) != 0
    return int(np.count_nonzero(on & ~np.concatenate(([False], on[:-1]))))


def row_of(bag: str, result: OfflineResult, start_ns: int) -> Row:
    """The report row of a finished run (``start_ns``: the bag's first receive time, ns since the epoch)."""
    table = result.table
    s = summarize(table, result.settings.runner.period)
    handles = result.counters.handles.values()
    end = {name: float(table[name][-1]) if len(table['t']) else math.nan for name in ('x', 'y', 'yaw')}
    mode = table['slip_mode']
    return Row(
        bag=bag, start_time=datetime.fromtimestamp(start_ns / 1e9, timezone.utc).isoformat(timespec='milliseconds'),
        start_ns=int(start_ns), duration=s.duration, distance=s.distance, max_speed=s.max_speed,
        rear_sliding_time=s.rear_sliding_time, caster_sliding_time=s.caster_sliding_time,
        rear_slides=_onsets(mode, REAR_SLIDING_BIT), caster_slides=_onsets(mode, CASTER_SLIDING_BIT),
        lift_offs=len(s.lift_off_times), min_n1=s.min_normal[0], min_n2=s.min_normal[1], min_n3=s.min_normal[2],
        stop_distance=float(np.max(table['stop_distance'])) if 'stop_distance' in table and len(mode) else math.nan,
        dropped_samples=sum(c.dropped for c in handles), late_samples=sum(c.out_of_order for c in handles),
        end_x=end['x'], end_y=end['y'], end_yaw=end['yaw'], bag_problems=len(result.issues),
        **{name: float(table[name][-1]) for name in ESTIMATE_FIELDS if name in table and len(table[name])})


def failed_row(bag: str, error: str) -> Row:
    """The row of a bag that could not be run."""
    return Row(bag=bag, status='failed', error=error)


def write_csv(rows: Sequence[Row], path: str | Path) -> None:
    """The rows as CSV, numbers exact (repr), NaN as an empty field."""
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream)
        writer.writerow(FIELDS)
        for row in rows:
            writer.writerow(_text(getattr(row, name)) for name in FIELDS)


def _text(value) -> str:
    if isinstance(value, float):
        return '' if math.isnan(value) else repr(value)
    return str(value)


class ReportFileError(ValueError):
    """A fleet_report.csv that cannot be read back (not UTF-8 text, other columns, a bad value, no rows)."""


def read_csv(path: str | Path) -> list[Row]:
    """The rows of a fleet_report.csv (columns it lacks keep their defaults); raises ReportFileError
    naming the file and what is wrong with it."""
    parse = {'float': lambda t: float(t) if t else math.nan, 'int': int, 'str': str}
    try:
        with open(path, newline='', encoding='utf-8') as stream:
            reader = csv.DictReader(stream)
            columns = reader.fieldnames or []
            unknown = [name for name in columns if name not in _TYPES]
            if 'bag' not in columns or unknown:
                what = f'unknown columns {", ".join(unknown[:3])}' if unknown else 'no bag column'
                raise ReportFileError(f'{path}: not a fleet report: {what}')
            rows = []
            for line, record in enumerate(reader, start=2):
                if None in record or None in record.values():
                    raise ReportFileError(f'{path}: line {line} has {len(columns)} fields expected')
                try:
                    rows.append(Row(**{name: parse[_TYPES[name]](text) for name, text in record.items()}))
                except ValueError as error:
                    raise ReportFileError(f'{path}: line {line}: {error}') from None
    except (UnicodeDecodeError, csv.Error) as error:
        raise ReportFileError(f'{path}: not a fleet report ({error})') from None
    if not rows:
        raise ReportFileError(f'{path}: holds no bags')
    return rows


def compare(rows: Sequence[Row], reference: Sequence[Row]) -> list[Row]:
    """``rows`` with their "what changed" against ``reference`` (matched by bag), changed ones first
    (each group in the order given); the bags only in the reference are not listed."""
    before = {row.bag: row for row in reference}
    names = {row.bag for row in rows}
    unmatched = [r for r in reference if r.bag not in names]
    marked = [dataclasses.replace(row, changed=changes(row, before.get(row.bag) or _same_bag(row, unmatched)))
              for row in rows]
    return [r for r in marked if r.changed] + [r for r in marked if not r.changed]


def _same_bag(row: Row, candidates: Sequence[Row]) -> Optional[Row]:
    """The one row of ``candidates`` of the same bag as ``row`` under another name (the inputs were given
    from another folder): same file or folder name and same first receive time."""
    same = [r for r in candidates if r.start_ns and r.start_ns == row.start_ns
            and r.bag.rsplit('/', 1)[-1] == row.bag.rsplit('/', 1)[-1]]
    return same[0] if len(same) == 1 else None


def changes(row: Row, old: Optional[Row]) -> str:
    """What moved from ``old`` to ``row`` beyond the tolerances ('' = nothing; 'new' = no reference)."""
    if old is None:
        return 'new'
    if row.failed or old.failed:
        return '' if row.failed and old.failed else f'status {old.status} -> {row.status}'
    out = []
    if math.isnan(row.end_x) and math.isnan(old.end_x):     # neither run published a tick
        return ''
    moved = math.hypot(row.end_x - old.end_x, row.end_y - old.end_y)
    if not moved <= POSE_TOLERANCE:
        out.append(f'end moved {moved:.3f} m')
    turned = abs(math.remainder(row.end_yaw - old.end_yaw, math.tau))
    if not turned <= YAW_TOLERANCE:
        out.append(f'end heading {math.degrees(turned):+.1f} deg')
    out += [f'{name.replace("_", " ")} {getattr(old, name)} -> {getattr(row, name)}'
            for name in EVENTS if getattr(row, name) != getattr(old, name)]
    return '; '.join(out)


COLUMNS_MD = (('bag', 'bag', '{}'), ('start (UTC)', 'start_time', '{}'), ('s', 'duration', '{:.1f}'),
              ('distance m', 'distance', '{:.2f}'), ('max m/s', 'max_speed', '{:.2f}'),
              ('slide rear s', 'rear_sliding_time', '{:.2f}'), ('slide caster s', 'caster_sliding_time', '{:.2f}'),
              ('lift-offs', 'lift_offs', '{}'), ('min N1', 'min_n1', '{:.0f}'), ('min N2', 'min_n2', '{:.0f}'),
              ('min N3', 'min_n3', '{:.0f}'), ('stop m', 'stop_distance', '{:.2f}'),
              ('dropped', 'dropped_samples', '{}'), ('late', 'late_samples', '{}'))
ESTIMATE_COLUMNS_MD = (('est mu', 'est_mu', '{:.4g}'), ('± mu', 'est_mu_sd', '{:.2g}'),
                       ('est m1 kg', 'est_m1', '{:.4g}'), ('± m1', 'est_m1_sd', '{:.2g}'),
                       ('est mu_n', 'est_mu_n', '{:.4g}'), ('± mu_n', 'est_mu_n_sd', '{:.2g}'))
"""The estimates' columns; a report has those that one of its bags has (``offline --adapt``)."""


def markdown(rows: Sequence[Row], compared: bool = False) -> str:
    """The report as a Markdown table (a terminal reads it as is), failed bags with their error."""
    columns = COLUMNS_MD + tuple(column for column in ESTIMATE_COLUMNS_MD
                                 if any(not math.isnan(getattr(row, column[1])) for row in rows))
    head = [title for title, _, _ in columns] + (['what changed'] if compared else [])
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for row in rows:
        if row.failed:
            cells = [row.bag, '**failed**: ' + row.error.replace('|', '\\|')] + [''] * (len(columns) - 2)
        else:
            cells = [_cell(fmt, getattr(row, name)) for _, name, fmt in columns]
        lines.append('| ' + ' | '.join(cells + ([row.changed] if compared else [])) + ' |')
    failed = sum(row.failed for row in rows)
    changed = sum(bool(row.changed) for row in rows)
    total = f'{len(rows)} bags, {len(rows) - failed} run, {failed} failed'
    return '\n'.join([f'# Fleet report: {total}' + (f', {changed} changed' if compared else ''), '', *lines, ''])


def _cell(fmt: str, value) -> str:
    if isinstance(value, float) and math.isnan(value):
        return '-'
    return fmt.format(value).replace('|', '\\|')


def plot_overview(rows: Sequence[Row], path: str | Path) -> Path:
    """Slide time (rear, caster) and lift-offs of each run bag, over the bags' start times."""
    from walker_dynamics.tools.offline.plots import plt
    ran = sorted((r for r in rows if not r.failed), key=lambda r: (r.start_ns, r.bag))
    when = [datetime.fromtimestamp(r.start_ns / 1e9, timezone.utc) for r in ran]
    figure, (slides, lifts) = plt.subplots(2, 1, sharex=True, figsize=(9, 5), constrained_layout=True)
    slides.plot(when, [r.rear_sliding_time for r in ran], 'o', color='#ff7f0e', label='rear axle')
    slides.plot(when, [r.caster_sliding_time for r in ran], 's', color='#9467bd', label='caster')
    slides.set_ylabel('time sliding, s')
    slides.legend(loc='upper left')
    lifts.plot(when, [r.lift_offs for r in ran], 'v', color='#d62728')
    lifts.set_ylabel('lift-off events')
    lifts.set_xlabel('bag start (UTC)')
    slides.set_title(f'{len(ran)} bags' + (f', {len(rows) - len(ran)} failed' if len(rows) > len(ran) else ''))
    figure.autofmt_xdate()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return Path(path)
