"""Beyond the paper, judged on the ablation study's scenes, in one resumable command.

    python experiments/beyond_study.py scale=desk          # after experiments/ablation_study.py scale=desk
    python experiments/beyond_study.py scale=desk only=evaluate:dropout:tactile
    python experiments/beyond_study.py scale=smoke n_scenes=2 max_steps=50

Rows (:data:`ROWS`), each evaluated with ``python eval.py`` on the study's scenes
``eval_seed(first_scene ..)`` and compared with the study's row of the same mask in
``STUDY_RESULTS/summaries.json`` (two-proportion z-tests of success and excessive force):

- ``dropout:<mask>``: one policy trained with modality dropout (``+ablation=dropout``, the
  study's dataset and step budget) evaluated under each of the four masks (``mask=<mask>``);
- ``baseline+guard``, ``wrench_tactile+guard``: the study's trained policies with the
  gentleness guard (``guard=on``);
- ``wrench_tactile+ensemble``, ``wrench_tactile+blend``: the study's ``wrench_tactile`` with
  a smooth chunk hand-off (``execution.handoff=ensemble|blend``).

Stages, each resumable like the study's (finished training and recorded episodes are kept):
``collect`` (the study's dataset, when missing), ``train`` (the dropout policy in
``OUT/train/dropout/``), ``evaluate`` (``OUT/eval/<row>/``), ``report`` (``RESULTS/``:
report.md, summaries.json, comparisons.json). A row whose option eval.py does not accept
stops the evaluate stage with a message naming it, after every other row (and the report).

Like the study, it archives what is final (the rows' episode records, the dropout run's
summary and config, its log) in ``RESULTS/archive/`` after each stage and restores it at the
start of a call, together with the study's own archive (``STUDY_RESULTS/archive/`` into
``STUDY_OUT``), so another machine goes on from it. A row whose records are on no machine any
more keeps its entry of ``RESULTS/summaries.json`` when it covers the same scenes and step
limit; the report lists such rows under "Kept from an earlier call".

Arguments are ``key=value``: ``scale``, ``out`` (default ``outputs/beyond_<scale>``),
``study_out`` (the ablation study's working folder, default ``outputs/ablation_<scale>``, whose
``train/<policy>/`` runs are evaluated), ``results`` (default ``results/desk_beyond`` for desk,
else ``OUT/results``), ``study_results`` (default ``results/desk`` for desk, else
``STUDY_OUT``), ``only``, ``stop_after`` (as the study's; a row is named ``evaluate:<row>``),
``n_scenes``, ``first_scene``, ``max_steps``, ``workers``, ``envs_per_worker`` (as the study's:
8 at the desk scale), ``n_videos``, ``device``, ``dataset``; ``train.<key>=v`` and ``eval.<key>=v``
are passed on to train.py / eval.py.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for p in (ROOT, HERE):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import ablation_study as study  # noqa: E402  (its stages and helpers: Log, collect, train_policy, ...)

from forcediff.modalities import ABLATIONS, DROPOUT_ABLATION  # noqa: E402
from forcediff.task import eval_seed  # noqa: E402
from forcediff.workspace import study_archive  # noqa: E402
from forcediff.workspace.study import EVAL_DIR, TRAIN_DIR, Selection, StudyError, train_status  # noqa: E402


@dataclass(frozen=True)
class Row:
    """One row of the results: which trained policy, evaluated with which eval.py overrides,
    compared with which row of the study."""

    policy: str  # "dropout" (trained here) or one of the study's four
    overrides: tuple[str, ...]
    reference: str  # the study's row it is compared with

    @property
    def trained_here(self) -> bool:
        return self.policy == DROPOUT_ABLATION


ROWS: dict[str, Row] = {
    **{f"{DROPOUT_ABLATION}:{m}": Row(DROPOUT_ABLATION, (f"mask={m}",), m) for m in ABLATIONS},
    "baseline+guard": Row("baseline", ("guard=on",), "baseline"),
    "wrench_tactile+guard": Row("wrench_tactile", ("guard=on",), "wrench_tactile"),
    "wrench_tactile+ensemble": Row("wrench_tactile", ("execution.handoff=ensemble",), "wrench_tactile"),
    "wrench_tactile+blend": Row("wrench_tactile", ("execution.handoff=blend",), "wrench_tactile"),
}
"""The rows of ``summaries.json``, in the report's order."""
OUTCOMES_COMPARED = ("success", "excessive_force")
DEFAULTS = {
    "scale": "smoke",
    "out": None,
    "study_out": None,
    "results": None,
    "study_results": None,
    "workers": "auto",
    "device": "auto",
    "dataset": None,
    "only": None,
    "stop_after": None,
    "first_scene": 0,
}
EVAL_KEYS = ("n_scenes", "max_steps", "n_videos", "envs_per_worker")


def say(msg: str) -> None:
    print(f"[beyond] {msg}", flush=True)


def row_dir(name: str) -> str:
    """A row's folder name (``dropout:tactile`` -> ``dropout_tactile``)."""
    return name.replace(":", "_").replace("+", "_")


def parse_args(argv: list[str]) -> tuple[dict, list[str], list[str]]:
    """``key=value`` arguments -> (settings, train.py overrides, eval.py overrides)."""
    opts, train_o, eval_o = study.split_arguments(argv, DEFAULTS, EVAL_KEYS, __file__)
    scale = opts["scale"]
    if scale not in study.SCALES:
        raise SystemExit(f"scale={scale!r}: choose one of {list(study.SCALES)}")
    for k in EVAL_KEYS:
        opts.setdefault(k, study.SCALES[scale][k])
    try:
        opts["n_scenes"], opts["first_scene"], opts["n_videos"], opts["envs_per_worker"] = (
            int(opts["n_scenes"]),
            int(opts["first_scene"]),
            int(opts["n_videos"]),
            int(opts["envs_per_worker"]),
        )
        ms = opts["max_steps"]
        opts["max_steps"] = None if ms in (None, "null", "None", "") else int(ms)
    except ValueError as e:
        raise SystemExit(f"not an integer: {e}") from None
    opts["stop_after_epoch"] = None
    for o in list(train_o):
        if o.startswith(study.STOP_AFTER_EPOCH + "="):
            train_o.remove(o)
            v = o.split("=", 1)[1]
            opts["stop_after_epoch"] = None if v in ("null", "None", "") else int(v)
    opts["curve"] = False  # study.train_policy: no learning curve for the dropout policy
    opts["out"] = Path(opts["out"] or f"outputs/beyond_{scale}").resolve()
    opts["study_out"] = Path(opts["study_out"] or f"outputs/ablation_{scale}").resolve()
    desk = scale == "desk"
    opts["results"] = (
        Path(opts["results"]).resolve()
        if opts["results"]
        else (ROOT / "results" / "desk_beyond" if desk else opts["out"] / "results")
    )
    opts["study_results"] = (
        Path(opts["study_results"]).resolve()
        if opts["study_results"]
        else (ROOT / "results" / "desk" if desk else opts["study_out"])
    )
    try:
        opts["selection"] = Selection.parse(opts["only"], opts["stop_after"])
    except StudyError as e:
        raise SystemExit(str(e)) from None
    return opts, train_o, eval_o


# ----------------------------------------------------------------------------- archive
def archived_here(opts: dict) -> bool:
    """Whether this call keeps an archive: not when ``RESULTS`` lies inside ``OUT`` (the smoke
    scale's default), where it would only copy the working folder into itself."""
    out, res = Path(opts["out"]).resolve(), Path(opts["results"]).resolve()
    return res != out and out not in res.parents


def restore_archives(opts: dict) -> int:
    """Copy back, where missing, what earlier sessions archived: this study's (``RESULTS/archive``
    into ``OUT``) and the ablation study's (``STUDY_RESULTS/archive`` into ``STUDY_OUT``, whose
    finished runs then count as trained, see :func:`train_status`). Returns the files copied."""
    n = study.restore_archive(opts) if archived_here(opts) else 0
    return n + study.restore_archive({"out": opts["study_out"], "results": opts["study_results"]})


def save_archive(opts: dict, num_epochs: int, log) -> int:
    """Mirror what is final in ``OUT`` (the rows' episode records, the finished dropout run's
    summary and config, the log) into ``RESULTS/archive``; returns the files changed."""
    if not archived_here(opts):
        return 0
    log.save()
    dropout_done = train_status(opts["out"] / TRAIN_DIR / DROPOUT_ABLATION, num_epochs).done
    return study_archive.save(opts["out"], opts["results"], [DROPOUT_ABLATION] if dropout_done else [])


# ----------------------------------------------------------------------------- evaluate
def trained_run(opts: dict, row: Row) -> Path:
    """The run dir of a row's policy: the dropout policy's here, the others the study's."""
    return (opts["out"] if row.trained_here else opts["study_out"]) / TRAIN_DIR / row.policy


def row_checkpoint(opts: dict, row: Row, rd: Path) -> Path:
    """The weights a row evaluates: for the policy the study ships (``SHIPPED_POLICY``), the
    shipped export in ``STUDY_RESULTS`` (the weights the study's own row measured); otherwise,
    and before anything is shipped, the run's final checkpoint ``rd/checkpoints/latest.pt``.

    Raises StudyError when the shipped export comes from another checkpoint than the run's.
    """
    latest = rd / "checkpoints" / "latest.pt"
    ship = opts["study_results"] / study.SHIPPED_POLICY
    if row.trained_here or row.policy != study.SHIPPED_POLICY or not (ship / "config.json").is_file():
        return latest
    if latest.is_file():
        if not study.exported_from(ship, latest):
            raise StudyError(
                f"{ship} was exported from another checkpoint than {latest}; run the study's "
                f"evaluate stage (python experiments/ablation_study.py scale={opts['scale']} "
                "only=evaluate) so that it ships this run, then evaluate these rows"
            )
    return ship


def scenes(opts: dict) -> range:
    return range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"])


def eval_command(opts: dict, name: str, row: Row, checkpoint: Path, eval_o: list[str]) -> list[str]:
    """The ``python eval.py`` call of one row (resumable: ``resume=true``)."""
    s = scenes(opts)
    cmd = [
        sys.executable,
        "eval.py",
        f"checkpoint={checkpoint}",
        f"out={opts['out'] / EVAL_DIR / row_dir(name)}",
        f"n_scenes={len(s)}",
        f"first_scene={s.start}",
        f"workers={opts['workers']}",
        f"envs_per_worker={opts['envs_per_worker']}",
        f"device={opts['device']}",
        f"n_videos={opts['n_videos']}",
        "resume=true",
        "progress=false",
        f"max_steps={'null' if opts['max_steps'] is None else opts['max_steps']}",
    ]
    if not row.trained_here:  # the dropout rows are named dropout:<mask> by eval.py itself
        cmd.append(f"names=['{name}']")
    return cmd + list(row.overrides) + list(eval_o)


def rejected_override(overrides: list[str]) -> str | None:
    """None when ``conf/eval.yaml`` composes with ``overrides`` (as eval.py would), else the
    reason it does not (e.g. an option this forcediff does not have yet)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
            compose("eval", overrides=list(overrides))
    except Exception as e:  # noqa: BLE001  (Hydra's override and composition errors)
        return str(e).splitlines()[0]
    finally:
        GlobalHydra.instance().clear()
    return None


def recorded(opts: dict, name: str, checkpoint: Path) -> list[int]:
    """Scene indices of the row already recorded for this checkpoint (kept by ``resume=true``)."""
    from forcediff.workspace.evaluate import checkpoint_jobs, recorded_scenes

    job = checkpoint_jobs([str(checkpoint)], opts["out"] / EVAL_DIR / row_dir(name), names=[name])[0]
    return recorded_scenes(job, scenes(opts), opts["max_steps"])


def evaluation_plan(opts: dict, task: dict, num_epochs: int, eval_o: list[str]) -> dict[str, list]:
    """{"todo": [(row name, eval.py command)], "done": [...], "waiting": [...], "gone": [...],
    "rejected": [(row name, reason)]}: which selected rows this call evaluates, which are
    complete, whose policy is not trained yet, whose policy was trained in an earlier session
    and has no weights on this machine (its records incomplete), and whose overrides eval.py
    does not accept."""
    plan: dict[str, list] = {"todo": [], "done": [], "waiting": [], "gone": [], "rejected": []}
    for name, row in ROWS.items():
        if not opts["selection"].wants("evaluate", name):
            continue
        rd = trained_run(opts, row)
        st = train_status(rd, num_epochs)
        if not st.done:
            plan["waiting"].append(name)
            continue
        study.check_env(rd, task["env"])
        ck = row_checkpoint(opts, row, rd)
        if st.archived and not ck.exists():   # its weights were not kept: only its records count
            complete = study_archive.records_complete(opts["out"] / EVAL_DIR / row_dir(name), scenes(opts))
            plan["done" if complete else "gone"].append(name)
            continue
        if len(recorded(opts, name, ck)) == len(scenes(opts)):
            plan["done"].append(name)
            continue
        why = rejected_override([*row.overrides, *eval_o])
        if why is not None:
            plan["rejected"].append((name, why))
        else:
            plan["todo"].append((name, eval_command(opts, name, row, ck, eval_o)))
    return plan


def evaluate_rows(opts: dict, task: dict, num_epochs: int, log, eval_o: list[str]) -> list:
    """Run the plan's eval.py calls; returns the rejected rows."""
    plan = evaluation_plan(opts, task, num_epochs, eval_o)
    for name in plan["done"]:
        say(f"evaluate: {name} has all {len(scenes(opts))} scenes recorded, skipped")
    for name in plan["waiting"]:
        say(
            f"evaluate: {name}: its policy {ROWS[name].policy} is not trained yet "
            f"({trained_run(opts, ROWS[name])}), skipped"
        )
    for name in plan["gone"]:
        rd = trained_run(opts, ROWS[name])
        say(
            f"evaluate: {name}: its policy {ROWS[name].policy} was trained in an earlier session and "
            f"its checkpoint is not kept ({rd}), so its missing scenes cannot be evaluated here; "
            "skipped (retrain the policy to evaluate the row again)"
        )
    for name, cmd in plan["todo"]:
        try:
            log.run(f"evaluate:{name}", cmd)
        finally:   # each row's records are archived as soon as its call ends (or fails)
            save_archive(opts, num_epochs, log)
    return plan["rejected"]


# ----------------------------------------------------------------------------- report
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


def comparisons(summaries: dict[str, dict], reference: dict[str, dict]) -> dict[str, dict]:
    """{row: {"reference": name, outcome: {"k", "n", "k_ref", "n_ref", "z", "p"}}}: each row
    against its study row (:func:`forcediff.analysis.stats.two_proportion_ztest`)."""
    from forcediff.analysis.stats import two_proportion_ztest

    out = {}
    for name, s in summaries.items():
        ref_name = ROWS[name].reference
        ref = reference.get(ref_name)
        if ref is None:
            continue
        c: dict = {"reference": ref_name}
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


def shown_path(path: Path) -> str:
    """``path`` relative to the repository when inside it (as a report names it), else as is."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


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


def dropout_table(opts: dict, summaries: dict, reference: dict) -> list[str]:
    """Markdown lines: each ``dropout:<mask>`` row beside its dedicated policy (outcomes and failed
    reactions per episode) and the cost of one training against four; [] without a dropout row."""
    names = [n for n in summaries if ROWS[n].trained_here]
    if not names:
        return []
    lines = [
        "| mask | success (one model / dedicated) | excessive force | timeout "
        "| failed reactions per episode |",
        "|---|---|---|---|---|",
    ]
    for n in names:
        sm, ref = summaries[n], reference.get(ROWS[n].reference)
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


def handoff_table(summaries: dict, reference: dict) -> list[str]:
    """Markdown lines: the commanded path's step-to-step jump of each hand-off row beside its
    study row (the study executes whole chunks); [] without a hand-off row."""
    names = [n for n in summaries if any(o.startswith("execution.handoff=") for o in ROWS[n].overrides)]
    if not names:
        return []
    lines = [
        "| row | chunks sampled | jump at a chunk's first step (mm, mean) | jump at other steps (mm, mean) "
        "| largest jump (mm) | failed reactions |",
        "|---|---|---|---|---|---|",
    ]
    refs = list(dict.fromkeys(ROWS[n].reference for n in names))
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


def report_markdown(opts: dict, summaries: dict, comps: dict, missing: list[str],
                    reference: dict | None = None, kept: list[str] | None = None) -> str:
    s = scenes(opts)
    lines = [
        f"# Beyond the paper ({opts['scale']} scale)",
        "",
        f"Command: `python experiments/beyond_study.py scale={opts['scale']}`. Scenes: `eval_seed` indices "
        f"{s.start}–{s.stop - 1} (the study's), step limit {opts['max_steps'] or '120 s'}. Each row is "
        "compared with the study's row of the same mask "
        f"(`{shown_path(opts['study_results'])}/summaries.json`) by "
        "two-proportion z-tests (p < 0.05 = significant).",
        "",
        "| row | eval.py options | n | success | 95 % CI | excessive force | timeout | reference | "
        "ref. success | z (success) | p | ref. excessive force | z (exc. force) | p |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, sm in summaries.items():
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
        lines.append("| " + " | ".join(cells) + " |")
    one_model = dropout_table(opts, summaries, reference or {})
    if one_model:
        lines += ["", "## One model for every sensor set", "", *one_model]
    guard = [
        guard_verdict(n, summaries[n], comps[n]) for n in summaries if n.endswith("+guard") and n in comps
    ]
    if guard:
        lines += ["", "## The gentleness guard", "", *guard]
    handoff = handoff_table(summaries, reference or {})
    if handoff:
        lines += ["", "## Chunk hand-off", "", *handoff]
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
    comps = comparisons(summaries, reference)
    (out / "summaries.json").write_text(json.dumps(json_safe(summaries), indent=2) + "\n")
    (out / "comparisons.json").write_text(json.dumps(json_safe(comps), indent=2) + "\n")
    path = out / "report.md"
    missing = [n for n in ROWS if n not in summaries]
    path.write_text(report_markdown(opts, summaries, comps, missing, reference, kept=list(kept)))
    return path


# ----------------------------------------------------------------------------- main
def main(argv: list[str]) -> Path | None:
    from omegaconf import OmegaConf

    opts, train_o, eval_o = parse_args(argv)
    sel: Selection = opts["selection"]
    opts["out"].mkdir(parents=True, exist_ok=True)
    restored = restore_archives(opts)
    log = study.Log(opts["out"])
    if restored:
        say(f"restored {restored} files of earlier sessions from the archives")
    log.commands.append(f"# beyond: {shlex.join([sys.executable, __file__, *argv])}")
    t0 = time.perf_counter()
    cfg = study.training_config(opts["scale"], train_o)  # the study's training config (dataset, budget)
    task = OmegaConf.to_container(cfg.task, resolve=True)
    num_epochs = int(cfg.training.num_epochs)
    train_it = sel.wants("train", DROPOUT_ABLATION)
    dataset = (
        study.collect(opts, task, log) if sel.stage("collect") or train_it else study.dataset_path(opts, task)
    )
    if train_it:
        study.train_policy(opts, DROPOUT_ABLATION, dataset, num_epochs, task["env"], log, train_o, eval_o=[])
        save_archive(opts, num_epochs, log)
    try:
        rejected = evaluate_rows(opts, task, num_epochs, log, eval_o) if sel.stage("evaluate") else []
    except StudyError as e:
        raise SystemExit(f"[beyond] evaluate: {e}") from None
    path = None
    if sel.stage("report"):
        path = report(opts)
        say(f"report: {path}  (this call {time.perf_counter() - t0:.0f} s)")
    log.save()
    save_archive(opts, num_epochs, log)
    if rejected:
        raise SystemExit(
            "[beyond] evaluate: eval.py does not accept the options of "
            + "; ".join(f"{n} ({' '.join(ROWS[n].overrides)}: {why})" for n, why in rejected)
            + ". This forcediff's eval.py lacks them; the other rows are evaluated and reported."
        )
    return path


if __name__ == "__main__":
    main(sys.argv[1:])
