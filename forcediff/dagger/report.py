"""DAgger's report, ``RESULTS/dagger.md``: the final row beside the study's, every round's
outcomes on the tuning scenes (a table and ``RESULTS/figures/dagger_rounds.png``) and what each
stage cost. Written from the states :func:`forcediff.dagger.stages.run_dagger` returns, so a
rerun of the same command writes it again."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

FIGURE_STEM = Path("figures") / "dagger_rounds"
"""The rounds' curve, relative to the results folder (``.png`` and ``.pdf``)."""
REPORT_NAME = "dagger.md"


def eval_folder(out: Path, k: int | None) -> Path:
    """The evaluation folder of round ``k`` (0 = the base policy) in the working folder
    ``out``; ``None``: the final evaluation's."""
    return Path(out) / ("final_eval" if k is None else f"round_{k}/eval")


def evaluation_summary(e: Mapping[str, Any], folder: Path) -> dict:
    """The full evaluation summary of a stage result of
    :func:`~forcediff.dagger.stages.evaluate_policy`: the result itself when it carries the
    failure details, else the ``summary.json`` of its evaluation ``folder``."""
    if "failed_reactions" in e:
        return dict(e)
    return {**json.loads((Path(folder) / "summary.json").read_text()), **e}


def curve_rows(base: Mapping[str, Any] | None, states: Sequence[Mapping[str, Any]], out: Path) -> list[dict]:
    """Learning-curve rows (:func:`forcediff.analysis.learning_curve.curve_row`) of the
    evaluations on the tuning scenes: ``epoch`` is the round (0 = the base policy), ``step`` the
    optimiser steps DAgger has trained after the base policy; ``out``: the working folder."""
    from forcediff.analysis.learning_curve import curve_row

    rows, steps = [], 0
    if base and base.get("evaluate"):
        rows.append(curve_row(0, 0, evaluation_summary(base["evaluate"], eval_folder(out, 0)),
                              _scenes(base["evaluate"])))
    for st in states:
        steps += int(st["train"]["global_step"])
        if st.get("evaluate"):
            summary = evaluation_summary(st["evaluate"], eval_folder(out, int(st["round"])))
            rows.append(curve_row(int(st["round"]), steps, summary, _scenes(st["evaluate"])))
    return rows


def _scenes(e: Mapping[str, Any]) -> str:
    a, b = e["scenes"]
    return f"{a}..{b}"


def _wall(x: Mapping[str, Any] | None) -> str:
    w = (x or {}).get("wall_s")
    return "–" if w is None else f"{w / 60:.1f}"


def _outcomes(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(counts.items())) or "–"


def _eval_cells(e: Mapping[str, Any] | None, folder: Path) -> list[str]:
    if not e:
        return ["–"] * 4
    s = evaluation_summary(e, folder)
    counts = (str(s[k]) for k in ("excessive_force", "timeout", "failed_reactions"))
    return [f"{s['success']}/{s['n']}", *counts]


def final_table(row: Mapping[str, Any], out: Path) -> list[str]:
    """The final row and the study's row of the same mask, with Wilson intervals and z-tests."""
    lines = ["| row | n | success | 95 % CI | excessive force | timeout | failed reactions |",
             "|---|---|---|---|---|---|---|",
             _outcome_line(f"`{row['row']}`", evaluation_summary(row, eval_folder(out, None)))]
    comp = row.get("comparison")
    if isinstance(comp, Mapping) and "reference_summary" in comp:
        lines.append(_outcome_line(f"`{row['reference']}` (study)", comp["reference_summary"]))
    return lines


def _outcome_line(name: str, s: Mapping[str, Any]) -> str:
    """One table line: episodes, successes with their Wilson 95 % interval, the other outcomes."""
    from forcediff.analysis.stats import wilson_interval

    lo, hi = wilson_interval(int(s["success"]), int(s["n"]))
    return (f"| {name} | {s['n']} | {s['success']} ({100 * s['success'] / s['n']:.0f} %) | "
            f"{100 * lo:.0f}–{100 * hi:.0f} % | {s['excessive_force']} | {s['timeout']} | "
            f"{s.get('failed_reactions', '–')} |")


def _reference_note(row: Mapping[str, Any]) -> list[str]:
    """Which policy the study's row evaluated (its shipped export, where the study ships one)."""
    comp = row.get("comparison")
    ref = comp.get("reference_summary", {}).get("checkpoint") if isinstance(comp, Mapping) else None
    if not ref:
        return []
    return [f"The study's row evaluated `{_relative(ref)}` (from `{comp['study_summaries']}`).", ""]


def _relative(path) -> str:
    """``path`` relative to the working directory when it lies below it (as the project's
    commands name it), else as given."""
    p = Path(path)
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def ztest_lines(row: Mapping[str, Any]) -> list[str]:
    """One line per z-test of the final row against the study's (or why there is none)."""
    comp = row.get("comparison")
    if not isinstance(comp, Mapping):
        return [f"No comparison: {comp}."]
    out = []
    for o in ("success", "excessive_force"):
        c = comp[o]
        verdict = "significant" if c["p"] < 0.05 else "not significant"
        out.append(f"- {o.replace('_', ' ')}: {row[o]}/{row['n']} against the study's "
                   f"{c['study']}/{comp['study_n']}, z = {c['z']:.2f}, p = {c['p']:.3f} ({verdict} at 0.05).")
    return out


def rounds_table(base: Mapping[str, Any] | None, states: Sequence[Mapping[str, Any]], out: Path) -> list[str]:
    """Every round: β, the rollouts, the training and the evaluation on the tuning scenes."""
    lines = ["| round | β | rollouts (outcomes) | labelled steps | executed by the operator "
             "| buffer episodes | steps trained | train loss | success | excessive force | timeout "
             "| failed reactions | wall rollout / train / eval (min) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    if base and base.get("evaluate"):
        cells = ["0 (base)", *["–"] * 7, *_eval_cells(base["evaluate"], eval_folder(out, 0)),
                 f"– / – / {_wall(base['evaluate'])}"]
        lines.append("| " + " | ".join(cells) + " |")
    for st in states:
        r, t, e = st["rollout"], st["train"], st.get("evaluate")
        frac = "–" if math.isnan(r["operator_fraction"]) else f"{100 * r['operator_fraction']:.0f} %"
        cells = [str(st["round"]), f"{r['beta']:g}", f"{r['episodes']} ({_outcomes(r['outcomes'])})",
                 str(r["labelled_steps"]), frac, str(r["buffer_episodes"]), str(t["global_step"]),
                 f"{t['final_train_loss']:.4f}", *_eval_cells(e, eval_folder(out, int(st["round"]))),
                 f"{_wall(r)} / {_wall(t)} / {_wall(e)}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_rounds(rows: list[dict], policy: str, out_stem):
    """Success (Wilson band) and excessive-force rate on the tuning scenes against the round."""
    from forcediff.analysis.learning_curve import plot_curve

    return plot_curve(rows, policy, out_stem, x="epoch", xlabel="DAgger round (0 = the base policy)",
                      title=f"{policy}, tuning scenes")


def write_report(results: Path, out: Path, command: str, row: Mapping[str, Any] | None,
                 base: Mapping[str, Any] | None, states: Sequence[Mapping[str, Any]],
                 settings_lines: Sequence[str]) -> Path:
    """``results/dagger.md`` and the rounds' figure from the states of the working folder
    ``out``; returns the report's path."""
    import matplotlib.pyplot as plt

    results = Path(results)
    results.mkdir(parents=True, exist_ok=True)
    policy = row["row"] if row else "DAgger"
    rows = curve_rows(base, states, out)
    text = [f"# DAgger with the operator as the labeller: `{policy}`", "",
            f"Command: `{command}`.", "", *settings_lines, ""]
    if row:
        text += [f"## The final policy on `eval_seed` {row['scenes'][0]}–{row['scenes'][1]}", "",
                 *final_table(row, out), "", *_reference_note(row),
                 "Two-proportion z-tests against the study's row:", "", *ztest_lines(row), ""]
    text += ["## Rounds", "", *rounds_table(base, states, out), ""]
    if rows:
        plt.close(plot_rounds(rows, policy, results / FIGURE_STEM))
        figure = FIGURE_STEM.with_suffix(".png").as_posix()
        text += [f"![success and excessive force after every round]({figure})", ""]
    total = sum(float(x.get("wall_s") or 0.0) for st in states for x in st.values() if isinstance(x, Mapping))
    total += float(((base or {}).get("evaluate") or {}).get("wall_s") or 0.0)
    total += float((row or {}).get("wall_s") or 0.0)
    text += ["Rollouts run the current policy with a β-mixture of its own and the operator's chunks; every "
             "visited state is labelled with the operator's chunk. Each round's training continues "
             "from the previous round's weights on the whole grown buffer.", "",
             f"Wall time of the stages recorded here: {total / 60:.0f} min (stages of an interrupted "
             "call that were resumed count once, from the call that finished them)."]
    path = results / REPORT_NAME
    path.write_text("\n".join(text) + "\n")
    return path
