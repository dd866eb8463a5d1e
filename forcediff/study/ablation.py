"""The paper's force ablation study in one resumable command, top to bottom.

    python experiments/ablation_study.py scale=desk             # 2-core desktop, hours, resumable
    python experiments/ablation_study.py scale=smoke            # 2-core CPU, <= 30 min
    python experiments/ablation_study.py scale=paper            # 100 demos, 200 epochs, 40 scenes (GPU)
    python experiments/ablation_study.py scale=desk only=train:wrench_tactile \\
        train.training.stop_after_epoch=2
    python experiments/ablation_study.py scale=desk stop_after=train
    python experiments/ablation_study.py scale=desk --cfg job   # print the plan, run nothing

(``forcediff-study`` is the same command.) Stages (docs/study.md has the details); every one
keeps what is finished and continues what is half done, so the same command, run again after a
kill or in the next session, goes on:

0. ``pretrain``: the encoder weights the training config starts from
   (``policy.camera_pretrained=sim`` / ``tactile_pretrained=sim``), built by
   ``forcediff-pretrain``'s job when a file is missing;
1. ``collect``: the demonstrations (``task.n_demos`` + ``task.n_val_demos``) with the task's
   demonstrator and env, once (``dataset=PATH`` gives a buffer instead);
2. ``train``: the four policies one after the other, each in its fixed run dir
   ``OUT/train/<ablation>/`` (a finished one is skipped, a partial one continues from its
   ``latest.pt`` with ``resume=true``); the learning-curve policy (``wrench_tactile``) is
   evaluated after each quarter of its budget on the learning-curve scenes;
3. ``evaluate``: the four policies and the reference rows (the demonstrator, the oracle) on the same scenes
   ``eval_seed(first_scene ..)`` (``OUT/eval/<name>/``; recorded episodes are kept);
4. ``influence``: modality influence of every policy on real observations (cached per policy);
5. ``report``: ``RESULTS/`` (report.md, summaries.json, table.csv, episodes.csv,
   learning_curve.csv, figures/), built from whatever is finished so far.

Settings: ``conf/study/ablation.yaml`` (``KEY=VALUE``); ``train.<key>=v`` and ``eval.<key>=v``
are passed on to train.py / the evaluation (``train.training.stop_after_epoch=N`` ends every
training call of this run after epoch N: a time limit for one session).
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

from forcediff.study.archive import archive_dir, restore_archive, save_archive
from forcediff.study.evaluation import evaluate_all
from forcediff.study.influence import influence
from forcediff.study.log import Log, say
from forcediff.study.plan import ABLATIONS, ROOT, dataset_path, parse_args, training_config
from forcediff.study.pretraining import pretrain_missing
from forcediff.study.report import report
from forcediff.study.training import collect, train_policy


def plan_text(opts: dict, train_o: list[str], eval_o: list[str]) -> str:
    """The resolved plan of one call as YAML: every setting, the stages and policies selected,
    and the overrides handed on (what ``--cfg job`` prints)."""
    import yaml

    sel = opts["selection"]
    shown = {k: str(v) if isinstance(v, Path) else v for k, v in opts.items() if k != "selection"}
    shown["selection"] = {
        "only": {s: None if n is None else sorted(n) for s, n in sel.only.items()},
        "stop_after": sel.stop_after,
        "names": None if sel.names is None else sorted(sel.names),
    }
    shown["train_overrides"], shown["eval_overrides"] = list(train_o), list(eval_o)
    return yaml.safe_dump(shown, sort_keys=False)


def run_study(argv: list[str], program: str) -> Path | None:
    """Run the study's selected stages with the ``KEY=VALUE`` arguments ``argv``; ``program``
    (the script or command called) goes into the log. Returns the report's path (None without
    the report stage)."""
    from omegaconf import OmegaConf

    opts, train_o, eval_o = parse_args(argv)
    sel = opts["selection"]
    out: Path = opts["out"]
    out.mkdir(parents=True, exist_ok=True)
    restored = restore_archive(opts)
    log = Log(out)
    if restored:
        say(f"restored {restored} files of earlier sessions from {archive_dir(opts['results'])}")
    log.commands.append(f"# study: {shlex.join([sys.executable, program, *argv])}")
    t0 = time.perf_counter()
    cfg = training_config(opts["scale"], train_o)
    task = OmegaConf.to_container(cfg.task, resolve=True)
    num_epochs = int(cfg.training.num_epochs)
    if sel.stage("pretrain"):
        pretrain_missing(OmegaConf.to_container(cfg.policy, resolve=True), ROOT, log)
    needs_data = sel.stage("collect") or sel.stage("train")
    dataset = collect(opts, task, log) if needs_data else dataset_path(opts, task)
    waiting = False
    if sel.stage("train"):
        done = [train_policy(opts, a, dataset, num_epochs, task["env"], log, train_o, eval_o)
                for a in ABLATIONS if sel.wants("train", a)]
        waiting = not all(done) and not sel.only
        if waiting:
            say("training is not finished (epoch limit of this call): evaluation waits for it; "
                "the report shows what is finished")
    save_archive(opts, num_epochs, log)
    if sel.stage("evaluate") and not waiting:
        try:
            evaluate_all(opts, task, num_epochs, log, eval_o)
        finally:   # the recorded episodes survive a kill or a failure
            save_archive(opts, num_epochs, log)
    if sel.stage("influence") and not waiting:
        influence(opts, dataset, num_epochs, log)
        save_archive(opts, num_epochs, log)
    path = None
    if sel.stage("report"):
        path = report(opts, cfg, dataset, num_epochs, log, argv)
        say(f"report: {path}  (this call {time.perf_counter() - t0:.0f} s)")
    log.save()
    return path


def help_text(program: str) -> str:
    """The command's help: this module's docstring (naming ``program``, the script or the
    installed command called) and the settings file."""
    from forcediff.cli import CONF_DIR

    doc = __doc__ or ""
    if not program.endswith(".py"):
        doc = doc.replace("python experiments/ablation_study.py", Path(program).name)
    settings_file = (CONF_DIR / "study" / "ablation.yaml").read_text()
    return doc.strip() + "\n\nconf/study/ablation.yaml:\n\n" + settings_file


def main(argv: list[str], program: str) -> Path | None:
    """The study's command: ``--help`` / ``-h`` prints the help, ``--cfg job`` the plan;
    anything else runs the study (:func:`run_study`)."""
    argv = list(argv)
    if {"-h", "--help"} & set(argv):
        print(help_text(program))
        return None
    if "--cfg" in argv:
        i = argv.index("--cfg")
        rest = argv[:i] + argv[i + 2:]
        print(plan_text(*parse_args(rest)), end="")
        return None
    return run_study(argv, program)
