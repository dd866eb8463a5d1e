"""The ablation study's ``evaluate`` stage: every finished policy (the shipped one as its
int8 export) and the task's demonstrator on the study's scenes, recorded episodes kept."""

from __future__ import annotations

import json
from pathlib import Path

from forcediff.analysis.study_report import ORACLE, demonstrator_row
from forcediff.study import archive
from forcediff.study.archive import archive_dir
from forcediff.study.log import Log, say
from forcediff.study.plan import ABLATIONS, SHIP_DTYPE, SHIPPED_POLICY, run_dir
from forcediff.study.resume import EVAL_DIR, train_status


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


def reference_agents(opts: dict, task: dict) -> dict[str, dict]:
    """{row: agent spec} of the reference rows the study evaluates beside its policies: the
    task's demonstrator (``expert=true``; its row by :func:`demonstrator_row`) and the oracle
    (``oracle=true``, ``oracle_agent``) unless the demonstrator is the oracle."""
    rows = {}
    if opts["expert"] and task.get("agent"):
        rows[demonstrator_row(dict(task["agent"]))] = dict(task["agent"])
    if opts.get("oracle") and ORACLE not in rows:
        rows[ORACLE] = dict(opts["oracle_agent"])
    return rows


def evaluation_jobs(opts: dict, task: dict, num_epochs: int, eval_o: list[str]):
    """PolicyJobs of every finished policy selected, and the reference rows
    (:func:`reference_agents`; identified by their settings, so that records of an agent with
    other settings are evaluated again)."""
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
            if not archive.records_complete(opts["out"] / EVAL_DIR / a, scenes):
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
    for name, spec in reference_agents(opts, task).items():
        if opts["selection"].wants("evaluate", name):
            jobs.append(
                PolicyJob(
                    name,
                    opts["out"] / EVAL_DIR / name,
                    spec,
                    {"checkpoint": spec["_target_"], "modalities": {}, "epoch": -1, "agent": json_safe(spec)},
                )
            )
    return jobs


def evaluate_all(opts: dict, task: dict, num_epochs: int, log: Log, eval_o: list[str]) -> None:
    """Evaluate every selected job (:func:`evaluation_jobs`) on the scenes it lacks, in one
    call of the evaluation driver (``resume=True``: recorded episodes are kept)."""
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
