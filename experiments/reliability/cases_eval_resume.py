"""Evaluation resume: `eval.py resume=true` continues an output folder only with the same
checkpoint (compared by content id: the stored digest, wherever the file lives) and the same
settings (env, agent overrides, `max_steps`, `latency_steps`), recorded in
`OUT/evaluation.json`. A different checkpoint into the same `out` used to keep the old one's
episodes (summary n = 3, records 6). *Refused cleanly*: `EvaluationError` naming both
checkpoints or the differing settings; *data lost*: episodes of two checkpoints or settings
mixed in one summary."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _policy_files import workdir, write_checkpoint  # noqa: E402

CLASS_NAME = "eval resume"


class _Env:
    """Every episode succeeds at step 3 (no simulator needed to test resume bookkeeping)."""

    def reset(self, seed=None):
        import numpy as np

        from forcediff.schema import OBS_FIELDS

        self.t = 0
        self.obs = {k: np.zeros(f.shape, f.dtype) for k, f in OBS_FIELDS.items()}
        self.obs["tcp_pose"][6] = 1.0
        return self.obs, {"outcome": "running"}

    def step(self, action):
        self.t += 1
        done = self.t == 3
        return self.obs, 0.0, done, False, {"outcome": "success" if done else "running",
                                             "sim_time": self.t / 10, "success_time": 0.3 if done else None}


class _Agent:
    name, version, n_obs_steps = "still", "1", 2

    def __init__(self, env=None):
        pass

    def reset(self, seed):
        pass

    def act(self, obs, info):
        import numpy as np

        a = np.zeros((8, 8), np.float32)
        a[:, 6] = 1.0
        return a


def _jobs(ckpts, out):
    from forcediff.workspace.evaluate import PolicyJob, checkpoint_info

    jobs = []
    for ck in ckpts:
        info = checkpoint_info(ck)
        jobs.append(PolicyJob("p", Path(out), _Agent, {k: info[k] for k in ("checkpoint", "checkpoint_id",
                                                                               "modalities", "epoch")}))
    return jobs


def _run(jobs, out, n, **kw):
    from forcediff.workspace.evaluate import evaluate

    return evaluate(jobs, n, out, env=_Env, workers=1, n_videos=0, progress=False, figures=False,
                    max_steps=kw.pop("max_steps", 10), **kw)


def _refused(fn, *names) -> str:
    from forcediff.workspace.evaluate import EvaluationError

    try:
        fn()
    except EvaluationError as e:
        return "fine" if all(n in str(e) for n in names) else "lost"
    return "lost"


def _other_checkpoint() -> str:
    d = workdir()
    a = write_checkpoint(d / "a.pt")
    import torch

    from forcediff.workspace.checkpoint import save_checkpoint

    data = torch.load(a, weights_only=True)
    data["model"]["net.bias"] = data["model"]["net.bias"] + 1
    b = save_checkpoint({k: v for k, v in data.items() if k not in ("format", "format_version", "integrity")},
                        d / "b.pt")
    out = d / "out"
    _run(_jobs([a], out), out, 2)
    return _refused(lambda: _run(_jobs([b], out), out, 3, resume=True), str(a), str(b))


def _same_path_rewritten() -> str:
    d = workdir()
    a = write_checkpoint(d / "a.pt")
    out = d / "out"
    _run(_jobs([a], out), out, 2)
    import torch

    from forcediff.workspace.checkpoint import save_checkpoint

    data = torch.load(a, weights_only=True)
    data["model"]["net.bias"] = data["model"]["net.bias"] * 2
    save_checkpoint({k: v for k, v in data.items() if k not in ("format", "format_version", "integrity")}, a)
    return _refused(lambda: _run(_jobs([a], out), out, 3, resume=True), "sha256:")


def _other_settings() -> str:
    d = workdir()
    a = write_checkpoint(d / "a.pt")
    out = d / "out"
    _run(_jobs([a], out), out, 2)
    return _refused(lambda: _run(_jobs([a], out), out, 3, resume=True, max_steps=5), "max_steps")


def _copied_file_resumes() -> str:
    import shutil

    d = workdir()
    a = write_checkpoint(d / "a.pt")
    out = d / "out"
    _run(_jobs([a], out), out, 2)
    shutil.copy(a, d / "moved.pt")
    s = _run(_jobs([d / "moved.pt"], out), out, 3, resume=True)
    from forcediff.analysis.records import read_records

    return "fine" if s["p"]["n"] == 3 and len(read_records(out)) == 3 else "lost"


def _legacy_folder() -> str:
    """A folder written before evaluation.json existed: its records name their checkpoint."""
    d = workdir()
    a, b = write_checkpoint(d / "a.pt"), write_checkpoint(d / "b.pt")
    out = d / "out"
    _run(_jobs([a], out), out, 2)
    (out / "evaluation.json").unlink()
    return _refused(lambda: _run(_jobs([b], out), out, 3, resume=True), str(a), str(b))


def cases():
    return [("another checkpoint into the same out", _other_checkpoint),
            ("the same path, rewritten with other weights", _same_path_rewritten),
            ("other max_steps", _other_settings),
            ("another checkpoint into an older folder (no evaluation.json)", _legacy_folder),
            ("the same checkpoint copied elsewhere resumes (n = 3, 3 records)", _copied_file_resumes)]
