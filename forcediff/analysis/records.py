"""Per-episode evaluation records and the per-policy ``summary.json``.

Layout of an evaluation folder (one policy)::

    DIR/summary.json                       counts, success time mean ± sem, failed reactions
    DIR/episodes/episode_0000.npz          one record per scene index (numpy, no pickle)
    DIR/videos/episode_0000.mp4            first few episodes (optional)

An episode file holds the per-step traces — ``f_net`` (T + 1,) and ``f_peak`` (T + 1,)
instantaneous measured forces in N, ``tcp_pos`` (T + 1, 3) in m over the T + 1 observations,
``action`` (T, 8), and where the episode recorded them ``grasp`` (T + 1,) the binary grasp
signal and ``target_held`` (T + 1,) whether the target was held (simulator only) — and a JSON string
``meta`` with the scalars (policy, seed, index, outcome, success_time in s, n_steps, ...).
Files are written to a temporary name and renamed, so a crash never leaves half a record.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forcediff.analysis.reactions import failed_reactions
from forcediff.analysis.stats import mean_sem, wilson_interval
from forcediff.atomic import atomic_path, write_json_atomic
from forcediff.safety import FAILED_OUTCOMES, Outcome
from forcediff.schema import MAX_EPISODE_STEPS

TRACE_KEYS: tuple[str, ...] = ("f_net", "f_peak", "tcp_pos", "action")
OPTIONAL_TRACE_KEYS: tuple[str, ...] = ("grasp", "target_held")
"""Traces a record may lack: records written before they existed, and ``target_held`` on a
backend without privileged state."""
EPISODES_DIR = "episodes"
SUMMARY_FILE = "summary.json"
OUTCOMES: tuple[str, ...] = (Outcome.SUCCESS.value, *(o.value for o in FAILED_OUTCOMES))
"""The final outcomes the table reports: success, then the failures
(:data:`forcediff.safety.FAILED_OUTCOMES`)."""
ADDED_OUTCOMES: tuple[str, ...] = (Outcome.FAULT.value,)
"""Outcomes newer than some stored summaries: a summary without the key counts 0 of them
(no episode could end that way when it was written)."""


@dataclass
class EpisodeRecord:
    """One evaluation episode.

    Attributes:
        policy: policy name (e.g. ``wrench_tactile``).
        seed: scene seed (an evaluation seed, :func:`forcediff.task.eval_seed`).
        index: scene index i (seed = eval_seed(i)); same index = same scene for every policy.
        outcome: an :class:`~forcediff.safety.Outcome` value string; ``running`` means the
            episode was cut off by a step limit below the 120 s timeout.
        success_time: s from the episode start to success, None unless successful.
        n_steps: control steps executed.
        f_net, f_peak: (T + 1,) instantaneous measured net / peak taxel force of every
            observation (the rollout loop's traces: T actions, T + 1 observations), N.
        tcp_pos: (T + 1, 3) TCP position, m.
        action: (T, 8) executed actions (action[t] follows observation t); a (T + 1, 8)
            trace is accepted too.
        grasp: (T + 1,) bool binary grasp signal of every observation, or None (not recorded).
        target_held: (T + 1,) bool, the target held by the cup, or None (not recorded).
        meta: further plain-JSON values (checkpoint, modalities, wall time, ...).
    """

    policy: str
    seed: int
    index: int
    outcome: str
    success_time: float | None
    n_steps: int
    f_net: np.ndarray
    f_peak: np.ndarray
    tcp_pos: np.ndarray
    action: np.ndarray
    meta: dict = field(default_factory=dict)
    grasp: np.ndarray | None = None
    target_held: np.ndarray | None = None

    def __post_init__(self):
        self.outcome = Outcome(self.outcome).value
        self.f_net = np.asarray(self.f_net, dtype=np.float32).reshape(-1)
        self.f_peak = np.asarray(self.f_peak, dtype=np.float32).reshape(-1)
        self.tcp_pos = np.asarray(self.tcp_pos, dtype=np.float32)
        self.action = np.asarray(self.action, dtype=np.float32)
        if self.tcp_pos.ndim == 2 and self.tcp_pos.shape[1] == 7:
            self.tcp_pos = self.tcp_pos[:, 0:3]
        for k in OPTIONAL_TRACE_KEYS:
            if getattr(self, k) is not None:
                setattr(self, k, np.asarray(getattr(self, k), dtype=bool).reshape(-1))
        T = len(self.f_net)
        checks = [("f_peak", (T,)), ("tcp_pos", (T, 3)), ("action", (T - 1, 8))]
        checks += [(k, (T,)) for k in OPTIONAL_TRACE_KEYS if getattr(self, k) is not None]
        for k, shape in checks:
            got = getattr(self, k).shape
            if got != shape and not (k == "action" and got == (T, 8)):
                raise ValueError(f"episode {self.index} (seed {self.seed}): trace '{k}' has shape "
                                 f"{got}, expected {shape} (f_net has {T} observations)")

    @classmethod
    def from_result(cls, result, policy: str, index: int, meta: dict | None = None) -> "EpisodeRecord":
        """Build a record from a :class:`forcediff.rollout.EpisodeResult`."""
        tr = result.traces
        extra = {"sim_time": float(result.sim_time), "wall_time": float(result.wall_time),
                 "limit": result.limit, **dict(getattr(result, "execution", None) or {}), **(meta or {})}
        return cls(policy=policy, seed=int(result.seed), index=int(index),
                   outcome=getattr(result.outcome, "value", result.outcome),
                   success_time=result.success_time, n_steps=int(result.n_steps),
                   f_net=tr["f_net"], f_peak=tr["f_peak"], tcp_pos=tr["tcp_pos"], action=tr["action"],
                   meta=extra, **{k: tr.get(k) for k in OPTIONAL_TRACE_KEYS})

    @property
    def failed_reactions(self) -> int:
        return failed_reactions(self.f_net, self.f_peak, self.tcp_pos).count


def episode_path(out_dir, index: int) -> Path:
    return Path(out_dir) / EPISODES_DIR / f"episode_{index:04d}.npz"


def write_record(out_dir, rec: EpisodeRecord) -> Path:
    """Write one record atomically; returns its path."""
    path = episode_path(out_dir, rec.index)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(rec.meta, policy=rec.policy, seed=int(rec.seed), index=int(rec.index),
                outcome=rec.outcome, n_steps=int(rec.n_steps),
                success_time=None if rec.success_time is None else float(rec.success_time))
    traces = {k: getattr(rec, k) for k in TRACE_KEYS}
    traces.update({k: getattr(rec, k) for k in OPTIONAL_TRACE_KEYS
                   if getattr(rec, k) is not None})
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **traces)
    return path


def read_record(path) -> EpisodeRecord:
    """Read one episode file written by :func:`write_record`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            traces = {k: z[k] for k in TRACE_KEYS}
            traces.update({k: z[k] for k in OPTIONAL_TRACE_KEYS if k in z.files})
    except KeyError as e:
        raise ValueError(f"{path}: not an evaluation record (missing {e})") from None
    scalars = {k: meta.pop(k) for k in ("policy", "seed", "index", "outcome", "success_time", "n_steps")}
    return EpisodeRecord(**scalars, **traces, meta=meta)


def read_records(out_dir) -> list[EpisodeRecord]:
    """All episode records of one evaluation folder, ordered by scene index."""
    d = Path(out_dir) / EPISODES_DIR
    if not d.is_dir():
        raise FileNotFoundError(f"no '{EPISODES_DIR}/' folder of evaluation records in {out_dir}")
    recs = [read_record(p) for p in sorted(d.glob("episode_*.npz")) if ".tmp" not in p.name]
    return sorted(recs, key=lambda r: r.index)


def summarize(records, policy: str | None = None) -> dict:
    """Per-policy summary: outcome counts, success rate with its Wilson 95 % interval,
    success time mean ± sem (s, successful episodes only), failed reactions (total and by
    net / peak force). ``truncated`` counts timeouts cut by a step limit before the task's
    120 s (smoke runs), which are not real timeouts."""
    records = list(records)
    counts = {o: sum(r.outcome == o for r in records) for o in OUTCOMES}
    truncated = sum(r.outcome == Outcome.RUNNING.value
                    or (r.outcome == Outcome.TIMEOUT.value and r.n_steps < MAX_EPISODE_STEPS)
                    for r in records)
    times = [r.success_time for r in records if r.outcome == Outcome.SUCCESS.value]
    t_mean, t_sem = mean_sem(times)
    reports = [failed_reactions(r.f_net, r.f_peak, r.tcp_pos) for r in records]
    n = len(records)
    lo, hi = wilson_interval(counts["success"], n) if n else (float("nan"), float("nan"))
    names = sorted({r.policy for r in records})
    out = {
        "policy": policy if policy is not None else (names[0] if len(names) == 1 else names),
        "n": n,
        **counts,
        "truncated": truncated,
        "success_rate": counts["success"] / n if n else float("nan"),
        "success_ci95": [lo, hi],
        "success_time_mean": t_mean,
        "success_time_sem": t_sem,
        "failed_reactions": sum(r.count for r in reports),
        "failed_reactions_net": sum(r.net for r in reports),
        "failed_reactions_peak": sum(r.peak for r in reports),
        "steps": int(sum(r.n_steps for r in records)),
        "seeds": [int(r.seed) for r in records],
    }
    out.update(execution_summary(records))
    return out


JUMP_KEYS: tuple[str, ...] = ("boundary_jump_mm", "within_jump_mm", "max_jump_mm")
"""Per-episode chunk-boundary jumps (:func:`forcediff.handoff.chunk_jumps`, mm) in a record's meta."""
GUARD_KEYS: tuple[str, ...] = ("guard_active_steps", "guard_reverse_steps")
"""Per-episode counts of the gentleness guard's interventions in a record's meta."""


def execution_summary(records) -> dict:
    """How the episodes were executed, for the summary: the mean over episodes of each chunk
    jump (mm, over the episodes that have one; absent when no record has the key, e.g. records
    written before it existed), the hand-off mode, the total chunks the agent supplied
    (``chunks``) and, when the guard ran, its total interventions (steps)."""
    out: dict = {}
    modes = sorted({str(r.meta["handoff"]) for r in records if "handoff" in r.meta})
    if modes:
        out["handoff"] = modes[0] if len(modes) == 1 else modes
    for k in JUMP_KEYS:
        if any(k in r.meta for r in records):
            vals = [float(r.meta[k]) for r in records
                    if r.meta.get(k) is not None and np.isfinite(float(r.meta[k]))]
            out[k] = float(np.mean(vals)) if vals else float("nan")
    for k in ("chunks", *GUARD_KEYS):
        if any(k in r.meta for r in records):
            out[k] = int(sum(int(r.meta.get(k) or 0) for r in records))
    return out


def json_safe(x):
    """Replace non-finite floats by None (strict JSON), recursively; numpy scalars to Python."""
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def write_summary(out_dir, summary: dict) -> Path:
    """Write ``DIR/summary.json`` (non-finite numbers become null)."""
    path = Path(out_dir) / SUMMARY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, json_safe(summary))
    return path


def read_summary(out_dir) -> dict:
    """Read ``DIR/summary.json``; null numbers come back as NaN."""
    path = Path(out_dir) / SUMMARY_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no {SUMMARY_FILE} in {out_dir}")
    s = json.loads(path.read_text())
    for k in ("success_time_mean", "success_time_sem", "success_rate"):
        if s.get(k) is None:
            s[k] = float("nan")
    return s


def find_evaluations(root) -> dict[str, Path]:
    """Evaluation folders under ``root``: ``root`` itself when it holds ``episodes/``, else
    each subfolder that does (as ``eval.py checkpoints=[...]`` writes them). Returns
    {policy name (from the records): folder}."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"evaluation folder {root} does not exist")
    dirs = [root] if (root / EPISODES_DIR).is_dir() else sorted(
        d for d in root.iterdir() if (d / EPISODES_DIR).is_dir())
    if not dirs:
        raise FileNotFoundError(f"no evaluation records ({EPISODES_DIR}/) in {root} or its subfolders")
    found: dict[str, Path] = {}
    for d in dirs:
        first = next(iter(sorted((d / EPISODES_DIR).glob("episode_*.npz"))), None)
        name = read_record(first).policy if first is not None else d.name
        if name in found:
            name = f"{name}@{d.name}"
        found[name] = d
    return found


def load_evaluations(root) -> dict[str, list[EpisodeRecord]]:
    """{policy name: records} for every evaluation folder found by :func:`find_evaluations`."""
    return {name: read_records(d) for name, d in find_evaluations(root).items()}
