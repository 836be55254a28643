"""The reports' rendering primitives: padded pipe tables and headless figures.

Shared by the run report (report.py), the heterogeneity report and the trial report, none
of which imports another for them (experiment/ has no import cycles).
"""

from __future__ import annotations

from typing import Any


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A padded pipe table: readable on a terminal and rendered by markdown viewers."""
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)
    ]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])


def _figure(width: float, height: float) -> Any:
    # The object API with an explicit Agg canvas: no pyplot, no global backend switch,
    # so reporting works headless and inside a process that already uses matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig
