"""Outcome table: markers from z-tests (checked with statsmodels), CSV numbers, figure."""

import csv
import math

import numpy as np
import pytest
from statsmodels.stats.proportion import proportion_confint, proportions_ztest

from forcediff.analysis.tables import outcome_rows, plot_outcomes, to_markdown, write_table

# paper-like counts (success, timeout, excessive force) out of 40
COUNTS = {"baseline": (10, 27, 3), "wrench": (16, 20, 4), "tactile": (15, 22, 3),
          "wrench_tactile": (18, 20, 2)}


def _summaries(counts=COUNTS):
    return {p: {"n": sum(c), "success": c[0], "timeout": c[1], "excessive_force": c[2],
                "success_time_mean": 60.0 + i, "success_time_sem": 2.5, "failed_reactions": 100 - 10 * i}
            for i, (p, c) in enumerate(counts.items())}


def _p(a, b, o):
    j = ("success", "timeout", "excessive_force").index(o)
    return proportions_ztest([COUNTS[a][j], COUNTS[b][j]], [40, 40])[1]


def test_rows_hold_statsmodels_p_values_and_wilson_intervals():
    rows = {r["policy"]: r for r in outcome_rows(_summaries())}
    assert list(rows) == ["baseline", "wrench", "tactile", "wrench_tactile"]
    for p in rows:
        for o in ("success", "timeout", "excessive_force"):
            r = rows[p]
            if p != "baseline":
                assert r[f"{o}_p_vs_baseline"] == pytest.approx(_p(p, "baseline", o))
            else:
                assert math.isnan(r[f"{o}_p_vs_baseline"])
            if p != "wrench_tactile":
                assert r[f"{o}_p_vs_wrench_tactile"] == pytest.approx(_p(p, "wrench_tactile", o))
            lo, hi = proportion_confint(r[o], 40, method="wilson")
            assert (r[f"{o}_ci_lo"], r[f"{o}_ci_hi"]) == pytest.approx((lo, hi))
    assert rows["wrench_tactile"]["success_rel_improvement"] == pytest.approx(0.8)
    assert math.isnan(rows["baseline"]["success_rel_improvement"])


def test_markdown_marks_exactly_the_significant_cells():
    md = to_markdown(outcome_rows(_summaries()))
    lines = {ln.split("|")[1].strip(): ln for ln in md.splitlines()
             if ln.startswith("| ") and "---" not in ln}
    # which cells carry markers follows from the statsmodels p-values
    for p in ("wrench", "tactile", "wrench_tactile"):
        cells = [c.strip() for c in lines[p].split("|")[3:6]]
        for o, cell in zip(("success", "timeout", "excessive_force"), cells):
            assert ("*" in cell) == (_p(p, "baseline", o) < 0.05), (p, o, cell)
    assert "+80 %" in lines["wrench_tactile"]
    assert "60.0 ± 2.5" in lines["baseline"]
    # baseline timeout 27/40 vs wrench_tactile 20/40: p = 0.11 -> no dagger; make one significant
    strong = dict(COUNTS, baseline=(3, 35, 2))
    md2 = to_markdown(outcome_rows(_summaries(strong)))
    base_line = next(ln for ln in md2.splitlines() if ln.startswith("| baseline"))
    assert "†" in base_line.split("|")[3]          # success 3/40 vs 18/40
    assert "*" not in base_line                     # never against itself


def test_csv_round_trips_the_numbers(tmp_path):
    md, csv_path = write_table(_summaries(), tmp_path / "table")
    assert md.read_text().startswith("| policy")
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    assert [r["policy"] for r in rows] == ["baseline", "wrench", "tactile", "wrench_tactile"]
    assert int(rows[3]["success"]) == 18 and float(rows[3]["success_rate"]) == pytest.approx(0.45)
    assert float(rows[1]["success_p_vs_baseline"]) == pytest.approx(_p("wrench", "baseline", "success"))
    assert rows[0]["success_p_vs_baseline"] == ""   # NaN written empty


def test_missing_counts_are_named():
    with pytest.raises(KeyError, match="timeout"):
        outcome_rows({"baseline": {"n": 4, "success": 1, "excessive_force": 0}})


def test_outcome_figure_is_written(tmp_path):
    fig = plot_outcomes(_summaries(), tmp_path / "outcomes")
    assert (tmp_path / "outcomes.png").stat().st_size > 5000
    assert (tmp_path / "outcomes.pdf").stat().st_size > 1000
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_fault_is_its_own_column_and_a_failure_and_old_summaries_count_none():
    from forcediff.analysis.records import EpisodeRecord, summarize

    T = 5
    recs = [EpisodeRecord("wrench", 10 + i, i, o, 3.0 if o == "success" else None, T - 1,
                          np.zeros(T), np.zeros(T), np.zeros((T, 3)), np.zeros((T - 1, 8)))
            for i, o in enumerate(["success", "fault", "fault", "timeout"])]
    s = summarize(recs)
    assert (s["success"], s["fault"], s["timeout"], s["success_rate"]) == (1, 2, 1, 0.25)
    old = {"n": 4, "success": 1, "timeout": 3, "excessive_force": 0}  # written before faults existed
    rows = outcome_rows({"wrench": s, "baseline": old})
    by = {r["policy"]: r for r in rows}
    assert by["wrench"]["fault_rate"] == 0.5 and by["baseline"]["fault"] == 0
    header = to_markdown(rows).splitlines()[0]
    assert header.split(" | ")[2:6] == ["success", "timeout", "excessive force", "sensor fault"]


def test_learning_curve_and_training_evaluation_rows_count_faults(tmp_path):
    from forcediff.analysis.learning_curve import curve_row, read_curve, write_curve
    from forcediff.analysis.records import EpisodeRecord, summarize
    from forcediff.analysis.study_report import _curve_table

    T = 5
    recs = [EpisodeRecord("wrench", 10 + i, i, o, 3.0 if o == "success" else None, T - 1,
                          np.zeros(T), np.zeros(T), np.zeros((T, 3)), np.zeros((T - 1, 8)))
            for i, o in enumerate(["success", "fault", "fault", "timeout", "excessive_force"])]
    row = curve_row(2, 200, summarize(recs), "0..4")
    assert (row["success"], row["timeout"], row["excessive_force"], row["fault"]) == (1, 1, 1, 2)
    (back,) = read_curve(write_curve([row], tmp_path / "curve.csv"))
    assert back["fault"] == 2 and isinstance(back["fault"], int)
    table = _curve_table([back]).splitlines()
    assert table[0].split(" | ")[4:7] == ["excessive force", "timeout", "sensor fault"]
    assert table[2].endswith("| 1 | 1 | 2 | 0 |")
    old = {k: v for k, v in back.items() if k != "fault"}          # a curve written before faults existed
    assert _curve_table([old]).splitlines()[2].endswith("| 1 | 1 | 0 | 0 |")
