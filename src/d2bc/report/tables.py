"""Tidy CSV results and Markdown tables."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from d2bc.errors import D2BCError
from d2bc.files import atomic_write_bytes


def write_csv(
    path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None
) -> None:
    # Every key of every row (rows written by an older d2bc may lack a newer column).
    columns = list(columns or dict.fromkeys(k for row in rows for k in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(path, buffer.getvalue().encode())


def read_csv(path: Path, columns: Mapping[str, type] | None = None) -> list[dict[str, str]]:
    """The rows of a CSV file d2bc wrote. With `columns` (name -> str, int or float), a file
    without rows or without one of them, a short row, or a value that is not of its column's
    type is an error naming the file, the line and the column."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        header = reader.fieldnames or []
    if columns is None:
        return rows
    missing = [c for c in columns if c not in header]
    if missing:
        raise D2BCError(
            f"{path}: no column(s) {missing} (its header: {header}): not a results file of "
            "this d2bc command; write to another --out"
        )
    if not rows:
        raise D2BCError(f"{path}: holds no rows (header only); evaluate into it again")
    for line, row in enumerate(rows, 2):
        for name, kind in columns.items():
            value = row.get(name)
            if value is None:
                raise D2BCError(f"{path}: line {line} ends before column {name!r}")
            if kind is str:
                continue
            try:
                kind(value)
            except ValueError:
                raise D2BCError(
                    f"{path}: line {line}, {name} = {value!r}: expected "
                    f"{'a whole number' if kind is int else 'a number'}"
                ) from None
    return rows


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_page(path: Path, lines: Sequence[str]) -> Path:
    """A Markdown page from its lines, written atomically; returns its path."""
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path
