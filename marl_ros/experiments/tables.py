"""The CSV files of the experiments (curves.csv, the reproduction's figure and sweep CSVs): one
writer and one reader. Floats are written in their shortest exact form (`repr`), so the same
numbers give the same bytes and read back to the same floats."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any


def csv_text(columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
    """CSV content: a header of `columns`, then per row its values of those columns."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in columns])
    return buf.getvalue()


def read_csv(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """The rows of a CSV file as dicts keyed by its header, values as text."""
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))
