"""The ablation study's results folder: report, summaries, tables, figures, per-episode rows.

Built from plain inputs (:class:`StudyResults`: evaluation records per policy, the learning
curve's rows, the demonstrations' traces, training facts, stage timings, commands) so it can be
written from constructed data as well as from a finished study. Layout of ``RESULTS/``::

    report.md            outcome table, success time, failed reactions beside the paper's,
                         heatmaps, learning curve, the demonstrations' statistics, training,
                         stages and exact commands, versions
    summaries.json       {policy: the fields of eval.py's summary.json} (policies + expert)
    table.md, table.csv  the outcome table (Wilson intervals, z-tests vs baseline / wrench_tactile)
    episodes.csv         one row per evaluated episode (policy, scene, seed, outcome, forces)
    learning_curve.csv   one row per evaluated training point
    demonstrations.json  the demonstrations' force statistics
    training.json, timings.json, commands.txt, versions.json
    figures/             outcomes, heatmaps, demonstrations_heatmap, learning_curve, influence (.png)

Missing parts (a stage not run yet) are named in the report instead of failing it.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forcediff.analysis.demonstrations import DEMONSTRATIONS, DemonstrationStats, counted, implication
from forcediff.analysis.figures import save_figure
from forcediff.analysis.heatmaps import common_edges, force_motion_samples, plot_force_motion
from forcediff.analysis.learning_curve import plot_curve, write_curve
from forcediff.analysis.milestones import milestone_counts, milestone_markdown
from forcediff.analysis.records import EpisodeRecord, json_safe, summarize
from forcediff.analysis.study_comparison import (
    PAPER_EPISODES,
    PAPER_FAILED_REACTIONS,
    PAPER_HEADLINE,
    EarlierStudy,
    ScalingPoint,
    beside_markdown,
    changes_markdown,
    direction_markdown,
    scaling_markdown,
)
from forcediff.analysis.tables import ordered_policies, outcome_rows, plot_outcomes, to_markdown, write_csv
from forcediff.modalities import ABLATIONS

POLICIES: tuple[str, ...] = tuple(ABLATIONS)
"""The study's four trained policies, by ablation name (:data:`forcediff.modalities.ABLATIONS`)."""
EXPERT: str = "expert"
"""The row of a demonstrator that has no name of its own (:data:`DEMONSTRATOR_ROWS`)."""
OPERATOR, ORACLE = "operator", "oracle"
DEMONSTRATOR_ROWS: dict[str, str] = {
    "forcediff.operator.agent.OperatorAgent": OPERATOR,
    "forcediff.sim.expert.ScriptedExpert": ORACLE,
}
"""The evaluation row of an agent, by its ``_target_``."""
REFERENCE_NOTES: dict[str, str] = {
    OPERATOR: (
        "The operator (the demonstrator: it decides only from the policy's observations and the "
        "excessive-force image) had its rules and settings chosen on training seeds and "
        "`eval_seed` indices 40–99, never on this study's scenes; its row is the demonstrator on "
        "the same scenes."
    ),
    ORACLE: (
        "The oracle (the scripted expert: the simulator's true object poses and a lookahead) was "
        "developed on `eval_seed` indices 0–99 at the paper's scene density, which include this "
        "study's scenes; its row is an upper bound, not a held-out result."
    ),
    EXPERT: "The `expert` row is the demonstrator on the same scenes, a reference, not a held-out result.",
}


def demonstrator_row(agent: dict | str) -> str:
    """The evaluation row of an agent (its spec or its ``_target_``): ``operator``, ``oracle``,
    else ``expert``."""
    target = agent.get("_target_", "") if isinstance(agent, dict) else str(agent)
    return DEMONSTRATOR_ROWS.get(target, EXPERT)


EPISODE_COLUMNS: tuple[str, ...] = (
    "policy",
    "index",
    "seed",
    "outcome",
    "success_time",
    "n_steps",
    "limit",
    "failed_reactions",
    "max_f_net",
    "max_f_peak",
    "checkpoint",
)
SUMMARY_META_KEYS: tuple[str, ...] = ("checkpoint", "checkpoint_id", "modalities", "epoch")
"""What each policy's summary copies from its records' meta (``checkpoint_id``: the weights'
content id, which tells whether two summaries evaluated the same policy)."""


@dataclass
class StudyResults:
    """Everything the report shows. Only ``scale``, ``command`` and ``scenes`` are required.

    Attributes:
        scale: the scale name (e.g. ``desk``).
        command: the one command that reproduces the study.
        scenes: evaluation scene indices (seeds ``eval_seed(i)``), the same for every policy.
        records: {policy or ``expert``: evaluation records} (partial evaluations allowed).
        max_steps: step limit of the evaluation episodes (None = the task's 120 s).
        curve_policy, curve_rows, curve_missing: the learning curve's policy, its rows
            (:func:`forcediff.analysis.learning_curve.curve_row`) and the planned epochs
            that could not be evaluated.
        demo_traces: per-demonstration ``f_net`` / ``f_peak`` / ``tcp_pos`` traces;
            demo_stats: their :class:`DemonstrationStats`.
        training: {policy: facts of its training run (epoch, num_epochs, global_step,
            step_time_s, wall_time_s, best_val_loss, ...)}.
        influence: {policy: :class:`forcediff.analysis.influence.InfluenceReport`}.
        stages: [{stage, wall_s, rc, ...}], commands: the exact commands, versions: dict.
        notes: extra Markdown paragraphs (departures, shipped policy, ...).
        references: the reference rows the study evaluates beside the policies (the
            demonstrator's :func:`demonstrator_row`, ``oracle``); demonstrator: the row of the
            agent that recorded the demonstrations.
        earlier: an earlier study's results to put beside these (its ``expert`` row renamed
            by :func:`demonstrator_row`); earlier_missing: the folder named for it when absent.
        scaling: data-scaling points (:class:`ScalingPoint`: the same study on another number
            of demonstrations), shown as extra rows; base_demos: this study's demonstrations.
    """

    scale: str
    command: str
    scenes: list[int]
    records: dict[str, list[EpisodeRecord]] = field(default_factory=dict)
    max_steps: int | None = None
    curve_policy: str = "wrench_tactile"
    curve_rows: list[dict] = field(default_factory=list)
    curve_missing: list[int] = field(default_factory=list)
    demo_traces: list[dict] | None = None
    demo_stats: DemonstrationStats | None = None
    training: dict[str, dict] = field(default_factory=dict)
    influence: dict = field(default_factory=dict)
    stages: list[dict] = field(default_factory=list)
    commands: list[str] = field(default_factory=list)
    versions: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    references: tuple[str, ...] = (EXPERT,)
    demonstrator: str = EXPERT
    earlier: EarlierStudy | None = None
    earlier_missing: str | None = None
    scaling: list[ScalingPoint] = field(default_factory=list)
    base_demos: int | None = None


def study_summaries(res: StudyResults) -> dict[str, dict]:
    """{name: summary} of every evaluated policy (and the expert), on ``res.scenes`` only, with
    its records' :data:`SUMMARY_META_KEYS` and the step limit (as eval.py writes)."""
    wanted = set(res.scenes)
    out = {}
    for name in ordered_policies(res.records):
        recs = [r for r in res.records[name] if r.index in wanted]
        if not recs:
            continue
        s = summarize(recs, policy=name)
        s.update({k: recs[0].meta[k] for k in SUMMARY_META_KEYS if k in recs[0].meta})
        s["max_steps"] = res.max_steps
        out[name] = s
    return out


def _fmt(x, spec=".1f") -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def episode_rows(records: dict[str, list[EpisodeRecord]]) -> list[dict]:
    """One plain row per episode (see :data:`EPISODE_COLUMNS`)."""
    rows = []
    for name in ordered_policies(records):
        for r in sorted(records[name], key=lambda r: r.index):
            rows.append(
                {
                    "policy": name,
                    "index": r.index,
                    "seed": r.seed,
                    "outcome": r.outcome,
                    "success_time": "" if r.success_time is None else round(float(r.success_time), 2),
                    "n_steps": r.n_steps,
                    "limit": r.meta.get("limit") or "",
                    "failed_reactions": r.failed_reactions,
                    "max_f_net": round(float(np.max(r.f_net)), 2) if len(r.f_net) else "",
                    "max_f_peak": round(float(np.max(r.f_peak)), 2) if len(r.f_peak) else "",
                    "checkpoint": r.meta.get("checkpoint", ""),
                }
            )
    return rows


def _write_rows(rows: list[dict], columns, path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _failed_reaction_table(summaries: dict, stats: DemonstrationStats | None) -> str:
    lines = [
        "| policy | failed reactions (net / peak) | episodes | per episode | paper (40 episodes) |",
        "|---|---|---|---|---|",
    ]
    for name, s in summaries.items():
        paper = PAPER_FAILED_REACTIONS.get(name)
        lines.append(
            f"| {name} | {s['failed_reactions']} ({s['failed_reactions_net']} / "
            f"{s['failed_reactions_peak']}) | {s['n']} | {s['failed_reactions'] / max(1, s['n']):.1f} | "
            f"{'–' if paper is None else f'{paper} ({paper / PAPER_EPISODES:.1f} per episode)'} |"
        )
    if stats is not None:
        lines.append(
            f"| {DEMONSTRATIONS} (training) | {stats.failed_reactions} ({stats.failed_reactions_net} / "
            f"{stats.failed_reactions_peak}) | {stats.n_episodes} | "
            f"{stats.failed_reactions / max(1, stats.n_episodes):.1f} | – |"
        )
    return "\n".join(lines)


def _training_table(training: dict[str, dict]) -> str:
    if not training:
        return "_No training run found yet._"
    lines = [
        "| policy | epochs done / planned | steps | s per step (measured) | training wall (s) | "
        "best val loss | state |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ordered_policies(training):
        t = training[name]
        lines.append(
            f"| {name} | {t.get('epoch', '–')} / {t.get('num_epochs', '–')} | {t.get('global_step', '–')} | "
            f"{_fmt(t.get('step_time_s'), '.2f')} | {_fmt(t.get('wall_time_s'), '.0f')} | "
            f"{_fmt(t.get('best_val_loss'), '.4g')} | {t.get('state', '–')} |"
        )
    return "\n".join(lines)


def _curve_table(rows: list[dict]) -> str:
    lines = [
        "| epoch | step | n | success (Wilson 95 %) | excessive force | timeout | sensor fault "
        "| failed reactions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["step"]):
        lines.append(
            f"| {r['epoch']} | {r['step']} | {r['n']} | {r['success']} ({100 * r['success_rate']:.0f} %, "
            f"[{100 * r['success_ci_lo']:.0f}, {100 * r['success_ci_hi']:.0f}]) | {r['excessive_force']} | "
            f"{r['timeout']} | {r.get('fault', 0)} | {r['failed_reactions']} |"
        )
    return "\n".join(lines)


def _demo_section(res: StudyResults) -> str:
    s = res.demo_stats
    if s is None:
        return (
            "_The demonstrations have not been analysed yet (run the `report` stage with the dataset)._\n\n"
            + _reference_notes(res)
        )
    return f"""{s.n_episodes} training demonstrations, {s.steps} steps ({s.judged_steps} judged: a full 0.8 s
future). Steps over F_net: {s.over_net}; over F_peak: {s.over_peak}; of the steps over a limit,
{counted(s.reacted, "was", "were")} followed by ≥ 0.5 cm of TCP motion within 0.8 s and
{counted(s.failed_reactions, "was a failed reaction", "were failed reactions")}.
Largest measured net force {s.max_f_net:.1f} N (median over demonstrations of each one's
largest: {s.median_episode_max_f_net:.1f} N), largest peak taxel force {s.max_f_peak:.2f} N.

**What it implies.** {implication(s)}

![demonstrations' force–motion heatmap](figures/demonstrations_heatmap.png)

{_reference_notes(res)}"""


def _reference_notes(res: StudyResults) -> str:
    """What each reference row is (:data:`REFERENCE_NOTES`), one paragraph each."""
    return "\n\n".join(REFERENCE_NOTES.get(n, REFERENCE_NOTES[EXPERT]) for n in res.references)


def _comparison_section(res: StudyResults, summaries: dict) -> str:
    """The paper's direction tested, and the earlier study beside this one (when given)."""
    md = f"## The paper's direction\n\n{PAPER_HEADLINE}\n\n"
    md += direction_markdown(summaries) or "_`baseline` has not been evaluated yet._\n"
    if res.earlier is not None:
        earlier = res.earlier.with_reference_rows(demonstrator_row)
        demo_before = next((n for n in earlier.summaries if n not in POLICIES), EXPERT)
        md += (f"\n## Beside the earlier study (`{earlier.label}`)\n\nWhat changed:\n\n"
               f"{changes_markdown(res.training, earlier, res.demonstrator, demo_before)}\n"
               f"{beside_markdown(summaries, earlier)}")
    elif res.earlier_missing:
        md += f"\n_The earlier study's results ({res.earlier_missing}) are not there._\n"
    if res.scaling:
        md += ("\n## Data scaling\n\nThe same study with more demonstrations (`baseline` and "
               "`wrench_tactile` only, the same training budget), beside this study's rows:\n\n"
               f"{scaling_markdown(summaries, res.base_demos or 0, res.scaling)}")
    return md


FIGURE_FORMATS: tuple[str, ...] = (".png",)
"""The results folder keeps PNGs only (small files in git)."""


def _save(fig, out_stem) -> None:
    import matplotlib.pyplot as plt

    save_figure(fig, out_stem, formats=FIGURE_FORMATS)
    plt.close(fig)


def success_times(summaries: dict[str, dict]) -> str:
    """One clause per policy: the mean success time ± its standard error over the successful
    episodes (seconds), the mean alone for a single success, '–' for none."""
    def clause(name: str, s: dict) -> str:
        n = s["success"]
        if not n:
            return f"`{name}` – (no success)"
        if n == 1:
            return f"`{name}` {_fmt(s['success_time_mean'])} s (1 success)"
        return f"`{name}` {_fmt(s['success_time_mean'])} ± {_fmt(s['success_time_sem'])} s ({n} successes)"
    return "; ".join(clause(k, s) for k, s in summaries.items())


def write_study_report(results_dir, res: StudyResults) -> Path:
    """Write every file of the results folder (see the module docstring); returns report.md."""
    from forcediff.analysis.figures import pyplot

    pyplot()  # Agg unless a backend is in use already

    out = Path(results_dir)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    summaries = study_summaries(res)
    (out / "summaries.json").write_text(json.dumps(json_safe(summaries), indent=2) + "\n")
    _write_rows(
        episode_rows({k: v for k, v in res.records.items() if k in summaries}),
        EPISODE_COLUMNS,
        out / "episodes.csv",
    )
    missing = [n for n in (*POLICIES, *res.references) if n not in summaries]
    table = _write_outcomes(out, figs, summaries)
    _write_heatmaps(figs, res, summaries)
    if res.demo_stats is not None:
        (out / "demonstrations.json").write_text(json.dumps(res.demo_stats.to_dict(), indent=2) + "\n")
    curve = _write_curve(out, figs, res)
    influence = _write_influence(out, figs, res)
    (out / "training.json").write_text(json.dumps(json_safe(res.training), indent=2) + "\n")
    (out / "timings.json").write_text(json.dumps(res.stages, indent=2) + "\n")
    (out / "commands.txt").write_text("\n".join(res.commands) + "\n")
    (out / "versions.json").write_text(json.dumps(res.versions, indent=2) + "\n")
    path = out / "report.md"
    path.write_text(_report_markdown(res, summaries, missing, table, curve, influence))
    return path


def _write_outcomes(out: Path, figs: Path, summaries: dict) -> str:
    """table.md / table.csv and the outcome figure; returns the report's outcome section."""
    if summaries:
        rows = outcome_rows(summaries)
        (out / "table.md").write_text(to_markdown(rows))
        write_csv(rows, out / "table.csv")
        _save(plot_outcomes(summaries), figs / "outcomes")
        return to_markdown(rows) + "\n![outcomes](figures/outcomes.png)\n"
    return "_No policy has been evaluated yet._\n"


def _write_heatmaps(figs: Path, res: StudyResults, summaries: dict) -> None:
    """Force–motion heatmaps of the policies and the expert, and of the demonstrations, on
    the same bins."""
    samples = {
        k: force_motion_samples([r for r in res.records[k] if r.index in set(res.scenes)]) for k in summaries
    }
    demo_samples = {DEMONSTRATIONS: force_motion_samples(res.demo_traces)} if res.demo_traces else {}
    if samples or demo_samples:
        edges = common_edges({**samples, **demo_samples})
        if samples:
            _save(plot_force_motion(samples, edges=edges), figs / "heatmaps")
        if demo_samples:
            _save(plot_force_motion(demo_samples, edges=edges), figs / "demonstrations_heatmap")


def _write_curve(out: Path, figs: Path, res: StudyResults) -> str:
    """The learning curve's CSV and figure; returns the report's curve section."""
    if res.curve_rows:
        write_curve(res.curve_rows, out / "learning_curve.csv")
        _save(plot_curve(res.curve_rows, res.curve_policy), figs / "learning_curve")
        curve = _curve_table(res.curve_rows) + "\n\n![learning curve](figures/learning_curve.png)"
    else:
        curve = "_No point of the learning curve has been evaluated yet._"
    if res.curve_missing:
        curve += (
            f"\n\nPlanned points not evaluated (training had passed them before they could be): "
            f"epochs {res.curve_missing}."
        )
    return curve


def _write_influence(out: Path, figs: Path, res: StudyResults) -> str:
    """The modality-influence figure and JSON (beyond the paper); returns its section or ""."""
    influence = ""
    if res.influence:
        from forcediff.analysis.influence import influence_markdown, plot_influence

        _save(plot_influence(res.influence), figs / "influence")
        (out / "influence.json").write_text(
            json.dumps({k: r.to_dict() for k, r in res.influence.items()}, indent=2) + "\n"
        )
        influence = (
            f"## Modality influence (beyond the paper)\n\n{influence_markdown(res.influence)}\n"
            "![influence](figures/influence.png)\n"
        )
    return influence


def _milestone_section(res: StudyResults) -> str:
    """How far each policy's episodes got (:mod:`forcediff.analysis.milestones`)."""
    counts = {name: milestone_counts(recs) for name, recs in res.records.items() if recs}
    if not counts:
        return ""
    return ("How far the episodes got (counts of episodes; \"–\": recorded before the grasp traces "
            "existed):\n\n" + milestone_markdown(counts) + "\n")


def _rows_in_words(rows) -> str:
    names = [f"`{n}`" for n in rows]
    if not names:
        return "no reference row"
    return "the reference row " + names[0] if len(names) == 1 else "the reference rows " + ", ".join(names)


def _report_markdown(res: StudyResults, summaries: dict, missing: list, table: str, curve: str,
                     influence: str) -> str:
    """report.md's text (a template over the sections written above)."""
    cut = (
        f"Episodes were cut at max_steps = {res.max_steps} (cut timeouts are not 120 s timeouts)."
        if res.max_steps
        else "Episodes ran to the task's 120 s timeout."
    )
    scenes = f"{min(res.scenes)}–{max(res.scenes)}" if res.scenes else "none"
    stage_rows = "\n".join(
        f"| {s['stage']} | {s.get('wall_s', 0):.0f} | {s.get('rc', 0)} | {s.get('when', '')} |"
        for s in res.stages
    )
    times = success_times(summaries)
    md = f"""# Force ablation study — scale `{res.scale}`

```bash
{res.command}
```

Every policy (and {_rows_in_words(res.references)}) ran on the same {len(res.scenes)} unseen
evaluation scenes, `eval_seed` indices {scenes}. {cut}
{"**Not evaluated yet:** " + ", ".join(f"`{m}`" for m in missing) + "." if missing else ""}

## Outcomes (paper Fig. 6)

{table}
Success time (mean ± standard error over successful episodes): {times or "–"}.

{_milestone_section(res)}

{_comparison_section(res, summaries)}
## Failed reactions and force–motion heatmaps (paper Fig. 7)

{_failed_reaction_table(summaries, res.demo_stats)}

![heatmaps](figures/heatmaps.png)

## Learning curve of `{res.curve_policy}`

{curve}

## The demonstrations' own force behaviour

{_demo_section(res)}

## Training

{_training_table(res.training)}

{chr(10).join(res.notes)}

{influence}
## Stages and exact commands

| stage | wall time (s) | exit | when (UTC) |
|---|---|---|---|
{stage_rows}

```bash
{chr(10).join(res.commands)}
```

## Versions

```json
{json.dumps(res.versions, indent=2)}
```
"""
    return md
