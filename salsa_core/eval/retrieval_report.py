"""Per-query rows and the figures of retrieval results (``salsa evaluate``).

The table of ``salsa evaluate`` gives the averages; these say which queries failed and how far
off their first match was, and draw the Recall@N curves the place-recognition papers show and the
precision-recall curves of sequential loop detection behind F1max.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from salsa_core.eval.retrieval import F1Result, MapQuerySplit, RetrievalResult
from salsa_core.figures import pyplot, save_figure

QUERY_FIELDS = ("descriptor", "query_scan", "stamp_s", "rank_5m", "rank_20m", "top1_scan", "top1_distance_m")


def query_rows(descriptor: str, result: RetrievalResult, split: MapQuerySplit, stamps: np.ndarray) -> list[dict]:
    """One row per evaluated query of ``result``.

    Args:
        descriptor: name written in each row.
        result: from ``evaluate_retrieval`` on a sequence split as ``split``.
        split: the sequence's map/query split (``split_by_time``).
        stamps: (N,) the sequence's stamps (s).

    Returns:
        Rows keyed by QUERY_FIELDS: scan indices of the query and of its top-1 entry (-1 when
        nothing was retrieved), the 0-based rank of the first entry within 5 m and 20 m (-1 when
        none in the top list) and the top-1 entry's distance from the query (m).
    """
    scans = split.query_indices[result.query_indices]
    rows = []
    for row, scan in enumerate(scans):
        top1 = int(result.top1_indices[row])
        rows.append(
            {
                "descriptor": descriptor,
                "query_scan": int(scan),
                "stamp_s": round(float(stamps[scan]), 6),
                "rank_5m": int(result.first_correct_rank[5.0][row]),
                "rank_20m": int(result.first_correct_rank[20.0][row]),
                "top1_scan": int(split.map_indices[top1]) if top1 >= 0 else -1,
                "top1_distance_m": round(float(result.top1_distance_m[row]), 3),
            }
        )
    return rows


def plot_recall_curves(curves: Sequence[tuple[str, np.ndarray]], title: str, png_path: str | Path) -> Path:
    """Recall@N (N = 1 .. len(curve)) at 5 m, one line per descriptor.

    Args:
        curves: (name, (top,) recall fractions) per descriptor.
        title: figure title (the sequence and its query count).
        png_path: output PNG, parent folders created.

    Returns:
        The PNG path.
    """
    figure, axis = pyplot().subplots(figsize=(6, 4.5))
    for name, curve in curves:
        top = np.arange(1, len(curve) + 1)
        axis.plot(top, 100.0 * np.asarray(curve), marker="o", markersize=3, label=name)
    axis.set_xlabel("N (top-N candidates)")
    axis.set_ylabel("Recall@N at 5 m (%)")
    axis.set_ylim(0, 101)
    axis.grid(alpha=0.3)
    axis.set_title(title)
    axis.legend(loc="lower right")
    return save_figure(figure, png_path)


def plot_precision_recall(curves: Sequence[tuple[str, F1Result]], title: str, png_path: str | Path) -> Path:
    """Precision against recall of sequential top-1 loop detection as the acceptance threshold
    sweeps, one line per descriptor, with its F1max point marked.

    Args:
        curves: (name, F1Result of ``f1_max``) per descriptor.
        title: figure title (the sequence).
        png_path: output PNG, parent folders created.

    Returns:
        The PNG path.
    """
    figure, axis = pyplot().subplots(figsize=(6, 4.5))
    for name, result in curves:
        line, = axis.plot(100.0 * result.recall, 100.0 * result.precision, label=f"{name} (F1max {100.0 * result.f1_max:.1f}%)")
        axis.plot(100.0 * result.best.recall, 100.0 * result.best.precision, marker="o", color=line.get_color())
    axis.set_xlabel("recall (%)")
    axis.set_ylabel("precision (%)")
    axis.set_xlim(0, 101)
    axis.set_ylim(0, 101)
    axis.grid(alpha=0.3)
    axis.set_title(title)
    axis.legend(loc="lower left")
    return save_figure(figure, png_path)
