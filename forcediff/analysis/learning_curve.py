"""A learning curve: closed-loop outcomes of one policy at several points of its training.

Each point is one evaluation (the summary of :func:`forcediff.analysis.records.summarize`)
tagged with the training epoch and optimiser step it was taken at. Written as a CSV (one row
per point) and drawn as success and excessive-force rate against the training step, with
Wilson 95 % intervals.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from forcediff.analysis.figures import save_figure
from forcediff.analysis.stats import wilson_interval

CURVE_COLUMNS: tuple[str, ...] = (
    "epoch",
    "step",
    "n",
    "success",
    "timeout",
    "excessive_force",
    "fault",
    "success_rate",
    "success_ci_lo",
    "success_ci_hi",
    "excessive_force_rate",
    "success_time_mean_s",
    "failed_reactions",
    "scenes",
)
"""CSV columns: epoch (completed epochs), optimiser step, episodes, outcome counts, success rate
with its Wilson 95 % interval, excessive-force rate (fractions), mean success time (s; empty when
none), failed reactions, the evaluation scene indices (``first..last``)."""


def curve_row(epoch: int, step: int, summary: dict, scenes: str = "") -> dict:
    """One CSV row from an evaluation summary taken after ``epoch`` epochs / ``step`` steps."""
    n = int(summary["n"])
    k = int(summary["success"])
    lo, hi = wilson_interval(k, n) if n else (math.nan, math.nan)
    t = summary.get("success_time_mean")
    return {
        "epoch": int(epoch),
        "step": int(step),
        "n": n,
        "success": k,
        "timeout": int(summary["timeout"]),
        "excessive_force": int(summary["excessive_force"]),
        "fault": int(summary.get("fault", 0)),
        "success_rate": k / n if n else math.nan,
        "success_ci_lo": lo,
        "success_ci_hi": hi,
        "excessive_force_rate": int(summary["excessive_force"]) / n if n else math.nan,
        "success_time_mean_s": math.nan if t is None else float(t),
        "failed_reactions": int(summary["failed_reactions"]),
        "scenes": scenes,
    }


def write_curve(rows: list[dict], path) -> Path:
    """Write the rows, ordered by step, to ``path`` (NaN as empty)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CURVE_COLUMNS))
        w.writeheader()
        for r in sorted(rows, key=lambda r: r["step"]):
            w.writerow(
                {
                    k: ("" if isinstance(r.get(k), float) and math.isnan(r[k]) else r.get(k, ""))
                    for k in CURVE_COLUMNS
                }
            )
    return path


def read_curve(path) -> list[dict]:
    """Rows of a CSV written by :func:`write_curve`, numbers parsed (empty -> NaN)."""
    out = []
    with Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                if k == "scenes":
                    row[k] = v
                elif k in ("epoch", "step", "n", "success", "timeout", "excessive_force", "fault",
                           "failed_reactions"):
                    row[k] = int(v)
                else:
                    row[k] = float(v) if v != "" else math.nan
            out.append(row)
    return out


def plot_curve(rows: list[dict], policy: str, out_stem=None, x: str = "step", xlabel: str = "training step",
               title: str | None = None):
    """Success rate (Wilson 95 % band) and excessive-force rate against the rows' ``x`` column
    (the training step; DAgger plots its rounds from ``epoch``). Saves ``<out_stem>.png`` /
    ``.pdf`` when given; returns the figure."""
    from forcediff.analysis.figures import pyplot

    plt = pyplot()

    rows = sorted(rows, key=lambda r: r[x])
    steps = [r[x] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.plot(steps, [r["success_rate"] for r in rows], "o-", color="tab:green", label="success")
    ax.fill_between(
        steps,
        [r["success_ci_lo"] for r in rows],
        [r["success_ci_hi"] for r in rows],
        color="tab:green",
        alpha=0.2,
        label="success, Wilson 95 %",
    )
    ax.plot(steps, [r["excessive_force_rate"] for r in rows], "s--", color="tab:red", label="excessive force")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    if x == "epoch":
        ax.set_xticks(steps)
    ax.set_ylabel("fraction of episodes")
    n = ", ".join(sorted({str(r["n"]) for r in rows}))
    title = title or f"{policy}: closed-loop outcomes during training"
    ax.set_title(f"{title} (n = {n} per point)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out_stem)
    return fig
