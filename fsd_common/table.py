"""Aligned plain-text tables for the CLI (columns as wide as their widest cell; numbers right-aligned)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], *, indent: str = "") -> str:
    """`headers` and `rows` as lines of aligned columns; a column of numbers is right-aligned."""
    cells = [[_cell(v) for v in row] for row in rows]
    ncol = len(headers)
    widths = [max([len(headers[i])] + [len(r[i]) for r in cells if i < len(r)]) for i in range(ncol)]
    numeric = [bool(rows) and all(_is_number(r[i]) for r in rows if i < len(r) and r[i] not in ("", None))
               for i in range(ncol)]

    def line(values: Sequence[str]) -> str:
        parts = [v.rjust(widths[i]) if numeric[i] else v.ljust(widths[i]) for i, v in enumerate(values)]
        return (indent + "  ".join(parts)).rstrip()

    return "\n".join([line(list(headers))] + [line(r + [""] * (ncol - len(r))) for r in cells])


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1e6 else f"{v:.6g}"
    return str(v)
