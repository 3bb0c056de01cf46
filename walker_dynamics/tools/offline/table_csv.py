"""table_csv: a run's table (``ticks.COLUMNS``, ``lookahead_replay.LOOKAHEAD_COLUMNS``) as CSV and back."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from walker_dynamics.tools.offline.ticks import COLUMNS, column_dtype


def write_csv(table: dict[str, np.ndarray], path: str | Path, columns: Sequence[str] = COLUMNS,
              every: int = 1) -> None:
    """The table as CSV (header = ``columns``, every ``every``-th row), full float precision."""
    # tolist(): Python ints and floats, whose repr is exact (shortest round-trip for floats); numbers
    # need no CSV quoting, so the lines are joined directly (what csv.writer writes, a quarter faster)
    rows = zip(*(list(map(repr, table[name][::every].tolist())) for name in columns))
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        stream.write(','.join(columns) + '\r\n')
        stream.writelines(line + '\r\n' for line in map(','.join, rows))


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A table written by write_csv (any subset of COLUMNS)."""
    data = np.genfromtxt(path, delimiter=',', names=True, dtype=None, encoding='utf-8')
    return {name: np.asarray(data[name], dtype=column_dtype(name)) for name in data.dtype.names}
