"""The outcome table across policies (paper Fig. 6) as Markdown and CSV, and its bar chart.

For every policy and outcome (success, timeout, excessive force, sensor fault): count, proportion, Wilson
95 % interval and two-sided two-proportion z-tests against ``baseline`` (marker ``*`` when
p < 0.05) and against ``wrench_tactile`` (marker ``†``); the relative improvement of the
success rate over baseline; success time mean ± standard error; failed reactions.

Input: ``{policy name: summary dict}`` with the keys of
:func:`forcediff.analysis.records.summarize` (``n``, ``success``, ``timeout``,
``excessive_force``, ``fault``, ``success_time_mean``, ``success_time_sem``,
``failed_reactions``; a summary written before the ``fault`` outcome existed counts 0 faults).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from forcediff.analysis.figures import save_figure
from forcediff.analysis.records import ADDED_OUTCOMES, OUTCOMES
from forcediff.analysis.stats import relative_improvement, two_proportion_ztest, wilson_interval

POLICY_ORDER: tuple[str, ...] = ("baseline", "wrench", "tactile", "wrench_tactile")
REFERENCE: str = "baseline"
"""``*`` marks p < 0.05 against this policy."""
SECOND_REFERENCE: str = "wrench_tactile"
"""``†`` marks p < 0.05 against this policy."""
MARK_REFERENCE, MARK_SECOND = "*", "†"
OUTCOME_LABELS = {"success": "success", "timeout": "timeout", "excessive_force": "excessive force",
                  "fault": "sensor fault"}
OUTCOME_COLOURS = {"success": "tab:green", "timeout": "tab:orange", "excessive_force": "tab:red",
                   "fault": "tab:purple"}


def ordered_policies(names) -> list[str]:
    """The paper's order (baseline, wrench, tactile, wrench_tactile), others after, sorted."""
    names = list(names)
    return [p for p in POLICY_ORDER if p in names] + sorted(p for p in names if p not in POLICY_ORDER)


def outcome_rows(summaries: dict[str, dict], reference: str = REFERENCE,
                 second: str = SECOND_REFERENCE) -> list[dict]:
    """One dict per policy with every number of the table (see the module docstring).

    Keys per outcome o: ``o`` (count), ``o_rate``, ``o_ci_lo``, ``o_ci_hi``,
    ``o_p_vs_<reference>``, ``o_p_vs_<second>`` (NaN where the policy is the reference or
    the reference is absent); plus ``policy``, ``n``, ``success_rel_improvement``,
    ``success_time_mean``, ``success_time_sem``, ``failed_reactions``.
    """
    summaries = {name: {**{o: 0 for o in ADDED_OUTCOMES}, **s} for name, s in summaries.items()}
    for name, s in summaries.items():
        missing = [k for k in ("n", *OUTCOMES) if k not in s]
        if missing:
            raise KeyError(f"summary of policy '{name}' lacks {missing}")
    rows = []
    for name in ordered_policies(summaries):
        s = summaries[name]
        n = int(s["n"])
        row = {"policy": name, "n": n}
        for o in OUTCOMES:
            k = int(s[o])
            lo, hi = wilson_interval(k, n)
            row.update({o: k, f"{o}_rate": k / n if n else math.nan, f"{o}_ci_lo": lo, f"{o}_ci_hi": hi})
            for ref in (reference, second):
                p = math.nan
                if ref in summaries and ref != name:
                    r = summaries[ref]
                    p = two_proportion_ztest(k, n, int(r[o]), int(r["n"])).p
                row[f"{o}_p_vs_{ref}"] = p
        base = summaries.get(reference)
        row["success_rel_improvement"] = (
            relative_improvement(row["success_rate"], base["success"] / base["n"])
            if base is not None and base["n"] and name != reference else math.nan)
        row["success_time_mean"] = _num(s.get("success_time_mean"))
        row["success_time_sem"] = _num(s.get("success_time_sem"))
        row["failed_reactions"] = s.get("failed_reactions")
        rows.append(row)
    return rows


def _num(x) -> float:
    return math.nan if x is None else float(x)


def _markers(row: dict, outcome: str, reference: str, second: str) -> str:
    m = ""
    if row[f"{outcome}_p_vs_{reference}"] < 0.05:
        m += MARK_REFERENCE
    if row[f"{outcome}_p_vs_{second}"] < 0.05:
        m += MARK_SECOND
    return m


def _fmt(x: float, spec: str = ".1f", none: str = "–") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def to_markdown(rows: list[dict], reference: str = REFERENCE, second: str = SECOND_REFERENCE) -> str:
    """The table as GitHub Markdown, with a legend for the markers."""
    head = ["policy", "n", *(OUTCOME_LABELS[o] for o in OUTCOMES), "success vs baseline",
            "success time (s)", "failed reactions"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["policy"], str(r["n"])]
        for o in OUTCOMES:
            cells.append(f"{r[o]} ({_fmt(100 * r[f'{o}_rate'], '.0f')} %, "
                         f"[{_fmt(100 * r[f'{o}_ci_lo'], '.0f')}, {_fmt(100 * r[f'{o}_ci_hi'], '.0f')}])"
                         f"{_markers(r, o, reference, second)}")
        rel = r["success_rel_improvement"]
        cells.append("–" if not math.isfinite(rel) and not math.isinf(rel)
                     else ("+∞" if math.isinf(rel) else f"{100 * rel:+.0f} %"))
        cells.append(f"{_fmt(r['success_time_mean'])} ± {_fmt(r['success_time_sem'])}"
                     if math.isfinite(r["success_time_mean"]) else "–")
        cells.append("–" if r["failed_reactions"] is None else str(r["failed_reactions"]))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Counts (proportion, Wilson 95 % interval). {MARK_REFERENCE} p < 0.05 and "
                 f"{MARK_SECOND} p < 0.05 in a two-sided two-proportion z-test against `{reference}` "
                 f"and `{second}`. Success time: mean ± standard error over successful episodes. "
                 "Failed reaction: measured force above F_net or F_peak and < 0.5 cm TCP motion "
                 "over the next 0.8 s.")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path) -> Path:
    """Write the rows (every number, unrounded; NaN as empty) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0]) if rows else ["policy"]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    return path


def write_table(summaries: dict[str, dict], out_stem) -> tuple[Path, Path]:
    """Write ``<out_stem>.md`` and ``<out_stem>.csv``; returns both paths."""
    out_stem = Path(out_stem)
    rows = outcome_rows(summaries)
    md = out_stem.with_suffix(".md")
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(to_markdown(rows))
    return md, write_csv(rows, out_stem.with_suffix(".csv"))


def plot_outcomes(summaries: dict[str, dict], out_stem=None):
    """Paper Fig. 6 as a figure: a) outcome proportions per policy with markers, b) success
    time mean ± s.e. Saves ``<out_stem>.png`` and ``.pdf`` when given; returns the figure."""
    from forcediff.analysis.figures import pyplot

    plt = pyplot()

    rows = outcome_rows(summaries)
    names = [r["policy"] for r in rows]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8), gridspec_kw={"width_ratios": [2, 1]})
    width = 0.8 / len(OUTCOMES)
    for j, o in enumerate(OUTCOMES):
        xs = [i + (j - (len(OUTCOMES) - 1) / 2) * width for i in range(len(rows))]
        ys = [r[f"{o}_rate"] for r in rows]
        err = [[r[f"{o}_rate"] - r[f"{o}_ci_lo"] for r in rows],
               [r[f"{o}_ci_hi"] - r[f"{o}_rate"] for r in rows]]
        ax.bar(xs, ys, width, yerr=err, capsize=2, label=OUTCOME_LABELS[o], color=OUTCOME_COLOURS[o])
        for x, r in zip(xs, rows):
            m = _markers(r, o, REFERENCE, SECOND_REFERENCE)
            if m:
                ax.text(x, min(1.0, r[f"{o}_ci_hi"]) + 0.02, m, ha="center", fontsize=11)
    ax.set_xticks(range(len(rows)), names, fontsize=8 if len(rows) > 4 else None)
    ax.set_ylim(0, 1.3)   # room for the legend's row above the bars and their markers
    ax.set_yticks([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax.set_ylabel("proportion of episodes")
    ax.set_title(f"a) outcomes (n = {', '.join(str(r['n']) for r in rows)}; bars: Wilson 95 %;\n"
                 f"{MARK_REFERENCE} p < 0.05 against {REFERENCE}, {MARK_SECOND} against {SECOND_REFERENCE})",
                 fontsize=9)
    ax.legend(fontsize=8, loc="upper left", ncols=len(OUTCOMES), frameon=False)
    means = [r["success_time_mean"] for r in rows]
    sems = [r["success_time_sem"] if math.isfinite(r["success_time_sem"]) else 0.0 for r in rows]
    # horizontal bars: the policy names stay readable however many and however long
    bx.barh(range(len(rows)), [m if math.isfinite(m) else 0.0 for m in means], xerr=sems, capsize=3,
            color="tab:blue")
    for i, (m, r) in enumerate(zip(means, rows)):
        if not math.isfinite(m):   # no successful episode: say so instead of an empty slot
            bx.text(0.02, i, "no success", transform=bx.get_yaxis_transform(), ha="left",
                    va="center", fontsize=8, color="0.35")
        else:   # how many successes the mean is of (one success has no error bar)
            bx.text(m + sems[i], i, f" {r['success']}", ha="left", va="center", fontsize=8, color="0.35")
    tops = [m + e for m, e in zip(means, sems) if math.isfinite(m)]
    if tops:   # room for the counts beside the longest bar
        bx.set_xlim(0, 1.15 * max(tops))
    else:
        bx.set_xlim(0, 1)
        bx.set_xticks([])
        bx.text(0.5, 0.5, "no successful episodes:\nno success time to show", transform=bx.transAxes,
                ha="center", va="center", fontsize=9)
    bx.set_ylim(len(rows) - 0.4, -0.6)   # the first policy on top
    bx.set_yticks(range(len(rows)), names)
    bx.set_xlabel("success time (s)")
    bx.set_title("b) success time, mean ± s.e.\n(beside each bar: its successes)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out_stem)
    return fig
