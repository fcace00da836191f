"""Plain-text tables of figures (``salsa evaluate`` prints them)."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence


def text_table(rows: Sequence[Mapping[str, object]], header: Sequence[str], percent: Collection[str]) -> str:
    """One line per row, cells joined by `` | `` under a header line.

    Args:
        rows: figures keyed by the header's names.
        header: the columns, in order.
        percent: columns holding fractions, printed in percent with one decimal; other floats get
            three decimals, strings and integers are printed as they are.
    """
    lines = [" | ".join(header)]
    for row in rows:
        cells = []
        for key in header:
            value = row[key]
            if key in percent:
                cells.append(f"{100 * float(value):.1f}")
            elif isinstance(value, float):
                cells.append(f"{value:.3f}")
            else:
                cells.append(str(value))
        lines.append(" | ".join(cells))
    return "\n".join(lines)
