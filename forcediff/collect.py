"""Demonstration collection into a replay buffer: worker processes run episodes, one writer
appends them.

As in the paper (§V.D), a demonstration that exceeds a force limit or times out is discarded
and the scene replaced; only successful episodes enter the buffer. Collection is resumable:
re-running tops the buffer up to ``n_demos`` and skips every seed already recorded or
discarded (discards are logged in ``<buffer>/collection_attempts.jsonl``). Each append is
atomic, so Ctrl-C or a kill leaves a consistent buffer.

Environments and agents are given as Hydra-style specs (``{"_target_": "pkg.Class", ...}``)
so that every worker process builds its own; agents are called with ``env=<the env>``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

from forcediff.arguments import checked_int
from forcediff.safety import Outcome
from forcediff.task import DEFAULT_ENV, train_seed
from forcediff.workers import process_pool, resolve_workers, set_worker_threads

ATTEMPTS_LOG = "collection_attempts.jsonl"
DATA_ROOT = Path("data")

DEFAULT_AGENT: dict[str, Any] = {"_target_": "forcediff.sim.expert.ScriptedExpert"}
"""The library's default demonstrator when no agent spec is given (the oracle). The configs
choose the operator (``conf/agent/operator.yaml``; ``scale=desk``, ``scale=paper``)."""


_LOG = logging.getLogger("forcediff.collect")

class CollectionError(RuntimeError):
    """Collection could not reach its target (the agent keeps failing, or bad settings)."""


def default_dataset_path(task: str, n_demos: int, root: str | os.PathLike = DATA_ROOT) -> Path:
    """Where a collection of ``n_demos`` for ``task`` lives by default: keyed by task and
    size, so a small and a paper-size collection never top each other up."""
    return Path(root) / task / f"demos_{checked_int('n_demos', n_demos, 0, error=CollectionError)}.zarr"


@dataclass
class CollectionReport:
    path: Path
    n_demos: int
    added: int = 0
    discarded: int = 0
    discarded_by_outcome: dict[str, int] = field(default_factory=dict)
    attempts: int = 0
    wall_time: float = 0.0
    interrupted: bool = False

    def summary(self) -> str:
        """One line: demonstrations kept, attempts, successes per attempt, discard reasons."""
        by = ", ".join(f"{k}: {v}" for k, v in sorted(self.discarded_by_outcome.items())) or "none"
        judged = self.added + self.discarded
        rate = f"{100.0 * self.added / judged:.0f} %" if judged else "-"
        return (f"{self.path}: +{self.added} demonstrations ({self.n_demos} wanted), "
                f"{self.attempts} attempts, {self.added} successes ({rate} of the judged attempts), "
                f"{self.discarded} discarded ({by}), "
                f"{self.wall_time:.0f} s" + (" [interrupted]" if self.interrupted else ""))


def build(spec: Mapping[str, Any], **kwargs):
    """Instantiate a ``{"_target_": ...}`` spec (Hydra's instantiate), adding ``kwargs``."""
    from hydra.utils import instantiate

    spec = dict(spec)
    if "_target_" not in spec:
        raise CollectionError(f"spec {spec} has no _target_")
    return instantiate(spec, **kwargs)


def make_agent(agent_spec: Mapping[str, Any], env):
    """Build an agent from its spec, giving it the environment (experts plan with it)."""
    return build(agent_spec, env=env)


# ----------------------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def _init_worker(env_spec: dict, agent_spec: dict) -> None:
    set_worker_threads(1)
    env = build(env_spec)
    _WORKER["env"] = env
    _WORKER["agent"] = make_agent(agent_spec, env)
    _WORKER["agent_spec"] = json.loads(json.dumps(dict(agent_spec)))


def _run_seed(seed: int):
    from forcediff.rollout import run_episode

    env = _WORKER["env"]
    perturbation = getattr(env, "perturbation", None)
    meta = {"agent_spec": _WORKER["agent_spec"]}
    if perturbation is not None:
        meta["perturbation"] = dataclasses.asdict(perturbation)
    return run_episode(env, _WORKER["agent"], seed=seed, record=True, meta=meta)


# ----------------------------------------------------------------------------- writer side
def discard_reason(result) -> str:
    """Why an attempt is not kept: its outcome, with the limit that fired for excessive force
    (``excessive_force:net``, ``excessive_force:peak``)."""
    reason = result.outcome.value
    if result.outcome == Outcome.EXCESSIVE_FORCE and result.limit:
        return f"{reason}:{result.limit}"
    return reason


def _read_attempts(path: Path) -> list[dict]:
    log = path / ATTEMPTS_LOG
    if not log.exists():
        return []
    rows = []
    for line in log.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line torn by a kill: ignore it
            continue
    return rows


def _log_attempt(path: Path, row: dict) -> None:
    with open(path / ATTEMPTS_LOG, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _seed_stream(skip: set[int]) -> Iterator[int]:
    for i in itertools.count():
        seed = train_seed(i)
        if seed not in skip:
            yield seed


def collect_demos(out: str | os.PathLike, n_demos: int, env: Mapping[str, Any] | None = None,
                  agent: Mapping[str, Any] | None = None, workers: int | str | None = "auto",
                  max_attempts: int | None = None, progress: bool = True,
                  keep: str = "success", perturbation: Mapping[str, Any] | None = None,
                  ) -> CollectionReport:
    """Top the buffer at ``out`` up to ``n_demos`` episodes.

    Args:
        out: replay buffer directory (created if missing).
        n_demos: episodes wanted in the buffer.
        env, agent: Hydra-style specs (defaults: the simulator with sensor noise and the
            scripted expert).
        workers: processes running episodes ('auto' = one per core; 0 or 1 = in this process).
        max_attempts: cap on new attempts in this run (>= 1; default 5 x missing + 10);
            reaching it raises :class:`CollectionError`.
        progress: show a tqdm bar with successes, discards and ETA.
        keep: 'success' (the paper's rule) or 'all' (keep every episode; for debugging).
        perturbation: execute the demonstrations with random chunk offsets while recording the
            expert's commands (:class:`~forcediff.perturbation.Perturbation` fields, e.g.
            ``{"p_chunk": 0.3, "sigma": 0.006}``); None = as planned.

    Returns:
        A :class:`CollectionReport`.
    """
    from forcediff.data.replay_buffer import ReplayBuffer

    n_demos = checked_int("n_demos", n_demos, 0, error=CollectionError)
    max_attempts = checked_int("max_attempts", max_attempts, 1, optional=True, error=CollectionError,
                               hint="null = 5 x missing + 10; 0 would stop before the first attempt")
    if keep not in ("success", "all"):
        raise CollectionError(f"keep must be 'success' or 'all', got {keep!r}")
    from forcediff.perturbation import perturbed_env_spec

    env = perturbed_env_spec(dict(env or DEFAULT_ENV), perturbation)
    agent = dict(agent or DEFAULT_AGENT)
    path = Path(out)
    buffer = ReplayBuffer.open(path, mode="a") if path.exists() else ReplayBuffer.create(path)
    report = CollectionReport(path=path, n_demos=int(n_demos))
    try:
        return _top_up(buffer, report, env, agent, workers, max_attempts, progress, keep)
    finally:
        buffer.close()


def _top_up(buffer, report: CollectionReport, env: dict, agent: dict, workers, max_attempts,
            progress: bool, keep: str) -> CollectionReport:
    from tqdm.auto import tqdm

    path = report.path
    missing = report.n_demos - buffer.n_episodes
    if missing <= 0:
        return report
    max_attempts = 5 * missing + 10 if max_attempts is None else int(max_attempts)
    recorded = {int(s) for s in buffer.meta_values("seed") if s is not None}
    discarded = {int(r["seed"]) for r in _read_attempts(path) if not r.get("kept", False)}
    seeds = _seed_stream(recorded | discarded)
    n_workers = resolve_workers(workers, error=CollectionError)
    t0 = time.perf_counter()
    bar = tqdm(total=missing, desc=f"collecting {path.name}", unit="demo", disable=not progress,
               dynamic_ncols=True)

    def accept(result) -> None:
        kept = keep == "all" or result.outcome == Outcome.SUCCESS
        if kept and report.added < missing:
            buffer.add_episode(result.episode, meta=result.meta)
            report.added += 1
            bar.update(1)
        elif not kept:
            report.discarded += 1
            key = discard_reason(result)
            report.discarded_by_outcome[key] = report.discarded_by_outcome.get(key, 0) + 1
        else:
            return  # an extra success beyond the target: not logged, free for a later run
        _log_attempt(path, {"seed": result.seed, "outcome": result.outcome.value, "kept": kept,
                            "reason": None if kept else discard_reason(result),
                            "steps": result.n_steps, "sim_time": round(result.sim_time, 2),
                            "wall_time": round(result.wall_time, 3),
                            "agent": result.meta.get("agent")})
        bar.set_postfix(ok=report.added, discarded=report.discarded, attempts=report.attempts)

    def cap_error() -> CollectionError:
        return CollectionError(
            f"gave up after {report.attempts} attempts: {report.added}/{missing} new successful "
            f"demonstrations ({report.discarded} discarded: {report.discarded_by_outcome}). "
            f"The agent '{agent.get('_target_')}' keeps failing; raise max_attempts or check it.")

    try:
        if n_workers <= 1:
            _init_worker(env, agent)
            while report.added < missing:
                if report.attempts >= max_attempts:
                    raise cap_error()
                report.attempts += 1
                accept(_run_seed(next(seeds)))
        else:
            with process_pool(n_workers, _init_worker, (env, agent)) as pool:
                in_flight: set = set()
                try:
                    while report.added < missing:
                        while (len(in_flight) < n_workers and report.attempts < max_attempts
                               and report.added + len(in_flight) < missing + n_workers):
                            in_flight.add(pool.submit(_run_seed, next(seeds)))
                            report.attempts += 1
                        if not in_flight:
                            raise cap_error()
                        finished, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            accept(fut.result())
                finally:
                    for fut in in_flight:
                        fut.cancel()
    except KeyboardInterrupt:
        report.interrupted = True
        raise
    finally:
        bar.close()
        report.wall_time = time.perf_counter() - t0
    return report


def refuse_while_importing_main(what: str) -> None:
    """Raise :class:`CollectionError` when called while a spawned worker process is importing
    the user's script (its bootstrapping phase): the collection workers re-import the main
    module, and an unguarded top-level ``ensure_dataset`` there would wait forever for the lock
    its parent holds. (The same test as multiprocessing's own, which guards process starts.)"""
    import multiprocessing.process as mp_process

    if getattr(mp_process.current_process(), "_inheriting", False):
        raise CollectionError(
            f"{what} was called while a worker process was importing your script: worker processes "
            "are spawned and re-import the main module, so put the call under "
            "`if __name__ == \"__main__\":`")


def agent_name(agent: Mapping[str, Any] | None) -> str:
    """The name an agent spec's episodes carry in their ``agent`` record (the class's ``name``,
    else its class name, as the rollout writes it)."""
    from hydra.utils import get_class

    cls = get_class(dict(agent or DEFAULT_AGENT)["_target_"])
    return str(getattr(cls, "name", cls.__name__))


def collection_mismatch(path: str | os.PathLike, agent: Mapping[str, Any] | None = None,
                        perturbation: Mapping[str, Any] | None = None) -> str | None:
    """Why the episodes already in the buffer at ``path`` were not collected the way ``agent``
    and ``perturbation`` collect (another agent's name, other agent settings — the spec each
    episode records as ``agent_spec`` — or other perturbation settings: every field of
    :class:`~forcediff.perturbation.Perturbation`), as one sentence; None when they were, or
    when the buffer is absent or empty. Episodes recorded without a record (older buffers) are
    not judged on it."""
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.perturbation import Perturbation

    if not Path(path).exists():
        return None
    buf = ReplayBuffer.open(path, mode="r")
    try:
        agents, perturbations = buf.meta_values("agent"), buf.meta_values("perturbation")
        specs = buf.meta_values("agent_spec")
    finally:
        buf.close()
    want_agent = agent_name(agent)
    want = dataclasses.asdict(Perturbation(**dict(perturbation))) if perturbation else None
    other_agents = sorted({a for a in agents if a is not None and a != want_agent})
    if other_agents:
        return f"its demonstrations were collected by {other_agents}, this collection uses {want_agent!r}"
    want_spec = json.loads(json.dumps(dict(agent or DEFAULT_AGENT)))
    other_specs = [sp for sp in specs if sp is not None and sp != want_spec]
    if other_specs:
        return (f"{len(other_specs)} of its demonstrations were collected with agent settings "
                f"{other_specs[0]}, this collection uses {want_spec}")
    differing = [p for a, p in zip(agents, perturbations) if a is not None and p != want]
    if differing:
        return (f"{len(differing)} of its demonstrations were collected with perturbation {differing[0]}, "
                f"this collection uses {want}")
    return None


def ensure_dataset(path: str | os.PathLike, n_demos: int, env: Mapping[str, Any] | None = None,
                   agent: Mapping[str, Any] | None = None, workers: int | str | None = "auto",
                   max_attempts: int | None = None, progress: bool = True,
                   perturbation: Mapping[str, Any] | None = None) -> Path:
    """Make sure ``path`` holds at least ``n_demos`` demonstrations, collecting the missing
    ones with the agent (default: the scripted expert) under a file lock, so that concurrent
    callers (several ranks, multirun jobs) collect only once."""
    from filelock import FileLock

    from forcediff.data.replay_buffer import ReplayBuffer

    refuse_while_importing_main("ensure_dataset")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        have = ReplayBuffer.open(path, mode="r").n_episodes if path.exists() else 0
        if have >= n_demos:
            return path
        why = collection_mismatch(path, agent, perturbation) if have else None
        if why:
            raise CollectionError(f"cannot top up {path} ({have} of {n_demos} demonstrations): {why}; "
                                  "move it away to collect again, or collect into another path")
        _LOG.info(f"dataset {path} has {have}/{n_demos} demonstrations: collecting the missing "
                  f"{n_demos - have} with {(agent or DEFAULT_AGENT)['_target_']} first (this happens once).")
        report = collect_demos(path, n_demos, env=env, agent=agent, workers=workers,
                               max_attempts=max_attempts, progress=progress,
                               perturbation=perturbation)
        _LOG.info(report.summary())
    return path
