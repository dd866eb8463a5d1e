"""The report of the study beyond the paper: ``RESULTS/summaries.json`` (one entry per row of
:data:`~forcediff.study.beyond_rows.ROWS`), ``comparisons.json`` (each row against its study
row) and ``report.md`` (the tables of the dropout, guard and chunk hand-off rows)."""

from __future__ import annotations

import json
from pathlib import Path

from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION
from forcediff.study.beyond_pairing import policy_mismatches
from forcediff.study.beyond_rows import OUTCOMES_COMPARED, ROWS, default_study_folders, row_dir, say, scenes
from forcediff.study.plan import shown_path
from forcediff.study.resume import EVAL_DIR, TRAIN_DIR
from forcediff.task import eval_seed


def row_summaries(opts: dict) -> dict[str, dict]:
    """{row: summary} of every row with records on the study's scenes (the study's fields)."""
    from forcediff.analysis.records import read_records
    from forcediff.analysis.study_report import StudyResults, study_summaries

    records = {}
    for name in ROWS:
        d = opts["out"] / EVAL_DIR / row_dir(name)
        if (d / "episodes").is_dir():
            records[name] = read_records(d)
    res = StudyResults(
        scale=opts["scale"],
        command="",
        scenes=list(scenes(opts)),
        records=records,
        max_steps=opts["max_steps"],
    )
    found = study_summaries(res)
    return {name: found[name] for name in ROWS if name in found}


def earlier_rows(opts: dict, found: dict[str, dict]) -> dict[str, dict]:
    """{row: summary} of the rows of ``RESULTS/summaries.json`` absent from ``found`` (no records
    here or in the archive) that cover this call's scenes (their seeds) and step limit."""
    path = opts["results"] / "summaries.json"
    if not path.is_file():
        return {}
    seeds = [eval_seed(i) for i in scenes(opts)]
    earlier = json.loads(path.read_text())
    return {
        name: sm for name, sm in earlier.items()
        if name in ROWS and name not in found
        and sm.get("seeds") == seeds and sm.get("max_steps") == opts["max_steps"]
    }


def comparisons(summaries: dict[str, dict], reference: dict[str, dict],
                mismatches: dict[str, str] | None = None) -> dict[str, dict]:
    """{row: {"reference": name, outcome: {"k", "n", "k_ref", "n_ref", "z", "p"}}}: each row
    against its study row (:func:`forcediff.analysis.stats.two_proportion_ztest`); a row of
    ``mismatches`` (:func:`forcediff.study.beyond_pairing.policy_mismatches`) gets
    ``{"reference": name, "not_compared": why}`` instead."""
    from forcediff.analysis.stats import two_proportion_ztest

    out = {}
    for name, s in summaries.items():
        ref_name = ROWS[name].reference
        ref = reference.get(ref_name)
        if ref is None:
            continue
        c: dict = {"reference": ref_name}
        if name in (mismatches or {}):
            out[name] = {**c, "not_compared": mismatches[name]}
            continue
        for o in OUTCOMES_COMPARED:
            t = two_proportion_ztest(int(s[o]), int(s["n"]), int(ref[o]), int(ref["n"]))
            c[o] = {
                "k": int(s[o]),
                "n": int(s["n"]),
                "k_ref": int(ref[o]),
                "n_ref": int(ref["n"]),
                "z": t.z,
                "p": t.p,
                "significant": t.significant,
            }
        out[name] = c
    return out


def compared(comps: dict | None, name: str) -> bool:
    """Whether row ``name`` was compared with its study row (always, without ``comps``)."""
    return comps is None or OUTCOMES_COMPARED[0] in comps.get(name, {})


def _count(x) -> str:
    return "–" if x is None else str(int(x))


def _f(x, spec: str = ".2f") -> str:
    return "–" if x is None or x != x else format(x, spec)


def guard_verdict(name: str, s: dict, c: dict) -> str:
    """The guard's target: at least halve the reference's excessive-force count
    without lowering its success; says so when the reference's count is too small for a
    z-test to show a halving even at zero."""
    from forcediff.analysis.stats import two_proportion_ztest

    ef, su = c["excessive_force"], c["success"]
    halved = ef["k"] * 2 <= ef["k_ref"]
    kept = su["k"] / max(su["n"], 1) >= su["k_ref"] / max(su["n_ref"], 1)
    line = (
        f"- `{name}`: excessive force {ef['k']}/{ef['n']} vs {ef['k_ref']}/{ef['n_ref']} "
        f"({'at least halved' if halved else 'not halved'}; z = {_f(ef['z'])}, p = {_f(ef['p'], '.3f')}), "
        f"success {su['k']}/{su['n']} vs {su['k_ref']}/{su['n_ref']} ({'not lower' if kept else 'lower'})."
    )
    if not two_proportion_ztest(0, ef["n"], ef["k_ref"], ef["n_ref"]).significant:
        line += (
            f" The reference's {ef['k_ref']} excessive-force episodes are too few for a z-test to show a "
            "halving on these scenes (not even 0 would be significant): add scenes from `eval_seed` "
            "40–99 to a separate guard table."
        )
    return line


def per_episode(sm: dict | None, key: str) -> str:
    """``sm[key] / sm["n"]`` to one decimal ("–" without the row or the field)."""
    if sm is None or sm.get(key) is None or not sm.get("n"):
        return "–"
    return f"{sm[key] / sm['n']:.1f}"


def training_walls(opts: dict) -> tuple[float | None, float | None]:
    """(the dropout policy's training wall, the study's four policies' together), s; None where
    a record is missing (``OUT/train/dropout/summary.json``, ``STUDY_RESULTS/training.json``)."""
    summary = opts["out"] / TRAIN_DIR / DROPOUT_ABLATION / "summary.json"
    mine = json.loads(summary.read_text()).get("training_wall_s") if summary.is_file() else None
    study_path = opts["study_results"] / "training.json"
    theirs = None
    if study_path.is_file():
        runs = json.loads(study_path.read_text())
        walls = [runs.get(a, {}).get("wall_time_s") for a in ABLATIONS]
        theirs = sum(walls) if all(w is not None for w in walls) else None
    return mine, theirs


def dropout_table(opts: dict, summaries: dict, reference: dict, comps: dict | None = None) -> list[str]:
    """Markdown lines: each ``dropout:<mask>`` row beside its dedicated policy (outcomes and failed
    reactions per episode; "–" where the row is not compared, see :func:`compared`) and the cost
    of one training against four; [] without a dropout row."""
    names = [n for n in summaries if ROWS[n].trained_here]
    if not names:
        return []
    lines = [
        "| mask | success (one model / dedicated) | excessive force | timeout "
        "| failed reactions per episode |",
        "|---|---|---|---|---|",
    ]
    for n in names:
        sm = summaries[n]
        ref = reference.get(ROWS[n].reference) if compared(comps, n) else None
        pair = [f"{sm[k]} / {_count(None if ref is None else ref.get(k))}"
                for k in ("success", "excessive_force", "timeout")]
        fr = f"{per_episode(sm, 'failed_reactions')} / {per_episode(ref, 'failed_reactions')}"
        lines.append(f"| `{ROWS[n].reference}` | " + " | ".join(pair) + f" | {fr} |")
    mine, theirs = training_walls(opts)
    if mine is not None:
        cost = f"One training took {mine:.0f} s"
        if theirs is not None:
            cost += f"; the study's four dedicated policies took {theirs:.0f} s together"
        lines += ["", cost + " (same dataset and step budget; wall times of different sessions)."]
    return lines


HANDOFF_FIELDS = ("chunks", "boundary_jump_mm", "within_jump_mm", "max_jump_mm", "failed_reactions")
"""The summary fields of the hand-off table (the discontinuity at chunk boundaries, eval.py's)."""


def handoff_table(summaries: dict, reference: dict, comps: dict | None = None) -> list[str]:
    """Markdown lines: the commanded path's step-to-step jump of each hand-off row beside its
    study row (the study executes whole chunks; shown when a row is compared with it, see
    :func:`compared`); [] without a hand-off row."""
    names = [n for n in summaries if any(o.startswith("execution.handoff=") for o in ROWS[n].overrides)]
    if not names:
        return []
    lines = [
        "| row | chunks sampled | jump at a chunk's first step (mm, mean) | jump at other steps (mm, mean) "
        "| largest jump (mm) | failed reactions |",
        "|---|---|---|---|---|---|",
    ]
    refs = list(dict.fromkeys(ROWS[n].reference for n in names if compared(comps, n)))
    shown = [(f"`{r}` (study)", reference.get(r)) for r in refs] + [(f"`{n}`", summaries[n]) for n in names]
    for label, sm in shown:
        if sm is None:
            continue
        c, b, w, m, f = (sm.get(k) for k in HANDOFF_FIELDS)
        jumps = " | ".join(_f(x, ".1f") for x in (b, w, m))
        lines.append(f"| {label} | {_count(c)} | {jumps} | {_count(f)} |")
    lines += [
        "",
        "Jump: the change of the commanded TCP step between consecutive control steps, "
        "‖(p_t − p_(t−1)) − (p_(t−1) − p_(t−2))‖ (the velocity jump times 0.1 s). With `ensemble` "
        "every step starts a new prediction, so all steps count as chunk starts.",
    ]
    return lines


def command_line(opts: dict) -> str:
    """The command that writes these results: ``python experiments/beyond_study.py
    scale=<scale>``, with ``study_out=`` / ``study_results=`` where they are not the scale's."""
    parts = [f"python experiments/beyond_study.py scale={opts['scale']}"]
    default_out, _ = default_study_folders(opts["scale"])
    _, default_results = default_study_folders(opts["scale"], opts["study_out"])
    if Path(opts["study_out"]).resolve() != default_out:
        parts.append(f"study_out={shown_path(opts['study_out'])}")
    if Path(opts["study_results"]).resolve() != default_results:
        parts.append(f"study_results={shown_path(opts['study_results'])}")
    return " ".join(parts)


def row_line(name: str, sm: dict, comps: dict) -> str:
    """One line of the report's main table: the row's outcomes and, where it is compared, its
    study row's counts with both z-tests."""
    c = comps.get(name)
    lo, hi = sm["success_ci95"]
    cells = [
        f"`{name}`",
        " ".join(f"`{o}`" for o in ROWS[name].overrides),
        str(sm["n"]),
        f"{sm['success']} ({_f(sm['success_rate'] * 100, '.0f')} %)",
        f"{_f(lo * 100, '.0f')}–{_f(hi * 100, '.0f')} %",
        str(sm["excessive_force"]),
        str(sm["timeout"]),
    ]
    if c is None:
        cells += ["(no study row)"] + ["–"] * 6
    elif not compared(comps, name):
        cells += [f"`{c['reference']}`", "(not compared)"] + ["–"] * 5
    else:
        su, ef = c["success"], c["excessive_force"]
        cells += [
            f"`{c['reference']}`",
            f"{su['k_ref']}/{su['n_ref']}",
            _f(su["z"]),
            _f(su["p"], ".3f"),
            f"{ef['k_ref']}/{ef['n_ref']}",
            _f(ef["z"]),
            _f(ef["p"], ".3f"),
        ]
    return "| " + " | ".join(cells) + " |"


def report_markdown(opts: dict, summaries: dict, comps: dict, missing: list[str],
                    reference: dict | None = None, kept: list[str] | None = None) -> str:
    """``report.md``: the table of every row against its study row, then the dropout, guard and
    hand-off sections, the rows kept from an earlier call and those not evaluated yet."""
    s = scenes(opts)
    lines = [
        f"# Beyond the paper ({opts['scale']} scale)",
        "",
        f"Command: `{command_line(opts)}`. Scenes: `eval_seed` indices "
        f"{s.start}–{s.stop - 1} (the study's), step limit {opts['max_steps'] or '120 s'}. Each row is "
        "compared with the study's row of the same mask "
        f"(`{shown_path(opts['study_results'])}/summaries.json`) by "
        "two-proportion z-tests (p < 0.05 = significant).",
        "",
        "| row | eval.py options | n | success | 95 % CI | excessive force | timeout | reference | "
        "ref. success | z (success) | p | ref. excessive force | z (exc. force) | p |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [row_line(name, sm, comps) for name, sm in summaries.items()]
    one_model = dropout_table(opts, summaries, reference or {}, comps)
    if one_model:
        lines += ["", "## One model for every sensor set", "", *one_model]
    guard = [
        guard_verdict(n, summaries[n], comps[n]) for n in summaries if n.endswith("+guard") and n in comps
        and compared(comps, n)
    ]
    if guard:
        lines += ["", "## The gentleness guard", "", *guard]
    handoff = handoff_table(summaries, reference or {}, comps)
    if handoff:
        lines += ["", "## Chunk hand-off", "", *handoff]
    apart = {n: c["not_compared"] for n, c in comps.items() if "not_compared" in c}
    if apart:
        lines += [
            "",
            "## Not compared",
            "",
            "These rows evaluated another policy than the study's row they would be compared with, "
            "so they are shown without their tests; evaluating them again "
            f"(`{command_line(opts)}`) compares them with the study's "
            "current policies:",
            "",
            *(f"- `{n}`: {why}." for n, why in apart.items()),
        ]
    if kept:
        lines += [
            "",
            "## Kept from an earlier call",
            "",
            ", ".join(f"`{k}`" for k in kept) + ": no episode records of these rows are on this machine or "
            "in the archive, so their rows are the earlier report's (`summaries.json`), unchanged. "
            "Evaluating a row again replaces its entry.",
        ]
    if missing:
        lines += ["", "## Not evaluated yet", "", ", ".join(f"`{m}`" for m in missing) + "."]
    lines += [
        "",
        "What each row is: `docs/training.md` (one model for every sensor set) and `docs/evaluation.md`.",
    ]
    return "\n".join(lines) + "\n"


def report(opts: dict) -> Path:
    """Write ``RESULTS/``: summaries.json (rows of :data:`ROWS`), comparisons.json, report.md."""
    from forcediff.analysis.records import json_safe

    out = opts["results"]
    out.mkdir(parents=True, exist_ok=True)
    found = row_summaries(opts)
    kept = earlier_rows(opts, found)
    summaries = {name: found.get(name, kept.get(name)) for name in ROWS if name in found or name in kept}
    ref_path = opts["study_results"] / "summaries.json"
    reference = json.loads(ref_path.read_text()) if ref_path.is_file() else {}
    if not reference:
        say(f"report: no study results at {ref_path}: the rows are not compared")
    comps = comparisons(summaries, reference, policy_mismatches(opts, summaries, reference))
    (out / "summaries.json").write_text(json.dumps(json_safe(summaries), indent=2) + "\n")
    (out / "comparisons.json").write_text(json.dumps(json_safe(comps), indent=2) + "\n")
    path = out / "report.md"
    missing = [n for n in ROWS if n not in summaries]
    path.write_text(report_markdown(opts, summaries, comps, missing, reference, kept=list(kept)))
    return path
