"""The training curves: one row per log interval, kept as columns in the run file and written
to a CSV beside it (run.pt -> run.csv), whose figure goes beside it too (run.png)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from hjbcheck.support import files

__all__ = ["append_row", "curves_figure_path", "curves_path", "write_csv"]

# Counters, written as integers; every other column is a float.
_INTEGER_COLUMNS = ("step", "transitions", "updates")


def curves_path(out) -> Path:
    """run.pt -> run.csv: the training curves beside the run file `out`."""
    return Path(out).with_suffix(".csv")


def curves_figure_path(out) -> Path:
    """run.pt -> run.png: the figure of the training curves beside the run file `out`."""
    return Path(out).with_suffix(".png")


def append_row(curves: dict, row: dict) -> None:
    """Add a log row to the columns; a column first seen now is NaN in the earlier rows.

    Parameters
    ----------
    curves : dict of str -> list of float
        The columns, changed in place; all of the same length, with a "step" column once a
        row was added.
    row : dict of str -> float
        The row's values; a column it lacks is NaN in it.
    """
    n = len(curves.get("step", []))
    for k in row:
        if k not in curves:
            curves[k] = [math.nan] * n
    for k, column in curves.items():
        column.append(float(row.get(k, math.nan)))


def write_csv(path: Path, curves: dict) -> None:
    """Write the columns as a CSV file, atomically (hjbcheck.support.files).

    Parameters
    ----------
    path : Path
        The CSV file (`curves_path` of the run file).
    curves : dict of str -> list of float
        The columns, with a "step" column; floats are written as their repr (exact).
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    keys = list(curves)
    writer.writerow(keys)
    for i in range(len(curves["step"])):
        writer.writerow([_format(k, curves[k][i]) for k in keys])
    files.write_text(path, buf.getvalue())


def _format(key, v):
    if key in _INTEGER_COLUMNS:
        return str(int(v))
    return repr(float(v))
