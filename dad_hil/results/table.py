"""Tables of plain rows (a sweep's, a batch of analysed logs'): Parquet when pyarrow is there, CSV else.

One row per dict, the columns in the order given; a missing value (``None``: a metric that is
undefined, e.g. a run that never settles, or a failed row's metrics) is a null in Parquet and an
empty cell in CSV. pyarrow is optional: :func:`write_table` picks the format, and
:func:`read_table` reads both back (the tests, and anyone comparing two sweeps).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dad_hil.errors import writing

__all__ = ["parquet_available", "read_table", "write_table"]


def parquet_available() -> bool:
    """Whether pyarrow can be imported (then tables are Parquet)."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _column(values: list[Any]) -> list[Any]:
    """Values of one column, made of one type: ints and floats mixed are floats; anything
    mixed with strings is strings (a key swept over ``0.5,auto``)."""
    present = [v for v in values if v is not None]
    if any(isinstance(v, str) for v in present) and not all(isinstance(v, str) for v in present):
        return [None if v is None else str(v) for v in values]
    if any(isinstance(v, float) for v in present) and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in present
    ):
        return [None if v is None else float(v) for v in values]
    return values


def write_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], path_stem: Path) -> Path:
    """Write ``rows`` to ``<path_stem>.parquet`` (pyarrow) or ``<path_stem>.csv``; the path written."""
    data = {c: _column([_clean(r.get(c)) for r in rows]) for c in columns}
    if parquet_available():
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = path_stem.with_suffix(".parquet")
        table = pa.table({c: pa.array(v) for c, v in data.items()})
        with writing(path):
            pq.write_table(table, path)
        return path
    path = path_stem.with_suffix(".csv")
    with writing(path), path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for i in range(len(rows)):
            w.writerow(["" if data[c][i] is None else _csv_cell(data[c][i]) for c in columns])
    return path


def _csv_cell(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a table :func:`write_table` wrote (CSV cells come back as strings, empty as None)."""
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
        return rows
    with path.open(newline="", encoding="utf-8") as f:
        return [{k: (v if v != "" else None) for k, v in r.items()} for r in csv.DictReader(f)]
