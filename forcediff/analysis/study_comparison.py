"""A study's outcomes beside an earlier study's and the paper's, and the paper's direction
tested: does each force-informed policy succeed more often and fail by excessive force less
often than ``baseline``?

Inputs are plain summaries (``{policy: summary}`` with the keys of
:func:`forcediff.analysis.records.summarize`) and training facts (``{policy: {global_step,
step_time_s, encoders, ...}}``), as ``summaries.json`` and ``training.json`` of a results
folder hold them, so an earlier study's folder can be read back without its runs.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from forcediff.analysis.stats import two_proportion_ztest
from forcediff.analysis.tables import POLICY_ORDER, REFERENCE

PAPER_FAILED_REACTIONS: dict[str, int] = {"baseline": 412, "wrench": 17, "tactile": 72, "wrench_tactile": 22}
"""The paper's failed reactions over its 40 evaluations per policy."""
PAPER_EPISODES: int = 40
PAPER_HEADLINE: str = (
    "The paper (40 scenes per policy): every force-informed policy succeeded more often, failed by "
    "excessive force less often and finished faster than `baseline`; `wrench_tactile` succeeded 80 % "
    "more often than `baseline` (relative); failed reactions 412 / 17 / 72 / 22 "
    "(baseline / wrench / tactile / wrench_tactile)."
)
FORCE_POLICIES: tuple[str, ...] = tuple(p for p in POLICY_ORDER if p != REFERENCE)


@dataclass(frozen=True)
class EarlierStudy:
    """An earlier study's results folder, read back: its label, summaries and training facts."""

    label: str
    path: str
    summaries: dict
    training: dict

    @classmethod
    def read(cls, folder, label: str | None = None) -> "EarlierStudy":
        """``folder/summaries.json`` and (when present) ``folder/training.json``; FileNotFoundError
        naming the folder when it holds no summaries."""
        folder = Path(folder)
        summaries = folder / "summaries.json"
        if not summaries.is_file():
            raise FileNotFoundError(f"{folder} holds no summaries.json: not a study's results folder")
        training = folder / "training.json"
        return cls(label or folder.name, str(folder), json.loads(summaries.read_text()),
                   json.loads(training.read_text()) if training.is_file() else {})

    def with_reference_rows(self, row_of: Callable[[str], str]) -> "EarlierStudy":
        """The same study with each row that is not a trained policy renamed to
        ``row_of(its summary's "checkpoint")`` (an agent's ``_target_``), so that an earlier
        study's ``expert`` row lines up with this one's ``oracle`` or ``operator``."""
        out = {}
        for name, s in self.summaries.items():
            out[name if name in POLICY_ORDER else row_of(str(s.get("checkpoint", "")))] = s
        return replace(self, summaries=out)


def direction_rows(summaries: dict[str, dict]) -> list[dict]:
    """For each force-informed policy evaluated beside ``baseline``: its success and
    excessive-force counts against baseline's, the two-sided z-test p of each, and whether the
    paper's direction holds (more successes **and** fewer excessive-force failures)."""
    base = summaries.get(REFERENCE)
    if base is None:
        return []
    rows = []
    for name in FORCE_POLICIES:
        s = summaries.get(name)
        if s is None:
            continue
        row = {"policy": name, "n": int(s["n"]), "baseline_n": int(base["n"])}
        for o in ("success", "excessive_force"):
            row[o], row[f"baseline_{o}"] = int(s[o]), int(base[o])
            row[f"{o}_p"] = two_proportion_ztest(int(s[o]), int(s["n"]), int(base[o]), int(base["n"])).p
        row["paper_direction"] = row["success"] > row["baseline_success"] and (
            row["excessive_force"] < row["baseline_excessive_force"])
        rows.append(row)
    return rows


def direction_markdown(summaries: dict[str, dict]) -> str:
    """:func:`direction_rows` as a Markdown table with its legend ('' without ``baseline``)."""
    rows = direction_rows(summaries)
    if not rows:
        return ""
    lines = ["| policy | success (vs baseline) | p | excessive force (vs baseline) | p | paper's direction |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['success']} / {r['n']} ({r['baseline_success']} / {r['baseline_n']}) | "
            f"{_p(r['success_p'])} | {r['excessive_force']} / {r['n']} ({r['baseline_excessive_force']} / "
            f"{r['baseline_n']}) | {_p(r['excessive_force_p'])} | "
            f"{'yes' if r['paper_direction'] else 'no'} |")
    lines += ["", "p: two-sided two-proportion z-test against `baseline`. The paper's direction: more "
              "successes and fewer excessive-force failures than `baseline`."]
    return "\n".join(lines) + "\n"


def _p(p: float) -> str:
    return "–" if not math.isfinite(p) else f"{p:.3f}"


def _cell(s: dict | None, key: str) -> str:
    if s is None:
        return "–"
    if key == "success_time_mean":
        v = s.get(key)
        return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):.1f}"
    return f"{int(s.get(key) or 0)}"


def beside_markdown(summaries: dict[str, dict], earlier: EarlierStudy) -> str:
    """One row per policy (and reference row) of either study: success, excessive force,
    timeout, success time (s) and failed reactions, earlier → this study, with the paper's
    failed reactions beside them."""
    names = [p for p in POLICY_ORDER if p in summaries or p in earlier.summaries]
    names += sorted({*summaries, *earlier.summaries} - set(names))
    head = ["policy", "success", "excessive force", "timeout", "success time (s)", "failed reactions",
            f"paper failed reactions ({PAPER_EPISODES} episodes)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        before, now = earlier.summaries.get(name), summaries.get(name)
        cells = [f"{_cell(before, k)} → {_cell(now, k)}" for k in
                 ("success", "excessive_force", "timeout", "success_time_mean", "failed_reactions")]
        paper = PAPER_FAILED_REACTIONS.get(name)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'–' if paper is None else paper} |")
    n_before = {int(s["n"]) for s in earlier.summaries.values()}
    n_now = {int(s["n"]) for s in summaries.values()}
    lines += ["", f"Counts of episodes: `{earlier.label}` → this study ({_ns(n_before)} → {_ns(n_now)} "
              "episodes per row); '–': not in that study."]
    return "\n".join(lines) + "\n"


def _ns(ns: set[int]) -> str:
    return "/".join(str(n) for n in sorted(ns)) or "0"


def encoders_text(facts: dict) -> str:
    """The encoders a run started from, in words (``facts["encoders"]``; an earlier run
    without the record trained both from random weights)."""
    enc = facts.get("encoders")
    if not enc:
        return "both random init, trained"
    parts = []
    for which in ("camera", "tactile"):
        start = enc.get(f"{which}_pretrained") or "random init"
        parts.append(f"{which} {start}{', frozen' if enc.get(f'freeze_{which}') else ', trained'}")
    return "; ".join(parts)


def changes_markdown(training: dict[str, dict], earlier: EarlierStudy, demonstrator: str,
                     earlier_demonstrator: str) -> str:
    """What differs between the two studies' policies: the demonstrator, the encoders and the
    training steps (per policy, from the training facts)."""
    lines = [f"- demonstrator: `{earlier_demonstrator}` → `{demonstrator}`"]
    for name in POLICY_ORDER:
        a, b = earlier.training.get(name), training.get(name)
        if a is None and b is None:
            continue
        steps = f"{(a or {}).get('global_step', '–')} → {(b or {}).get('global_step', '–')}"
        enc = f"{encoders_text(a or {})} → {encoders_text(b or {})}"
        lines.append(f"- `{name}`: steps {steps}; encoders {enc}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class ScalingPoint:
    """A data-scaling point: the same study trained on ``demos`` demonstrations, read back from
    its results folder (``study``), or only named (``study`` None) when it has not run;
    ``command`` runs it."""

    demos: int
    path: str
    command: str
    study: EarlierStudy | None = None


def scaling_rows(summaries: dict[str, dict], base_demos: int, points: list[ScalingPoint]) -> list[dict]:
    """One row per policy of each data-scaling point that was run: its success, excessive-force
    and timeout counts and the two-sided z-test p of success and of excessive force against the
    same policy of this study (trained on ``base_demos``); preceded by that policy's row here."""
    rows = []
    for point in points:
        if point.study is None:
            continue
        for name in POLICY_ORDER:
            s = point.study.summaries.get(name)
            if s is None:
                continue
            here = summaries.get(name)
            if here is not None and not any(r["policy"] == name and r["demos"] == base_demos for r in rows):
                rows.append({"policy": name, "demos": base_demos, **_counts(here)})
            row = {"policy": name, "demos": point.demos, **_counts(s)}
            for o in ("success", "excessive_force"):
                row[f"{o}_p"] = (math.nan if here is None else two_proportion_ztest(
                    int(s[o]), int(s["n"]), int(here[o]), int(here["n"])).p)
            rows.append(row)
    return rows


def _counts(s: dict) -> dict:
    return {"n": int(s["n"]), **{o: int(s[o]) for o in ("success", "excessive_force", "timeout")}}


def scaling_markdown(summaries: dict[str, dict], base_demos: int, points: list[ScalingPoint]) -> str:
    """:func:`scaling_rows` as a Markdown table, and a line per point that has not run (with
    its command); '' without points."""
    if not points:
        return ""
    rows = scaling_rows(summaries, base_demos, points)
    lines = []
    if rows:
        lines = ["| policy | demonstrations | success | excessive force | timeout | success p | "
                 "excessive force p |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            p_cells = ("this study | –" if r["demos"] == base_demos
                       else f"{_p(r['success_p'])} | {_p(r['excessive_force_p'])}")
            lines.append(f"| {r['policy']} | {r['demos']} | {r['success']} / {r['n']} | "
                         f"{r['excessive_force']} / {r['n']} | {r['timeout']} / {r['n']} | {p_cells} |")
        lines += ["", f"p: two-sided two-proportion z-test against the same policy trained on "
                  f"{base_demos} demonstrations (this study's row)."]
    for point in points:
        if point.study is None:
            lines.append(f"\n_The point of {point.demos} demonstrations ({point.path}) has not run: "
                         f"`{point.command}`._")
    return "\n".join(lines).lstrip("\n") + "\n"
