"""Aligned plain-text tables, the one printer behind every table the command line shows."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["table_lines"]


def table_lines(
    headers: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    left: int = 1,
    indent: str = "  ",
    rule: bool = False,
) -> list[str]:
    """The lines of a table: ``headers``, then (``rule``) a line of dashes under each column,
    then one line per row.

    Columns are two spaces apart and as wide as their widest cell; the first ``left``
    columns are left-aligned, the rest right-aligned; each line starts with ``indent``
    and has no trailing spaces.

    Raises:
        ValueError: a row whose length is not the headers'.
    """
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"a row of {len(row)} cells under {len(headers)} headers: {row!r}")
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        parts = [
            c.ljust(w) if i < left else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return (indent + "  ".join(parts)).rstrip()

    lines = [line(headers)]
    if rule:
        lines.append(indent + "  ".join("-" * w for w in widths))
    return lines + [line(r) for r in rows]
