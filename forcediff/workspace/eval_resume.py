"""What an evaluation folder was evaluated with, and which of its episodes a resume keeps.

Every policy's output folder records its run's identity in ``evaluation.json``
(:data:`RUN_FILE`: the checkpoint's path and content id, the agent and env specs, the step
limit, the latency and the non-default rollout options); ``evaluate(..., resume=True)``
refuses a folder of another checkpoint or other settings and keeps the episodes whose records
match (:func:`episode_recorded`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

from forcediff.analysis.records import episode_path, json_safe, read_record
from forcediff.atomic import write_json_atomic
from forcediff.workspace.eval_job import EvaluationError, PolicyJob


def episode_recorded(job: PolicyJob, index: int, max_steps) -> bool:
    """A finished record of this scene, same checkpoint (content id where known; for a job
    whose meta names an ``agent`` spec, the same spec) and step limit, already exists."""
    p = episode_path(job.out, index)
    if not p.exists():
        return False
    try:
        r = read_record(p)
    except Exception:  # noqa: BLE001 - unreadable: redo it
        return False
    if job.meta.get("checkpoint_id") is not None and r.meta.get("checkpoint_id") is not None:
        same = r.meta["checkpoint_id"] == job.meta["checkpoint_id"]
    else:  # a record of an older forcediff (no content id): prepare_output checked its path
        same = r.meta.get("checkpoint") == job.meta.get("checkpoint")
    if "agent" in job.meta:   # a scripted agent: its settings are its identity
        same = same and r.meta.get("agent") == job.meta["agent"]
    return same and r.meta.get("max_steps") == max_steps


def _spec_identity(spec: Any) -> Any:
    """A JSON-comparable description of an env or agent spec (dict, stored block or callable)."""
    from forcediff.stored.targets import StoredSpec

    if isinstance(spec, StoredSpec):
        return json_safe(dict(spec.block))
    if isinstance(spec, Mapping):
        return json_safe({k: v for k, v in spec.items() if k not in RUN_FREE_KEYS})
    if isinstance(spec, str):
        return spec
    return f"{getattr(spec, '__module__', '?')}.{getattr(spec, '__qualname__', type(spec).__name__)}"


RUN_FREE_KEYS = ("checkpoint", "device", "compile")
"""Agent-spec keys that may change between a run and its resume (where and how fast the
policy runs, or where its file lives: the checkpoint itself is compared by content id)."""
RUN_FILE = "evaluation.json"
"""Per-policy record of what an output folder was evaluated with (checked by ``resume``)."""


def execution_options(guard=None, execution=None) -> dict:
    """The rollout options (:func:`forcediff.rollout.run_episode`'s ``guard``, ``execution``) of
    a ``guard`` block (``{enabled, start_fraction, ...}``) and an ``execution`` block
    (``{handoff, ensemble_every, ...}``); config objects pass as they are, None = off / none."""
    from forcediff.guard import GuardConfig
    from forcediff.handoff import ExecutionConfig

    try:
        g = guard if isinstance(guard, GuardConfig) or guard is None else GuardConfig.from_mapping(guard)
        h = execution if isinstance(execution, ExecutionConfig) or execution is None else \
            ExecutionConfig.from_mapping(execution)
    except (TypeError, ValueError) as e:
        raise EvaluationError(str(e)) from None
    return {"guard": g if g is not None and g.enabled else None,
            "execution": h if h is not None and h.handoff != "none" else None}


def execution_identity(execution: Mapping[str, Any] | None) -> dict:
    """The settings of :func:`execution_options` that differ from the defaults (guard off,
    hand-off none), as plain values: ``{}`` by default, so records and resume identities of
    default runs stay as they were."""
    out = {}
    for key, cfg in (execution or {}).items():
        if cfg is not None:
            out[key] = cfg.as_dict()
    return out


def run_identity(job: PolicyJob, env: Any, max_steps: int | None, latency_steps: int,
                 execution: Mapping[str, Any] | None = None) -> dict:
    """What must not change when ``resume`` continues a folder: the checkpoint (by content id)
    and the settings the episodes depend on (the guard and hand-off only when not default)."""
    return {"checkpoint": job.meta.get("checkpoint"), "checkpoint_id": job.meta.get("checkpoint_id"),
            "config": json_safe({"agent": _spec_identity(job.agent), "env": _spec_identity(env),
                                 "max_steps": max_steps, "latency_steps": latency_steps,
                                 **execution_identity(execution)})}


def prepare_output(job: PolicyJob, identity: dict, resume: bool) -> None:
    """Record ``identity`` in ``job.out``; with ``resume``, first refuse a folder written by
    another checkpoint or with other settings.

    Raises:
        EvaluationError: naming both checkpoints (path and content id) or the settings that
        differ; or, on resume, episodes without a record of what wrote them.
    """
    out = Path(job.out)
    run_file = out / RUN_FILE
    if resume and run_file.exists():
        try:
            old = json.loads(run_file.read_text())
        except (OSError, ValueError) as e:
            raise EvaluationError(f"resume: {run_file} is unreadable ({e}); rerun without resume=true") \
                from None
        new_id, old_id = identity.get("checkpoint_id"), old.get("checkpoint_id")
        if new_id or old_id:
            other = new_id != old_id
        else:
            other = old.get("checkpoint") != identity.get("checkpoint")
        if other:
            raise EvaluationError(
                f"resume: {out} holds episodes of checkpoint {old.get('checkpoint')} ({old_id}), not of "
                f"{identity.get('checkpoint')} ({new_id}); use another out=DIR or resume=false")
        if old.get("config") != identity["config"]:
            diff = sorted(k for k in set(old.get("config") or {}) | set(identity["config"])
                          if (old.get("config") or {}).get(k) != identity["config"].get(k))
            raise EvaluationError(
                f"resume: {out} was evaluated with other settings ({', '.join(diff)}): "
                f"{ {k: (old.get('config') or {}).get(k) for k in diff} } then, "
                f"{ {k: identity['config'].get(k) for k in diff} } now; use another out=DIR or resume=false")
    elif resume and any((out / "episodes").glob("episode_*.npz")):
        # a folder of an older forcediff: only its records say what wrote them (no content id)
        wrote = set()
        for p in sorted((out / "episodes").glob("episode_*.npz")):
            try:
                meta = read_record(p).meta
            except Exception:  # noqa: BLE001 - an unreadable record is redone (episode_recorded)
                continue
            wrote.add((str(meta.get("checkpoint")), str(meta.get("max_steps"))))
        want = (str(identity.get("checkpoint")), str(identity["config"].get("max_steps")))
        if wrote - {want}:
            raise EvaluationError(
                f"resume: {out}/episodes (written before {RUN_FILE} existed) holds episodes of "
                f"(checkpoint, max_steps) {sorted(wrote)}, not only of {want}; use another out=DIR or "
                "resume=false")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_file, identity)
