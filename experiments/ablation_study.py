"""The paper's force ablation study in one resumable command.

    python experiments/ablation_study.py scale=desk             # 2-core desktop, hours, resumable
    python experiments/ablation_study.py scale=smoke            # 2-core CPU, <= 30 min
    python experiments/ablation_study.py scale=paper            # 100 demos, 200 epochs, 40 scenes (GPU)
    python experiments/ablation_study.py scale=desk only=train:wrench_tactile \
        train.training.stop_after_epoch=2
    python experiments/ablation_study.py scale=desk stop_after=train

Stages (docs/study.md has the details); every one keeps what is finished and continues what
is half done, so the same command, run again after a kill or in the next session, goes on:

1. ``collect``: the demonstrations (``task.n_demos`` + ``task.n_val_demos``) with the task's
   expert and env, once (``dataset=PATH`` gives a buffer instead);
2. ``train``: the four policies one after the other, each in its fixed run dir
   ``OUT/train/<ablation>/`` (a finished one is skipped, a partial one continues from its
   ``latest.pt`` with ``resume=true``); the learning-curve policy (``wrench_tactile``) trains
   in pieces ending at each quarter of its budget, and after each piece its checkpoint is
   evaluated on the learning-curve scenes (``OUT/curve/epoch_NNNN/``);
3. ``evaluate``: the four policies and the scripted expert on the same scenes
   ``eval_seed(first_scene ..)`` (``OUT/eval/<name>/``; recorded episodes are kept);
4. ``influence``: modality influence of every policy on real observations (cached per policy);
5. ``report``: ``RESULTS/`` (report.md, summaries.json, table.csv, episodes.csv,
   learning_curve.csv, figures/), built from whatever is finished so far.

Arguments are ``key=value``: ``scale`` (desk | smoke | paper | test), ``out`` (working folder,
default ``outputs/ablation_<scale>``), ``results`` (default ``results/desk`` for desk, else
``OUT``), ``only`` (``stage`` or ``stage:name``, comma-separated), ``stop_after`` (a stage),
``n_scenes``, ``first_scene``, ``max_steps``, ``workers``, ``envs_per_worker`` (episodes each
evaluation worker steps in lockstep with one batched inference; 8 at the desk scale, else 1),
``n_videos``, ``device``, ``dataset``,
``influence_windows``, ``curve`` (true/false), ``curve_first_scene``, ``curve_n_scenes``,
``curve_points``, ``expert`` (true/false), ``ship`` (true/false: export ``wrench_tactile`` as int8
to ``RESULTS/wrench_tactile/`` and evaluate that export; on at the desk scale);
``train.<key>=v`` and ``eval.<key>=v`` are passed on to train.py / the evaluation
(``train.training.stop_after_epoch=N`` ends every training call of this run after epoch N: a
time limit for one session).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from forcediff.analysis.study_report import EXPERT, PAPER_FAILED_REACTIONS, POLICIES  # noqa: E402
from forcediff.workspace import study_archive  # noqa: E402
from forcediff.workspace.study import (  # noqa: E402
    CURVE_DIR,
    EVAL_DIR,
    TRAIN_DIR,
    Selection,
    StudyError,
    curve_epochs,
    next_stop,
    run_facts,
    run_started_s,
    train_command,
    train_status,
    training_wall_s,
)
from forcediff.workspace.study_archive import archive_dir, check_archived_config  # noqa: E402

ABLATIONS = POLICIES
CURVE_POLICY = "wrench_tactile"
__all__ = ["ABLATIONS", "PAPER_FAILED_REACTIONS", "main", "parse_args"]

SCALES: dict[str, dict] = {
    # evaluation side of each training scale (conf/scale/<name>.yaml sets demos and the budget)
    "desk": {"n_scenes": 40, "max_steps": None, "n_videos": 2, "influence_windows": 64, "curve": True,
             "ship": True, "envs_per_worker": 8},
    "smoke": {"n_scenes": 2, "max_steps": None, "n_videos": 1, "influence_windows": 8, "curve": False,
              "ship": False, "envs_per_worker": 1},
    "paper": {"n_scenes": 40, "max_steps": None, "n_videos": 3, "influence_windows": 256, "curve": True,
              "ship": False, "envs_per_worker": 1},
    "test": {"n_scenes": 1, "max_steps": 10, "n_videos": 0, "influence_windows": 4, "curve": False,
             "ship": False, "envs_per_worker": 1},
}
DEFAULTS = {
    "scale": "smoke",
    "out": None,
    "results": None,
    "workers": "auto",
    "device": "auto",
    "dataset": None,
    "only": None,
    "stop_after": None,
    "first_scene": 0,
    "expert": True,
    "curve_first_scene": 40,
    "curve_n_scenes": 10,
    "curve_points": 4,
}
"""Study options; the learning curve's scenes are eval_seed 40-49 (issue: tune on 40-99 only)."""
INT_KEYS = (
    "n_scenes",
    "n_videos",
    "influence_windows",
    "first_scene",
    "curve_first_scene",
    "curve_n_scenes",
    "curve_points",
    "envs_per_worker",
)
BOOL_KEYS = ("expert", "curve", "ship")
SHIPPED_POLICY = CURVE_POLICY
"""The one trained policy committed with the results (``RESULTS/<name>/``), and evaluated from there."""
SHIP_DTYPE = "int8"
"""Storage of the shipped export: per-channel int8 weights (about a quarter of float32)."""
STOP_AFTER_EPOCH = "training.stop_after_epoch"


def _bool(v) -> bool:
    return str(v).lower() in ("1", "true", "yes", "on")


def split_arguments(argv: list[str], defaults: dict, more_keys,
                    script: str) -> tuple[dict, list[str], list[str]]:
    """``key=value`` arguments -> (``defaults`` updated with the known keys, ``train.<key>=v``
    as train.py overrides, ``eval.<key>=v`` as evaluation overrides); known keys are those of
    ``defaults`` and ``more_keys``. Raises SystemExit naming a malformed or unknown argument."""
    opts: dict = dict(defaults)
    train_o, eval_o = [], []
    known = sorted({*defaults, *more_keys})
    for a in argv:
        k, eq, v = a.partition("=")
        if not eq:
            raise SystemExit(f"argument {a!r} is not key=value (see the docstring: {script})")
        if k.startswith("train."):
            train_o.append(f"{k[6:]}={v}")
        elif k.startswith("eval."):
            eval_o.append(f"{k[5:]}={v}")
        elif k in known:
            opts[k] = v
        else:
            raise SystemExit(f"unknown key {k!r}; known: {known}, train.<key>, eval.<key>")
    return opts, train_o, eval_o


def parse_args(argv: list[str]) -> tuple[dict, list[str], list[str]]:
    """``key=value`` arguments -> (settings, train.py overrides, evaluation overrides).

    ``train.training.stop_after_epoch=N`` is taken out of the train overrides into
    ``opts["stop_after_epoch"]`` (the study combines it with the learning-curve pieces)."""
    opts, train_o, eval_o = split_arguments(argv, DEFAULTS, SCALES["desk"], __file__)
    if opts["scale"] not in SCALES:
        raise SystemExit(f"scale={opts['scale']!r}: choose one of {list(SCALES)}")
    for k, v in SCALES[opts["scale"]].items():
        opts.setdefault(k, v)
    try:
        for k in INT_KEYS:
            opts[k] = int(opts[k])
    except ValueError as e:
        raise SystemExit(f"{k}={opts[k]!r} is not an integer") from e
    for k in BOOL_KEYS:
        opts[k] = _bool(opts[k])
    if opts["max_steps"] in ("null", "None", ""):
        opts["max_steps"] = None
    elif opts["max_steps"] is not None:
        opts["max_steps"] = int(opts["max_steps"])
    opts["stop_after_epoch"] = None
    for o in list(train_o):
        if o.startswith(STOP_AFTER_EPOCH + "="):
            train_o.remove(o)
            v = o.split("=", 1)[1]
            opts["stop_after_epoch"] = None if v in ("null", "None", "") else int(v)
    opts["out"] = Path(opts["out"] or f"outputs/ablation_{opts['scale']}").resolve()
    default_results = ROOT / "results" / "desk" if opts["scale"] == "desk" else opts["out"]
    opts["results"] = Path(opts["results"]).resolve() if opts["results"] else default_results
    try:
        opts["selection"] = Selection.parse(opts["only"], opts["stop_after"])
    except StudyError as e:
        raise SystemExit(str(e)) from None
    opts["train_overrides"] = list(train_o)
    return opts, train_o, eval_o


def restore_archive(opts: dict) -> int:
    """Copy the archive of earlier sessions (``RESULTS/archive``) into ``OUT`` where it lacks it."""
    if Path(opts["results"]).resolve() == Path(opts["out"]).resolve():
        return 0
    return study_archive.restore(opts["out"], opts["results"])


def save_archive(opts: dict, num_epochs: int, log: "Log") -> None:
    """Mirror what is final in ``OUT`` (records, finished runs' summaries, influence, the log)
    into ``RESULTS/archive``, so that another machine goes on from it."""
    if Path(opts["results"]).resolve() == Path(opts["out"]).resolve():
        return
    log.save()
    finished = [a for a in ABLATIONS if train_status(run_dir(opts, a), num_epochs).done]
    study_archive.save(opts["out"], opts["results"], finished)


def study_config(opts: dict) -> dict:
    """The study's resolved training config (``+ablation=baseline``), for comparing archived runs."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(training_config(opts["scale"], opts["train_overrides"]), resolve=True)


class Log:
    """Stage timings and the exact commands of every session, kept in ``OUT/timings.json`` and
    ``OUT/commands.txt`` (appended to, so the report shows all the study's work)."""

    def __init__(self, out: Path):
        self.out = out
        t, c = out / "timings.json", out / "commands.txt"
        self.stages = json.loads(t.read_text()) if t.is_file() else []
        self.commands = c.read_text().splitlines() if c.is_file() else []

    def _stage(self, name: str, t0: float, rc: int) -> None:
        self.stages.append(
            {
                "stage": name,
                "wall_s": round(time.perf_counter() - t0, 1),
                "rc": rc,
                "when": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            }
        )
        self.save()

    def run(self, name: str, cmd: list[str]) -> None:
        self.commands.append(shlex.join(cmd))
        print(f"\n[ablation] {name}: {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "disabled"))
        r = subprocess.run(cmd, cwd=ROOT, env=env)
        self._stage(name, t0, r.returncode)
        if r.returncode != 0:
            raise SystemExit(
                f"[ablation] stage '{name}' failed (exit {r.returncode}); see the output above. "
                "Run the same command again to continue."
            )

    def timed(self, name: str, description: str, fn):
        self.commands.append(f"# in-process: {description}")
        print(f"\n[ablation] {name}: {description}", flush=True)
        t0 = time.perf_counter()
        res = fn()
        self._stage(name, t0, 0)
        return res

    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "commands.txt").write_text("\n".join(self.commands) + "\n")
        (self.out / "timings.json").write_text(json.dumps(self.stages, indent=2) + "\n")


def say(msg: str) -> None:
    print(f"[ablation] {msg}", flush=True)


# ----------------------------------------------------------------------------- config
def training_config(scale: str, train_o: list[str]):
    """The composed training config (``+ablation=baseline``; the four differ only in masks)."""
    from hydra import compose, initialize_config_dir

    import forcediff.workspace.config  # noqa: F401  (registers the training schema)

    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose("config", overrides=["+ablation=baseline", f"scale={scale}", *train_o])


def dataset_path(opts: dict, task: dict) -> Path:
    if opts["dataset"]:
        return Path(opts["dataset"]).resolve()
    p = Path(task["dataset_path"])
    return p if p.is_absolute() else (Path.cwd() / p).resolve()


# ----------------------------------------------------------------------------- 1. collect
def collect(opts: dict, task: dict, log: Log) -> Path:
    from forcediff.collect import ensure_dataset
    from forcediff.workspace.train import dataset_ready

    path = dataset_path(opts, task)
    wanted = int(task["n_demos"]) + int(task.get("n_val_demos") or 0)
    if opts["dataset"]:
        if not path.exists():
            raise SystemExit(f"dataset={path} does not exist")
        return path
    if dataset_ready(path, wanted):
        say(f"collect: {path} already holds >= {wanted} demonstrations, skipped")
        return path
    desc = (
        f"forcediff.collect.ensure_dataset({str(path)!r}, n_demos={wanted}, env={task['env']}, "
        f"agent={task['agent']}, workers={task['collect_workers']}, "
        f"perturbation={task.get('collect_perturbation')})"
    )
    log.timed(
        "collect",
        desc,
        lambda: ensure_dataset(
            path,
            wanted,
            env=task["env"],
            agent=task["agent"],
            workers=task["collect_workers"],
            max_attempts=task.get("collect_max_attempts"),
            progress=True,
            perturbation=task.get("collect_perturbation"),
        ),
    )
    return path


# ----------------------------------------------------------------------------- 2. train (+ curve)
def run_dir(opts: dict, ablation: str) -> Path:
    return opts["out"] / TRAIN_DIR / ablation


def curve_dir(opts: dict, epoch: int) -> Path:
    return opts["out"] / CURVE_DIR / f"epoch_{epoch:04d}"


def curve_scenes(opts: dict) -> range:
    return range(opts["curve_first_scene"], opts["curve_first_scene"] + opts["curve_n_scenes"])


def evaluate_curve_point(opts: dict, env: dict, rd: Path, epoch: int, step: int, log: Log, eval_o) -> None:
    """Evaluate the run's ``latest.pt`` (after ``epoch`` epochs) on the learning-curve scenes."""
    from forcediff.workspace.evaluate import checkpoint_jobs, evaluate, recorded_scenes

    out = curve_dir(opts, epoch)
    ck = str(rd / "checkpoints" / "latest.pt")
    scenes = curve_scenes(opts)
    jobs = checkpoint_jobs([ck], out, names=[CURVE_POLICY], device=opts["device"], **eval_kwargs(eval_o)[0])
    if len(recorded_scenes(jobs[0], scenes, opts["max_steps"])) == len(scenes):
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "point.json").write_text(json.dumps({"epoch": epoch, "step": step}) + "\n")
    log.timed(
        f"curve:epoch_{epoch}",
        f"forcediff.workspace.evaluate.evaluate({ck} after epoch {epoch}, "
        f"first_scene={scenes.start}, n_scenes={len(scenes)}, out={out}, resume=True)",
        lambda: evaluate(
            jobs,
            len(scenes),
            out,
            env=env,
            workers=opts["workers"],
            envs_per_worker=opts["envs_per_worker"],
            max_steps=opts["max_steps"],
            n_videos=0,
            resume=True,
            first_scene=scenes.start,
            figures=False,
            **eval_kwargs(eval_o)[1],
        ),
    )


def training_evaluation():
    """``forcediff.workspace.train_eval`` (evaluation during training) when this forcediff has it."""
    try:
        from forcediff.workspace import train_eval
    except ImportError:
        return None
    return train_eval


def curve_overrides(opts: dict, num_epochs: int) -> list[str]:
    """train.py overrides that make the trainer evaluate the learning-curve scenes every
    ``num_epochs / curve_points`` epochs (and after the last)."""
    scenes = curve_scenes(opts)
    o = [f"training.eval_every={max(1, num_epochs // opts['curve_points'])}",
         f"training.eval_scenes.first_scene={scenes.start}", f"training.eval_scenes.n_scenes={len(scenes)}",
         "training.eval_scenes.video=false"]
    if opts["max_steps"] is not None:
        o.append(f"training.eval_scenes.max_steps={opts['max_steps']}")
    return o


def train_policy(
    opts: dict,
    ablation: str,
    dataset: Path,
    num_epochs: int,
    env: dict,
    log: Log,
    train_o: list[str],
    eval_o: list[str],
) -> bool:
    """Train (or continue) one policy until done or the session's epoch limit; returns done.

    The learning-curve policy is evaluated at each curve point either by the trainer itself
    (``training.eval_every``, when this forcediff has it) or, without it, by training in pieces
    that end at the points and evaluating each piece's checkpoint."""
    rd = run_dir(opts, ablation)
    with_curve = opts["curve"] and ablation == CURVE_POLICY
    by_trainer = with_curve and training_evaluation() is not None
    extra = curve_overrides(opts, num_epochs) if by_trainer else []
    points = curve_epochs(num_epochs, opts["curve_points"]) if with_curve and not by_trainer else []
    while True:
        st = train_status(rd, num_epochs)
        if st.archived:
            try:
                check_archived_config(rd, study_config(opts), opts["results"])
            except StudyError as e:
                raise SystemExit(f"[ablation] train: {e}") from None
            say(f"train: {ablation} finished in an earlier session ({st.global_step} steps; its results are "
                f"in {archive_dir(opts['results'])}, its checkpoints are not kept), skipped")
            return True
        if st.state == "new" and with_curve and (opts["out"] / CURVE_DIR).exists():
            import shutil

            say(f"train: {ablation} starts afresh; removing its stale curve {opts['out'] / CURVE_DIR}")
            shutil.rmtree(opts["out"] / CURVE_DIR)
        if st.epoch in points:
            evaluate_curve_point(opts, env, rd, st.epoch, st.global_step, log, eval_o)
        if st.done:
            say(f"train: {ablation} is finished ({st.epoch} epochs, {st.global_step} steps), skipped")
            return True
        if st.epoch >= num_epochs:  # the final checkpoint without its summary: resume writes it
            target = num_epochs
        else:
            target = next_stop(st.epoch, num_epochs, points, opts["stop_after_epoch"])
            if target is None:
                say(
                    f"train: {ablation} stopped after epoch {st.epoch} of {num_epochs} "
                    f"({STOP_AFTER_EPOCH}={opts['stop_after_epoch']}); run again to continue"
                )
                return False
        log.run(
            f"train:{ablation}",
            train_command(sys.executable, ablation, opts["scale"], dataset, rd, st, target, train_o + extra),
        )
        after = train_status(rd, num_epochs)
        if (after.epoch, after.state) == (st.epoch, st.state):
            raise SystemExit(f"[ablation] train: {ablation} did not advance past epoch {st.epoch} ({rd})")


# ----------------------------------------------------------------------------- 3. evaluate
def eval_kwargs(eval_o: list[str]) -> tuple[dict, dict]:
    """``eval.<key>=v`` -> (checkpoint_jobs kwargs, evaluate kwargs)."""
    import yaml

    job_keys = ("seed", "num_inference_steps", "inference_dtype", "compile", "n_action_steps")
    run_keys = ("latency_steps",)
    jk, rk = {}, {}
    for o in eval_o:
        k, v = o.split("=", 1)
        v = yaml.safe_load(v)
        if k in job_keys:
            jk[k] = v
        elif k in run_keys:
            rk[k] = v
        else:
            raise SystemExit(f"eval.{k}: unknown; known: {[*job_keys, *run_keys]}")
    return jk, rk


def check_env(rd: Path, env: dict) -> None:
    """The policy was trained on the study's task env (so every row sees the same scenes)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(rd / "config.yaml")
    trained = OmegaConf.to_container(cfg.task.env, resolve=True) if "env" in cfg.task else None
    if trained != env:
        raise SystemExit(
            f"[ablation] {rd}: trained on task.env {trained}, the study evaluates on {env}; "
            "retrain it (remove the run dir) or fix the scale"
        )


def shipped_policy(opts: dict, rd: Path, st) -> Path:
    """``RESULTS/<SHIPPED_POLICY>/``: the pickle-free :data:`SHIP_DTYPE` export of the run's final
    checkpoint (EMA weights, the training env), written once per checkpoint (its
    ``source.checkpoint_id``); the study evaluates this export, so the committed file is what
    the report measures. An archived run (no checkpoint here) uses the export in the results."""
    from forcediff.workspace.export import export_checkpoint

    ship = Path(opts["results"]) / SHIPPED_POLICY
    if st.archived:
        return ship
    latest = rd / "checkpoints" / "latest.pt"
    if exported_from(ship, latest):
        return ship
    say(f"ship: exporting {latest} as {SHIP_DTYPE} to {ship}")
    return export_checkpoint(latest, ship, dtype=SHIP_DTYPE)


def exported_from(ship: Path, checkpoint: Path) -> bool:
    """Whether the export folder ``ship`` holds ``checkpoint``'s weights (its
    ``source.checkpoint_id`` is the checkpoint's content id); False without an export."""
    from forcediff.workspace.export import policy_source

    if not (ship / "config.json").is_file():
        return False
    stored = json.loads((ship / "config.json").read_text()).get("source", {}).get("checkpoint_id")
    return stored == policy_source(checkpoint).content_id


def evaluation_jobs(opts: dict, task: dict, num_epochs: int, eval_o: list[str]):
    """PolicyJobs of every finished policy selected, and the expert (identified by its settings,
    so that records of an expert with other settings are evaluated again)."""
    from forcediff.analysis.records import json_safe
    from forcediff.workspace.evaluate import PolicyJob, checkpoint_jobs

    jobs = []
    for a in ABLATIONS:
        if not opts["selection"].wants("evaluate", a):
            continue
        rd = run_dir(opts, a)
        st = train_status(rd, num_epochs)
        if not st.done:
            say(f"evaluate: {a} is not trained yet ({st.state}, epoch {st.epoch}/{num_epochs}), skipped")
            continue
        check_env(rd, task["env"])
        shipped = Path(opts["results"]) / SHIPPED_POLICY / "config.json"
        if st.archived and not (opts["ship"] and a == SHIPPED_POLICY and shipped.is_file()):
            scenes = range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"])
            if not study_archive.records_complete(opts["out"] / EVAL_DIR / a, scenes):
                raise SystemExit(
                    f"[ablation] evaluate: {a} was trained in an earlier session and its checkpoint is not "
                    f"kept, but its evaluation lacks scenes of {scenes.start}..{scenes.stop - 1}; remove "
                    f"{archive_dir(opts['results']) / 'train' / a} and {rd} to train it again")
            say(f"evaluate: {a} (earlier session) has all {len(scenes)} scenes recorded, skipped")
            continue
        ck = str(rd / "checkpoints" / "latest.pt")
        if opts["ship"] and a == SHIPPED_POLICY:
            ck = str(shipped_policy(opts, rd, st))
        jobs += checkpoint_jobs([ck], opts["out"] / EVAL_DIR / a, names=[a], device=opts["device"],
                                **eval_kwargs(eval_o)[0])
    if opts["expert"] and opts["selection"].wants("evaluate", EXPERT):
        spec = dict(task["agent"])
        jobs.append(
            PolicyJob(
                EXPERT,
                opts["out"] / EVAL_DIR / EXPERT,
                spec,
                {"checkpoint": spec["_target_"], "modalities": {}, "epoch": -1, "agent": json_safe(spec)},
            )
        )
    return jobs


def evaluate_all(opts: dict, task: dict, num_epochs: int, log: Log, eval_o: list[str]) -> None:
    from forcediff.workspace.evaluate import evaluate, recorded_scenes

    jobs = evaluation_jobs(opts, task, num_epochs, eval_o)
    scenes = range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"])
    todo = [j for j in jobs if len(recorded_scenes(j, scenes, opts["max_steps"])) < len(scenes)]
    for j in jobs:
        if j not in todo:
            say(f"evaluate: {j.name} has all {len(scenes)} scenes recorded, skipped")
    if not todo:
        return
    log.timed(
        "evaluate:" + ",".join(j.name for j in todo),
        f"forcediff.workspace.evaluate.evaluate({[j.name for j in todo]}, first_scene={scenes.start}, "
        f"n_scenes={len(scenes)}, out={opts['out'] / EVAL_DIR}, env={task['env']}, "
        f"envs_per_worker={opts['envs_per_worker']}, resume=True) — "
        f"for the policies the same as python eval.py 'checkpoints=[...]' n_scenes={len(scenes)} "
        f"first_scene={scenes.start} envs_per_worker={opts['envs_per_worker']} resume=true",
        lambda: evaluate(
            todo,
            len(scenes),
            opts["out"] / EVAL_DIR,
            env=task["env"],
            workers=opts["workers"],
            envs_per_worker=opts["envs_per_worker"],
            max_steps=opts["max_steps"],
            n_videos=opts["n_videos"],
            resume=True,
            first_scene=scenes.start,
            **eval_kwargs(eval_o)[1],
        ),
    )


# ----------------------------------------------------------------------------- 4. influence
def influence(opts: dict, dataset: Path, num_epochs: int, log: Log) -> None:
    """Modality influence of every finished policy, cached in OUT/influence/<name>.json."""
    import torch

    from forcediff import load_policy
    from forcediff.analysis.influence import modality_influence, observation_windows
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workers import resolve_device

    todo = []
    for a in ABLATIONS:
        rd = run_dir(opts, a)
        st = train_status(rd, num_epochs)
        cache = opts["out"] / "influence" / f"{a}.json"
        digest = run_facts(rd, st).get("weights_digest") if st.done else None
        if not st.done or not opts["selection"].wants("influence", a):
            continue
        if cache.is_file() and json.loads(cache.read_text()).get("weights_digest") == digest:
            continue
        if st.archived:
            say(f"influence: {a} was trained in an earlier session without its influence; not computed")
            continue
        todo.append((a, rd / "checkpoints" / "latest.pt", cache, digest))
    if not todo:
        return

    def run():
        torch.set_num_threads(max(1, os.cpu_count() or 1))
        buf = ReplayBuffer.open(dataset, mode="r")
        try:
            obs = observation_windows(buf, opts["influence_windows"], seed=0)
        finally:
            buf.close()
        for a, ck, cache, digest in todo:
            rep = modality_influence(
                load_policy(ck, device=resolve_device(opts["device"])), obs, name=a, batch_size=16
            )
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({**rep.to_dict(), "weights_digest": digest}, indent=2) + "\n")

    log.timed(
        "influence",
        f"forcediff.analysis.influence.modality_influence on {opts['influence_windows']} "
        f"windows of {dataset} for {[t[0] for t in todo]}",
        run,
    )


def read_influence(opts: dict) -> dict:
    from forcediff.analysis.influence import InfluenceReport

    out = {}
    for a in ABLATIONS:
        p = opts["out"] / "influence" / f"{a}.json"
        if p.is_file():
            d = json.loads(p.read_text())
            d.pop("weights_digest", None)
            out[a] = InfluenceReport(**d)
    return out


# ----------------------------------------------------------------------------- 5. report
def versions() -> dict:
    import mujoco
    import numpy
    import torch

    import forcediff

    def git(*a):
        try:
            r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=10)
            return r.stdout.strip()
        except Exception:  # noqa: BLE001
            return ""

    return {
        "forcediff": forcediff.__version__,
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def demonstrations(cfg, dataset: Path):
    """Traces and statistics of the training demonstrations (the episodes train.py trains on)."""
    from forcediff.analysis.demonstrations import demonstration_stats, demonstration_traces
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workspace.config import validate_config
    from forcediff.workspace.train import select_episodes, split_train_val

    if not dataset.exists():
        return None, None
    c = validate_config(cfg)
    buf = ReplayBuffer.open(dataset, mode="r")
    try:
        train_eps, _ = split_train_val(select_episodes(buf, c), c)
        traces = demonstration_traces(buf, train_eps)
    finally:
        buf.close()
    return traces, demonstration_stats(traces)


def curve_rows(opts: dict, num_epochs: int) -> tuple[list[dict], list[int]]:
    """Rows of the evaluated learning-curve points, from the pieces' evaluations
    (``OUT/curve/epoch_NNNN/``) and the trainer's own (``<run>/eval_during_training.csv`` and
    ``<run>/eval/epoch_NNNN/``), and the planned epochs without any."""
    from forcediff.analysis.learning_curve import curve_row
    from forcediff.analysis.records import read_records, summarize

    scenes = curve_scenes(opts)

    def records(d: Path) -> list:
        return [r for r in read_records(d) if r.index in scenes] if (d / "episodes").is_dir() else []

    found: dict[int, tuple[int, list]] = {}
    for e in curve_epochs(num_epochs, opts["curve_points"]):
        d = curve_dir(opts, e)
        if records(d):
            found[e] = (json.loads((d / "point.json").read_text())["step"], records(d))
    te = training_evaluation()
    if te is not None:
        rd = run_dir(opts, CURVE_POLICY)
        for row in te.read_rows(rd / te.EVAL_CSV):
            e = int(row["epoch"])
            if e not in found and records(te.epoch_dir(rd, e)):
                found[e] = (int(row["step"]), records(te.epoch_dir(rd, e)))
    rows = [curve_row(e, step, summarize(recs, CURVE_POLICY), scenes=f"{scenes.start}..{scenes.stop - 1}")
            for e, (step, recs) in sorted(found.items())]
    return rows, [e for e in curve_epochs(num_epochs, opts["curve_points"]) if e not in found]


def run_wall_s(facts: dict, stages_s: float) -> float:
    """A run's training wall (s): what train.py recorded over all its calls
    (``training_wall_s``), else the study's recorded ``train:`` stages, but never less than the
    epochs its ``train.log`` timed (a stage killed mid-run is not recorded, its epochs are)."""
    if facts.get("training_wall_s") is not None:
        return float(facts["training_wall_s"])
    return max(stages_s, facts.get("logged_epoch_s") or 0.0)


def report(opts: dict, cfg, dataset: Path, num_epochs: int, log: Log, argv: list[str]) -> Path:
    from forcediff.analysis.records import read_records
    from forcediff.analysis.study_report import StudyResults, write_study_report

    scenes = list(range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"]))
    records = {}
    for name in (*ABLATIONS, EXPERT):
        d = opts["out"] / EVAL_DIR / name
        if (d / "episodes").is_dir():
            records[name] = [r for r in read_records(d) if r.index in set(scenes)]
    training = {}
    for a in ABLATIONS:
        rd = run_dir(opts, a)
        st = train_status(rd, num_epochs)
        if st.state != "new":
            training[a] = run_facts(rd, st)
            stages_s = training_wall_s(log.stages, a, run_started_s(rd))
            training[a]["wall_time_s"] = run_wall_s(training[a], stages_s)
    rows, missing = curve_rows(opts, num_epochs) if opts["curve"] else ([], [])
    traces, stats = demonstrations(cfg, dataset)
    notes = [f"Settings: `conf/scale/{opts['scale']}.yaml` (its comments name every departure from the "
             f"paper); training budget {num_epochs} epochs, the same for all four policies."]
    if opts["curve"]:
        cs = curve_scenes(opts)
        notes.append(f"Learning curve: `{CURVE_POLICY}` after each of {opts['curve_points']} parts of its "
                     f"budget, on `eval_seed` indices {cs.start}–{cs.stop - 1}.")
    res = StudyResults(
        scale=opts["scale"],
        command=f"python experiments/ablation_study.py scale={opts['scale']}",
        scenes=scenes,
        records=records,
        max_steps=opts["max_steps"],
        curve_policy=CURVE_POLICY,
        curve_rows=rows,
        curve_missing=missing if rows else [],
        demo_traces=traces,
        demo_stats=stats,
        training=training,
        influence=read_influence(opts),
        stages=log.stages,
        commands=log.commands,
        versions=versions(),
        notes=notes,
    )
    return write_study_report(opts["results"], res)


# ----------------------------------------------------------------------------- main
def main(argv: list[str]) -> Path | None:
    from omegaconf import OmegaConf

    opts, train_o, eval_o = parse_args(argv)
    sel: Selection = opts["selection"]
    out: Path = opts["out"]
    out.mkdir(parents=True, exist_ok=True)
    restored = restore_archive(opts)
    log = Log(out)
    if restored:
        say(f"restored {restored} files of earlier sessions from {archive_dir(opts['results'])}")
    log.commands.append(f"# study: {shlex.join([sys.executable, __file__, *argv])}")
    t0 = time.perf_counter()
    cfg = training_config(opts["scale"], train_o)
    task = OmegaConf.to_container(cfg.task, resolve=True)
    num_epochs = int(cfg.training.num_epochs)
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


if __name__ == "__main__":
    main(sys.argv[1:])
