"""Beyond the paper, judged on the ablation study's scenes, in one resumable command.

    python experiments/beyond_study.py scale=desk          # after experiments/ablation_study.py scale=desk
    python experiments/beyond_study.py scale=desk only=evaluate:dropout:tactile
    python experiments/beyond_study.py scale=smoke n_scenes=2 max_steps=50

Rows (:data:`~forcediff.study.beyond_rows.ROWS`), each evaluated with ``python eval.py`` on the
study's scenes ``eval_seed(first_scene ..)`` and compared with the study's row of the same mask
in ``STUDY_RESULTS/summaries.json`` (two-proportion z-tests of success and excessive force):

- ``dropout:<mask>``: one policy trained with modality dropout (``+ablation=dropout``, the
  study's dataset and step budget) evaluated under each of the four masks (``mask=<mask>``);
- ``baseline+guard``, ``wrench_tactile+guard``: the study's trained policies with the
  gentleness guard (``guard=on``);
- ``wrench_tactile+ensemble``, ``wrench_tactile+blend``: the study's ``wrench_tactile`` with
  a smooth chunk hand-off (``execution.handoff=ensemble|blend``).

Stages, each resumable like the study's (finished training and recorded episodes are kept):
``collect`` (the study's dataset, when missing), ``train`` (the dropout policy in
``OUT/train/dropout/``), ``evaluate`` (``OUT/eval/<row>/``), ``report`` (``RESULTS/``:
report.md, summaries.json, comparisons.json; :mod:`forcediff.study.beyond_report`). A row
whose option eval.py does not accept stops the evaluate stage with a message naming it, after
every other row (and the report).

Like the study, it archives what is final (the rows' episode records, the dropout run's
summary and config, its log) in ``RESULTS/archive/`` after each stage and restores it at the
start of a call, together with the study's own archive (``STUDY_RESULTS/archive/`` into
``STUDY_OUT``), so another machine goes on from it. A row whose records are on no machine any
more keeps its entry of ``RESULTS/summaries.json`` when it covers the same scenes and step
limit; the report lists such rows under "Kept from an earlier call".

Settings: ``conf/study/beyond.yaml`` (``KEY=VALUE``); ``train.<key>=v`` and ``eval.<key>=v``
are passed on to train.py / eval.py.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

from forcediff.modalities import DROPOUT_ABLATION
from forcediff.study import archive
from forcediff.study.archive import restore_archive
from forcediff.study.beyond_report import report
from forcediff.study.beyond_rows import ROWS, Row, default_study_folders, row_dir, say, scenes
from forcediff.study.config import BEYOND_CONFIG, compose_study, settings, split_arguments
from forcediff.study.evaluation import check_env, exported_from
from forcediff.study.log import Log
from forcediff.study.plan import (
    ROOT,
    SHIPPED_POLICY,
    dataset_path,
    parse_selection,
    take_stop_after_epoch,
    training_config,
)
from forcediff.study.resume import EVAL_DIR, TRAIN_DIR, train_status
from forcediff.study.selection import StudyError
from forcediff.study.training import collect, train_policy

BEYOND_PROGRAM = "python experiments/beyond_study.py"
"""The beyond study's command (as its messages name it)."""


def parse_args(argv: list[str], program: str = BEYOND_PROGRAM) -> tuple[dict, list[str], list[str]]:
    """``KEY=VALUE`` arguments -> (settings, train.py overrides, eval.py overrides); SystemExit
    with one line naming a bad argument."""
    mine, train_o, eval_o = split_arguments(argv, program)
    opts = settings(compose_study(BEYOND_CONFIG, mine))
    scale = opts["scale"]
    opts["stop_after_epoch"] = take_stop_after_epoch(train_o)
    opts["curve"] = False  # train_policy: no learning curve for the dropout policy
    opts["out"] = Path(opts["out"] or f"outputs/beyond_{scale}").resolve()
    opts["study_out"], study_results = default_study_folders(scale, opts["study_out"])
    opts["results"] = (
        Path(opts["results"]).resolve()
        if opts["results"]
        else (ROOT / "results" / "desk_beyond" if scale == "desk" else opts["out"] / "results")
    )
    opts["study_results"] = Path(opts["study_results"]).resolve() if opts["study_results"] else study_results
    opts["selection"] = parse_selection(opts)
    return opts, train_o, eval_o


def archived_here(opts: dict) -> bool:
    """Whether this call keeps an archive: not when ``RESULTS`` lies inside ``OUT`` (the smoke
    scale's default), where it would only copy the working folder into itself."""
    out, res = Path(opts["out"]).resolve(), Path(opts["results"]).resolve()
    return res != out and out not in res.parents


def restore_archives(opts: dict) -> int:
    """Copy back, where missing, what earlier sessions archived: this study's (``RESULTS/archive``
    into ``OUT``) and the ablation study's (``STUDY_RESULTS/archive`` into ``STUDY_OUT``, whose
    finished runs then count as trained, see :func:`train_status`). Returns the files copied."""
    n = restore_archive(opts) if archived_here(opts) else 0
    return n + restore_archive({"out": opts["study_out"], "results": opts["study_results"]})


def save_archive(opts: dict, num_epochs: int, log) -> int:
    """Mirror what is final in ``OUT`` (the rows' episode records, the finished dropout run's
    summary and config, the log) into ``RESULTS/archive``; returns the files changed."""
    if not archived_here(opts):
        return 0
    log.save()
    dropout_done = train_status(opts["out"] / TRAIN_DIR / DROPOUT_ABLATION, num_epochs).done
    return archive.save(opts["out"], opts["results"], [DROPOUT_ABLATION] if dropout_done else [])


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
    ship = opts["study_results"] / SHIPPED_POLICY
    if row.trained_here or row.policy != SHIPPED_POLICY or not (ship / "config.json").is_file():
        return latest
    if latest.is_file():
        if not exported_from(ship, latest):
            raise StudyError(
                f"{ship} was exported from another checkpoint than {latest}; run the study's "
                f"evaluate stage (python experiments/ablation_study.py scale={opts['scale']} "
                "only=evaluate) so that it ships this run, then evaluate these rows"
            )
    return ship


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

    from forcediff.cli import CONF_DIR

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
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
        check_env(rd, task["env"])
        ck = row_checkpoint(opts, row, rd)
        if st.archived and not ck.exists():   # its weights were not kept: only its records count
            folder = opts["out"] / EVAL_DIR / row_dir(name)
            complete = archive.records_complete(folder, scenes(opts))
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


def run_beyond(argv: list[str], program: str) -> Path | None:
    """Run the selected stages with the ``KEY=VALUE`` arguments ``argv``; ``program`` (the
    script called) goes into the log. Returns the report's path (None without the report
    stage)."""
    from omegaconf import OmegaConf

    opts, train_o, eval_o = parse_args(argv)
    sel = opts["selection"]
    opts["out"].mkdir(parents=True, exist_ok=True)
    restored = restore_archives(opts)
    log = Log(opts["out"])
    if restored:
        say(f"restored {restored} files of earlier sessions from the archives")
    log.commands.append(f"# beyond: {shlex.join([sys.executable, program, *argv])}")
    t0 = time.perf_counter()
    cfg = training_config(opts["scale"], train_o)  # the study's training config (dataset, budget)
    task = OmegaConf.to_container(cfg.task, resolve=True)
    num_epochs = int(cfg.training.num_epochs)
    train_it = sel.wants("train", DROPOUT_ABLATION)
    dataset = (
        collect(opts, task, log) if sel.stage("collect") or train_it else dataset_path(opts, task)
    )
    if train_it:
        train_policy(opts, DROPOUT_ABLATION, dataset, num_epochs, task["env"], log, train_o, eval_o=[])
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


def main(argv: list[str], program: str = BEYOND_PROGRAM) -> Path | None:
    """The beyond study's command: ``--help`` / ``-h`` prints the help; anything else runs it
    (:func:`run_beyond`)."""
    if {"-h", "--help"} & set(argv):
        from forcediff.cli import CONF_DIR

        settings_file = (CONF_DIR / "study" / "beyond.yaml").read_text()
        print((__doc__ or "").strip() + "\n\nconf/study/beyond.yaml:\n\n" + settings_file)
        return None
    return run_beyond(list(argv), program)
