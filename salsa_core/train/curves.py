"""The training log: one CSV row per optimisation step, and a PNG of the curves."""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from salsa_core.figures import pyplot, save_figure


@dataclass(frozen=True)
class StepRecord:
    """One optimisation step.

    Attributes:
        step: scheduler step after this one (1-based).
        epoch: 0-based epoch.
        subset: 0-based subset within the epoch.
        lr: learning rate used.
        loss: total loss (mean over processes).
        triplet_loss: global triplet term.
        local_loss: local consistency term (before its weight).
        triplets: triplets in the step (all processes).
        local_pairs: corresponding voxel pairs used (mean per triplet, all processes).
        mined: triplets mined in this step's subset.
        skipped: queries of the subset without a violating negative.
    """

    step: int
    epoch: int
    subset: int
    lr: float
    loss: float
    triplet_loss: float
    local_loss: float
    triplets: int
    local_pairs: float
    mined: int
    skipped: int


COLUMNS = tuple(f.name for f in fields(StepRecord))


class TrainingLog:
    """Append-only CSV of :class:`StepRecord` rows; keeps rows of earlier runs when resuming.

    Rows with a step beyond ``resume_step`` (written after the checkpoint a run resumes from)
    are dropped when the log is opened, so the CSV never shows a step twice.
    """

    def __init__(self, path: str | Path, resume_step: int = 0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = [row for row in read_log(self.path) if int(row["step"]) <= resume_step] if self.path.is_file() else []
        with self.path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(kept)

    def append(self, record: StepRecord) -> None:
        with self.path.open("a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=COLUMNS).writerow(asdict(record))


def read_log(path: str | Path) -> list[dict[str, str]]:
    """Rows of a training CSV as dicts of strings."""
    with Path(path).open(newline="") as handle:
        return list(csv.DictReader(handle))


def plot_curves(csv_path: str | Path, png_path: str | Path, smoothing_steps: int = 20) -> Path:
    """Plot the losses (raw and running mean over ``smoothing_steps``) and the learning rate.

    Returns:
        The PNG path (written even for an empty log, with a note).
    """
    rows = read_log(csv_path)
    figure, (loss_axis, lr_axis) = pyplot().subplots(2, 1, figsize=(8, 6), sharex=True)
    if rows:
        step = np.array([float(r["step"]) for r in rows])
        for name in ("loss", "triplet_loss", "local_loss"):
            values = np.array([float(r[name]) for r in rows])
            window = max(1, min(smoothing_steps, len(values)))
            running = np.convolve(values, np.ones(window) / window, mode="valid")
            (line,) = loss_axis.plot(step, values, alpha=0.25)
            loss_axis.plot(step[window - 1 :], running, color=line.get_color(), label=name)
        lr_axis.plot(step, [float(r["lr"]) for r in rows], color="black")
        loss_axis.legend()
    else:
        loss_axis.text(0.5, 0.5, "no step logged yet", ha="center", transform=loss_axis.transAxes)
    loss_axis.set_ylabel("loss")
    lr_axis.set_ylabel("learning rate")
    lr_axis.set_xlabel("step")
    return save_figure(figure, png_path)
