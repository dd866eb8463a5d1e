"""Evaluation driver behind ``eval.py``: roll trained policies out on the evaluation scenes.

Every checkpoint is evaluated on the same scenes, seeds ``eval_seed(0 .. n_scenes - 1)``
(disjoint from all training seeds), through the shared rollout loop
(:func:`forcediff.rollout.run_episode`) with the environment's impulse monitor and the
task's 120 s timeout; the policy applies the modality masks stored in its checkpoint.
Episodes run in worker processes (one per core by default); each worker writes its
episodes' records itself, the parent shows a progress bar and writes the summaries. With
``envs_per_worker=N`` a worker steps N episodes in lockstep (:func:`forcediff.rollout.run_lockstep`,
the same loop) with one batched ``predict_action`` per chunk boundary; a slot whose episode
ends takes the next scene of the list all workers share. An episode's ``wall_time`` then
covers the whole batch while it ran.

Output (one checkpoint)::

    OUT/summary.json  OUT/episodes/episode_0000.npz ...  OUT/videos/episode_0000.mp4 ...
    OUT/table.md, table.csv, heatmaps.png/.pdf, outcomes.png/.pdf

Several checkpoints: one such folder per policy, ``OUT/<policy name>/``, and the combined
table and figures in ``OUT/``. Re-running with ``resume=True`` keeps finished episodes of the
same checkpoint and settings (``OUT/evaluation.json`` records them) and refuses any other.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from forcediff.analysis.records import (
    EpisodeRecord,
    json_safe,
    read_records,
    summarize,
    write_record,
    write_summary,
)
from forcediff.arguments import checked_int
from forcediff.modalities import ABLATIONS, ablation_name, check_modalities, policy_name
from forcediff.task import DEFAULT_ENV, eval_seed
from forcediff.workers import (
    process_pool,
    resolve_device,
    resolve_workers,
    set_worker_threads,
    worker_context,
)
from forcediff.workspace.eval_job import EvaluationError, PolicyJob
from forcediff.workspace.eval_resume import (
    episode_recorded,
    execution_identity,
    execution_options,
    prepare_output,
    run_identity,
)

VIDEO_DIR = "videos"
OUTCOME_HOLD_S = 1.5
"""Seconds the last frame of an evaluation video is held with the outcome in its header."""


def checkpoint_info(path) -> dict:
    """Name, modalities, content id and stored env of a ``.pt`` checkpoint or an export folder
    (read and verified safely, builds nothing; see :func:`forcediff.workspace.export.policy_source`)."""
    from forcediff.workspace.export import policy_source

    src = policy_source(path)
    return {"checkpoint": str(path), "modalities": src.modalities, "policy": ablation_name(src.modalities),
            "epoch": src.epoch, "checkpoint_id": src.content_id, "kind": src.kind, "env": src.env,
            "mask_input": src.mask_input}


def checkpoint_jobs(checkpoints, out, names=None, device: str = "auto", seed: int = 0,
                    num_inference_steps: int | None = None, inference_dtype: str | None = None,
                    compile: bool = False, infos: list[dict] | None = None,
                    n_action_steps: int | None = None,
                    modalities: Mapping[str, bool] | None = None) -> list[PolicyJob]:
    """One :class:`PolicyJob` per checkpoint (``.pt`` file or export folder). Names come from
    the stored modalities unless given; duplicates get ``_2``, ``_3``, ... With one checkpoint
    the output is ``out`` itself, with several ``out/<name>``. ``infos``: the checkpoints'
    :func:`checkpoint_info`, when already read. ``modalities``: a mask chosen at evaluation
    time (see :func:`policy_agent`), stored in every record's meta as ``eval_modalities``; a
    policy with a mask input (the modality-dropout policy) is then named ``dropout:<mask>``
    (:func:`forcediff.modalities.policy_name`)."""
    checkpoints = [str(c) for c in checkpoints]
    if not checkpoints:
        raise EvaluationError("no checkpoint given: pass checkpoint=PATH or checkpoints=[A,B]")
    if names is not None and len(names) != len(checkpoints):
        raise EvaluationError(f"{len(names)} names for {len(checkpoints)} checkpoints")
    jobs, seen = [], {}
    for i, ck in enumerate(checkpoints):
        info = infos[i] if infos is not None else checkpoint_info(ck)
        name = names[i] if names is not None else (
            policy_name(info["modalities"], _checked(modalities), True) if info.get("mask_input")
            else info["policy"])
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > 1:
            name = f"{name}_{seen[name]}"
        agent = {"_target_": "forcediff.workspace.evaluate.policy_agent", "checkpoint": ck,
                 "device": device, "seed": seed, "num_inference_steps": num_inference_steps,
                 "inference_dtype": inference_dtype, "compile": bool(compile)}
        if n_action_steps is not None:
            agent["n_action_steps"] = int(n_action_steps)
        meta = {k: info[k] for k in ("checkpoint", "modalities", "epoch", "checkpoint_id") if k in info}
        if modalities is not None:
            agent["modalities"] = meta["eval_modalities"] = dict(modalities)
        jobs.append(PolicyJob(name, Path(out) if len(checkpoints) == 1 else Path(out) / name, agent, meta))
    return jobs


def eval_modalities(mask: str | None = None, modalities: Mapping[str, bool] | None = None):
    """The evaluation-time mask of ``eval.py``: ``mask=NAME`` (one of the four ablations'
    masks, :data:`forcediff.modalities.ABLATIONS`) or ``modalities={wrench: .., tactile: ..}``,
    or None (as trained).

    Raises:
        EvaluationError: an unknown mask name, or both given.
    """
    if mask is None:
        return None if modalities is None else dict(modalities)
    if modalities is not None:
        raise EvaluationError(f"give either mask={mask} or modalities={dict(modalities)}, not both")
    if mask not in ABLATIONS:
        raise EvaluationError(f"mask={mask!r}: unknown; choose one of {', '.join(ABLATIONS)}")
    return dict(ABLATIONS[mask])


def _checked(modalities: Mapping[str, bool] | None) -> dict[str, bool] | None:
    try:
        return None if modalities is None else check_modalities(modalities)
    except ValueError as e:
        raise EvaluationError(f"modalities: {e}") from None


def evaluation_env(user_env: Mapping[str, Any] | None, infos: list[dict]):
    """The environment every policy is evaluated in.

    ``user_env`` (typed by the user, e.g. ``env=...`` on the command line) is used as given and
    built with Hydra. Otherwise the training task's env stored in the checkpoints (which must
    agree) is used as a :class:`~forcediff.stored.targets.StoredSpec`: untrusted, so only
    registered targets are built. Without a stored env: the simulator (:data:`DEFAULT_ENV`).

    Raises:
        EvaluationError: no ``_target_`` block, or checkpoints trained on different envs.
        CheckpointError: a stored env names an unregistered target or holds Hydra keys,
            interpolations or non-plain values, naming the checkpoint and key.
    """
    from forcediff.stored.targets import StoredSpec, TargetError
    from forcediff.workspace.checkpoint import CheckpointError

    if user_env is not None:
        if not isinstance(user_env, Mapping) or "_target_" not in user_env:
            raise EvaluationError(f"env must be a _target_ block, got {user_env!r}")
        return dict(user_env)
    stored = [(info["checkpoint"], info.get("env")) for info in infos]
    if any(env != stored[0][1] for _, env in stored):
        raise EvaluationError("the checkpoints were trained on different task envs "
                              f"({[e for _, e in stored]}); give one with env=... to evaluate them on the "
                              "same scenes")
    path, env = stored[0] if stored else (None, None)
    if env is None:
        return dict(DEFAULT_ENV)
    try:
        return StoredSpec(env, f"{path}: task.env")
    except TargetError as e:
        raise CheckpointError(f"checkpoint {e}") from None


def policy_agent(checkpoint: str, device: str = "auto", seed: int = 0, num_inference_steps: int | None = None,
                 inference_dtype: str | None = None, compile: bool = False, env=None,
                 n_action_steps: int | None = None, modalities: Mapping[str, bool] | None = None):
    """The rollout agent of a checkpoint or export folder (:class:`forcediff.agents.PolicyAgent`).

    Inference overrides (``None`` / ``False`` = as trained): ``num_inference_steps`` (fewer
    denoising steps), ``inference_dtype`` (``"bfloat16"``: persistent bf16 U-Net weights, faster
    chunks where bf16 matmuls are; ``"int8"``: per-output-channel int8 U-Net weights;
    ``"float32"``), ``compile`` (``compile_networks()``),
    ``n_action_steps`` (the execution horizon: actions run from each sampled chunk before the
    policy replans, 1 .. horizon - n_obs_steps + 1), ``modalities`` (a mask chosen at
    evaluation time: hides modalities on top of the trained mask,
    :func:`forcediff.modalities.combine`).
    """
    from forcediff.agents import PolicyAgent
    from forcediff.workspace.export import load_policy

    dev = resolve_device(device)
    agent = PolicyAgent(load_policy(checkpoint, device=dev), device=dev, seed=seed)
    policy = agent.policy
    for name, value in (("num_inference_steps", num_inference_steps), ("inference_dtype", inference_dtype),
                        ("n_action_steps", n_action_steps), ("set_eval_modalities", modalities)):
        if value is not None and not hasattr(policy, name):
            raise EvaluationError(f"policy of {checkpoint} has no {name} to override")
    if num_inference_steps is not None:
        policy.num_inference_steps = int(num_inference_steps)
    if inference_dtype is not None:
        policy.set_inference_dtype(str(inference_dtype))
    if n_action_steps is not None:
        most = policy.horizon - policy.n_obs_steps + 1
        if not 1 <= int(n_action_steps) <= most:
            raise EvaluationError(f"n_action_steps={n_action_steps} must be in 1 .. {most} "
                                  f"(horizon {policy.horizon} - n_obs_steps {policy.n_obs_steps} + 1)")
        policy.n_action_steps = int(n_action_steps)
    if modalities is not None:
        try:
            policy.set_eval_modalities(dict(modalities))
        except ValueError as e:
            raise EvaluationError(f"modalities: {e}") from None
    if compile:
        if not hasattr(policy, "compile_networks"):
            raise EvaluationError(f"policy of {checkpoint} cannot be compiled (no compile_networks)")
        policy.compile_networks()
    return agent


def build_spec(spec, **kwargs):
    """Build an env or agent from its spec: a callable (a :class:`~forcediff.stored.targets.StoredSpec`
    of a checkpoint's stored env, or a factory) is called, a ``{"_target_": ...}`` block is
    instantiated; ``kwargs`` are passed on (e.g. ``env=`` for an expert)."""
    if callable(spec) and not isinstance(spec, Mapping):
        return spec(**kwargs)
    from forcediff.collect import build

    return build(spec, **kwargs)


# ----------------------------------------------------------------------------- videos
def _frame(env, obs: Mapping[str, np.ndarray], step: int, title: str = "", height: int = 256) -> np.ndarray:
    """One video frame at control step ``step``: labelled external view (when the env renders) |
    eye-in-hand camera | tactile normal forces, under a header with the episode time
    (:func:`forcediff.analysis.episode_frames.compose_frame`), uint8 RGB."""
    from forcediff.analysis.episode_frames import compose_frame, tactile_panel
    from forcediff.schema import CONTROL_DT

    panels = []
    render = getattr(env, "render", None)
    if render is not None:
        try:
            ext = render()
        except Exception:  # noqa: BLE001 - a renderer-less machine still gets the other panels
            ext = None
        if isinstance(ext, np.ndarray) and ext.ndim == 3:
            panels.append(("external view", ext))
    panels += [("eye-in-hand camera", np.asarray(obs["camera"], dtype=np.uint8)),
               ("tactile: normal force", tactile_panel(obs["tactile"], height))]
    return compose_frame(panels, step * CONTROL_DT, step, title=title, height=height)


# ----------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}
Task = tuple  # (job, scene index, max_steps, video, latency_steps, execution options)


def _init_worker(env_spec, threads: int = 1, tasks: list | None = None, counter=None, results=None,
                 running=None, cores: int | None = None) -> None:
    """Set up a worker: its env spec, thread count and (with several workers) the shared task
    list, the shared next-task counter, the queue its results go to and, to share idle cores,
    the shared count of workers still running and the cores they share."""
    set_worker_threads(threads)
    _WORKER.clear()
    _WORKER.update(env_spec=env_spec, agents={}, envs=[], tasks=tasks, counter=counter, results=results,
                   running=running, threads=threads, cores=cores)


def share_idle_cores(running, cores: int, threads: int) -> Callable[[int], None]:
    """A :func:`~forcediff.rollout.run_lockstep` round hook: once peers have finished (no scene
    left for them), this worker's inference takes the cores they left, ``cores // running``
    threads (at least ``threads``). ``running``: a shared counter of the workers still running."""
    import torch

    def on_round(n_active: int) -> None:  # noqa: ARG001 - the threads depend on the peers only
        want = max(threads, cores // max(1, running.value))
        if want != torch.get_num_threads():
            torch.set_num_threads(want)

    return on_round


def _env(slot: int = 0):
    envs = _WORKER["envs"]
    while len(envs) <= slot:
        envs.append(build_spec(_WORKER["env_spec"]))
    return envs[slot]


def _agent(job: PolicyJob, slot: int):
    """The job's agent for ``slot``: one shared by all slots when it acts in batches
    (:class:`~forcediff.rollout.BatchAgent`), else one per slot."""
    agents = _WORKER["agents"]
    if (job.name, 0) not in agents:
        agents[(job.name, 0)] = build_spec(job.agent, env=_env(0))
    first = agents[(job.name, 0)]
    if slot == 0 or hasattr(first, "act_batch"):
        return first
    if (job.name, slot) not in agents:
        agents[(job.name, slot)] = build_spec(job.agent, env=_env(slot))
    return agents[(job.name, slot)]


def _episode(task: Task, slot: int, report: Callable[[dict], None]):
    """The :class:`~forcediff.rollout.LockstepEpisode` of ``task`` in ``slot``: when it ends,
    its record (and video) is written and its summary line reported."""
    from forcediff.rollout import LockstepEpisode
    from forcediff.schema import CONTROL_HZ

    job, index, max_steps, video, latency_steps, execution = task
    env = _env(slot)
    frames: list[np.ndarray] = []
    on_step = None
    if video:
        def on_step(obs, info):  # noqa: ARG001
            frames.append(_frame(env, obs, len(frames), title=job.name))
    t0 = time.perf_counter()

    def on_done(res) -> None:
        meta = {**job.meta, "max_steps": max_steps, "latency_steps": latency_steps,
                **execution_identity(execution)}
        rec = EpisodeRecord.from_result(res, job.name, index, meta=meta)
        write_record(job.out, rec)
        if video and frames:
            from forcediff.analysis.episode_frames import outcome_frame
            from forcediff.analysis.video import write_mp4

            end = outcome_frame(frames[-1], rec.outcome, rec.success_time)
            frames.extend([end] * int(OUTCOME_HOLD_S * CONTROL_HZ))   # the outcome stays readable
            write_mp4(Path(job.out) / VIDEO_DIR / f"episode_{index:04d}.mp4", frames, fps=CONTROL_HZ)
        report({"policy": job.name, "index": index, "outcome": rec.outcome, "success_time": rec.success_time,
                "n_steps": rec.n_steps, "wall_time": time.perf_counter() - t0})

    return LockstepEpisode(_agent(job, slot), eval_seed(index), on_done,
                           {"record": False, "max_steps": max_steps, "latency_steps": latency_steps,
                            "on_step": on_step, **execution})


def _run_slots(envs_per_worker: int, report: Callable[[dict], None] | None = None) -> int:
    """Run this worker's share of the tasks on ``envs_per_worker`` envs in lockstep (one batched
    inference per chunk boundary); a slot whose episode ends takes the next task of the shared
    list. Returns the number of episodes run."""
    from forcediff.rollout import run_lockstep

    tasks, counter = _WORKER["tasks"], _WORKER["counter"]
    if not tasks:
        return 0
    report = report if report is not None else _WORKER["results"].put

    def next_episode(slot: int):
        with counter.get_lock():
            i = counter.value
            counter.value += 1
        return None if i >= len(tasks) else _episode(tasks[i], slot, report)

    running = _WORKER.get("running")
    on_round = None if running is None else share_idle_cores(running, _WORKER["cores"], _WORKER["threads"])
    try:
        return run_lockstep([_env(s) for s in range(envs_per_worker)], next_episode, on_round)
    finally:
        if running is not None:
            with running.get_lock():
                running.value -= 1


def recorded_scenes(job: PolicyJob, scenes, max_steps: int | None = None) -> list[int]:
    """The scene indices of ``scenes`` whose records ``evaluate(..., resume=True)`` keeps for
    ``job`` (see :func:`episode_recorded`)."""
    return [i for i in scenes if episode_recorded(job, i, max_steps)]


def _collect(futs, results, done: Callable[[dict], None], poll_s: float = 0.2) -> None:
    """Hand every result the workers put on ``results`` to ``done`` until all futures finish;
    a failed worker's exception is raised here."""
    import queue

    while True:
        try:
            done(results.get(timeout=poll_s))
            continue
        except queue.Empty:
            pass
        for f in futs:
            if f.done() and f.exception() is not None:
                raise f.exception()
        if all(f.done() for f in futs):
            break
    while True:   # results put just before the last worker finished
        try:
            done(results.get(timeout=poll_s))
        except queue.Empty:
            return


def resolve_envs_per_worker(envs_per_worker, n_tasks: int, n_workers: int) -> int:
    """Episodes each worker steps in lockstep: an int >= 1 (never more than its share of the
    tasks), or 'auto' = 1."""
    if envs_per_worker in (None, "auto"):
        return 1
    if int(envs_per_worker) < 1:
        raise EvaluationError(f"envs_per_worker must be >= 1 or 'auto', got {envs_per_worker}")
    return max(1, min(int(envs_per_worker), -(-n_tasks // max(1, n_workers))))


def evaluate(jobs: list[PolicyJob], n_scenes: int, out, env=None, workers="auto",
             max_steps: int | None = None, n_videos: int = 2, latency_steps: int = 0,
             resume: bool = False, progress: bool = True, first_scene: int = 0,
             on_result: Callable[[dict], None] | None = None, figures: bool = True,
             envs_per_worker=1, guard=None, execution=None, share_cores: bool = True) -> dict[str, dict]:
    """Evaluate every job on scenes ``first_scene .. first_scene + n_scenes - 1``.

    Args:
        jobs: see :func:`checkpoint_jobs`.
        n_scenes: scenes per policy (paper: 40).
        out: output root (combined table and figures).
        env: environment spec or callable (default: the simulator with sensor noise).
        workers: processes ('auto' = one per core; 1 = in this process).
        envs_per_worker: episodes each worker steps in lockstep through the one rollout loop,
            with one batched ``predict_action`` per chunk boundary (a slot whose episode ends
            takes the next scene); each episode keeps its own noise generator. 1 = one at a time.
            With N > 1 the scenes are taken in blocks of workers x N, policy by policy within a
            block (:func:`lockstep_order`).
        max_steps: stop episodes after this many steps (counted as timeout); default 120 s.
        n_videos: record videos of the first ``n_videos`` scenes of every policy.
        latency_steps: simulated inference latency (see run_episode).
        resume: keep records already written; refuses (EvaluationError, naming both) an output
            folder of another checkpoint (by content id) or other settings
            (:func:`prepare_output`).
        figures: draw the heatmaps and outcome figure (the table is always written).
        guard: the gentleness guard (a :class:`~forcediff.guard.GuardConfig` or a ``guard``
            config block); None or ``enabled: false`` = off.
        execution: chunk hand-off (a :class:`~forcediff.handoff.ExecutionConfig` or an
            ``execution`` block ``{handoff: none|ensemble|blend, ...}``); None = ``none``.
        share_cores: with several workers, a worker whose peers have run out of scenes gives
            its inference their cores (:func:`share_idle_cores`): the run's last episodes
            finish sooner. False: one thread per worker throughout.

    Returns:
        {policy name: summary dict} (also written to each job's ``summary.json``).
    """
    from tqdm.auto import tqdm

    n_scenes = checked_int("n_scenes", n_scenes, 1, error=EvaluationError)
    first_scene = checked_int("first_scene", first_scene, 0, error=EvaluationError)
    max_steps = checked_int("max_steps", max_steps, 1, optional=True, error=EvaluationError,
                            hint="null = the task's 120 s")
    n_videos = checked_int("n_videos", n_videos, 0, error=EvaluationError)
    latency_steps = checked_int("latency_steps", latency_steps, 0, error=EvaluationError)
    options = execution_options(guard, execution)
    env = env if env is not None else dict(DEFAULT_ENV)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = range(first_scene, first_scene + n_scenes)
    tasks = pending_tasks(jobs, scenes, env, max_steps, latency_steps, options, n_videos, resume)
    n_workers = min(resolve_workers(workers, error=EvaluationError), max(1, len(tasks)))
    n_slots = resolve_envs_per_worker(envs_per_worker, len(tasks), n_workers)
    if n_slots > 1:   # the slots running at one time hold mostly one policy: one batched inference
        tasks = lockstep_order(tasks, [j.name for j in jobs], first_scene, n_workers * n_slots)
    bar = tqdm(total=len(tasks), desc=f"evaluating {len(jobs)} policy(ies) x {n_scenes} scenes", unit="ep",
               disable=not progress, dynamic_ncols=True)
    counts: dict[str, int] = {}

    def done(r: dict) -> None:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
        bar.update(1)
        bar.set_postfix(counts)
        if on_result is not None:
            on_result(r)

    try:
        if n_workers <= 1:
            _init_worker(env, max(1, os.cpu_count() or 1), tasks, worker_context().Value("q", 0))
            _run_slots(n_slots, report=done)
        elif tasks:
            ctx = worker_context()
            results, counter = ctx.Queue(), ctx.Value("q", 0)
            running = ctx.Value("i", n_workers) if share_cores else None
            with process_pool(n_workers, _init_worker,
                              (env, 1, tasks, counter, results, running, n_workers)) as pool:
                futs = [pool.submit(_run_slots, n_slots) for _ in range(n_workers)]
                try:
                    _collect(futs, results, done)
                except BaseException:
                    with counter.get_lock():   # the other workers take no further scene
                        counter.value = len(tasks)
                    raise
    finally:
        bar.close()
    return write_outputs(jobs, out, scenes, max_steps=max_steps, figures=figures)


def pending_tasks(jobs: list[PolicyJob], scenes: range, env, max_steps: int | None, latency_steps: int,
                  options, n_videos: int, resume: bool) -> list[tuple]:
    """Prepare every job's output folder (:func:`prepare_output`; without ``resume`` its old
    records are removed) and list the episodes still to run, as worker tasks
    ``(job, scene index, max_steps, record video, latency_steps, options)``, interleaved scene by
    scene so that a partial run has every policy on the same scenes."""
    tasks = []
    for job in jobs:
        prepare_output(job, run_identity(job, env, max_steps, latency_steps, options), resume)
        stale = Path(job.out) / "episodes"
        if not resume and stale.is_dir():
            for p in stale.glob("episode_*.npz"):
                p.unlink()
        for i in scenes:
            if not (resume and episode_recorded(job, i, max_steps)):
                tasks.append((job, i, max_steps, i - scenes.start < n_videos, latency_steps, options))
    return lockstep_order(tasks, [j.name for j in jobs], scenes.start, 1)


def lockstep_order(tasks: list[tuple], names: list[str], first_scene: int, block: int) -> list[tuple]:
    """Worker tasks in the order the workers take them: scenes in blocks of ``block``, and within a
    block policy by policy (``names`` order), scene by scene.

    ``block=1`` interleaves scene by scene (a partial run has every policy on the same scenes).
    A lockstep evaluation uses ``block`` = its number of slots (workers x ``envs_per_worker``): the
    slots running at one time then mostly hold one policy, whose episodes share one batched
    inference, while a partial run still has every policy on the same scenes up to one block."""
    if block < 1:
        raise EvaluationError(f"block must be >= 1, got {block}")
    return sorted(tasks, key=lambda t: ((t[1] - first_scene) // block, names.index(t[0].name), t[1]))


def write_outputs(jobs: list[PolicyJob], out, scenes=None, max_steps: int | None = None,
                  figures: bool = True) -> dict[str, dict]:
    """Summaries per job, then the combined table (md/csv), heatmaps and outcome figure."""
    from forcediff.analysis.heatmaps import force_motion_samples, plot_force_motion
    from forcediff.analysis.tables import plot_outcomes, write_table

    out = Path(out)
    summaries, records = {}, {}
    for job in jobs:
        recs = read_records(job.out)
        if scenes is not None:
            recs = [r for r in recs if r.index in set(scenes)]
        s = summarize(recs, policy=job.name)
        s.update({k: v for k, v in job.meta.items() if k in ("checkpoint", "checkpoint_id", "modalities",
                                                             "epoch")})
        s["max_steps"] = max_steps
        write_summary(job.out, s)
        summaries[job.name], records[job.name] = s, recs
    write_table(summaries, out / "table")
    if figures:
        import matplotlib.pyplot as plt

        samples = {k: force_motion_samples(v) for k, v in records.items()}
        plt.close(plot_force_motion(samples, out / "heatmaps"))
        plt.close(plot_outcomes(summaries, out / "outcomes"))
    (out / "summaries.json").write_text(json.dumps(json_safe(summaries), indent=2) + "\n")
    return summaries
