"""Resuming a run with other settings or other data, and a kill during a checkpoint save:
``resume=true training.lr=5e-3`` exited 0, trained with the old rate and rewrote the run's
``config.yaml`` to say 5e-3; a resume on another buffer of the same shape trained on it
silently; seed / batch-size mismatches were tracebacks; a SIGKILL right after the final
``latest.pt`` was replaced left ``best.pt`` and ``best/`` an epoch behind ``summary.json``.

*Refused cleanly*: a ``ConfigError`` on one line naming every differing key with both values
(or the dataset, by content id), with every file of the run folder byte-identical afterwards;
an allowed change (``training.num_epochs``) resumes and is recorded; after a kill at a file
write of the last save, resuming leaves ``best.pt``, ``best/`` and ``summary.json`` agreeing
with ``latest.pt``. *Data lost*: the resume went ahead, or the files disagree.
"""

from __future__ import annotations

import functools
import json
import shutil
import sys
import tempfile
from pathlib import Path

CLASS_NAME = "resume consistency"
ROOT = Path(__file__).resolve().parents[2]
ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 1, "success_step": 24, "max_steps": 30}
AGENT = {"_target_": "_trace_env.CountingAgent"}


def _compose(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import forcediff.workspace.config  # noqa: F401  (registers train_schema)

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def _collect(path: Path, n: int, **env) -> Path:
    from forcediff.collect import collect_demos

    collect_demos(path, n, env={**ENV, **env}, agent=AGENT, workers=1, progress=False, keep="all")
    return path


def _common(buffer: Path, run: Path) -> list[str]:
    return ["+ablation=wrench", "scale=test", f"task.dataset_path={buffer}", "task.n_demos=0",
            f"run_dir={run}", "data.val_fraction=0.25", "training.num_epochs=2", "training.lr=3e-3",
            "logging.progress_bar=false"]


@functools.lru_cache(maxsize=None)
def _half() -> tuple[Path, Path, Path]:
    """(buffer, a run stopped after epoch 1 of 2, another buffer of the same shape)."""
    sys.path.insert(0, str(ROOT / "tests"))           # the fast stand-in env of the test suite
    from forcediff.workspace.train import train

    root = Path(tempfile.mkdtemp(prefix="forcediff_reliability_resume_"))
    buf = _collect(root / "a.zarr", 4)
    other = _collect(root / "other.zarr", 4, net_trace=[2.0] * 30)
    train(_compose(_common(buf, root / "half") + ["training.stop_after_epoch=1"]))
    return buf, root / "half", other


def _copy() -> Path:
    _, half, _ = _half()
    return Path(shutil.copytree(half, Path(tempfile.mkdtemp()) / "run"))


def _files(run: Path) -> dict:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def _refused(overrides, needle, other_buffer=False):
    def run() -> str:
        from forcediff.workspace.config import ConfigError
        from forcediff.workspace.train import train

        buf, _, other = _half()
        run_dir = _copy()
        before = _files(run_dir)
        try:
            train(_compose(_common(other if other_buffer else buf, run_dir) + ["resume=true"] + overrides))
        except ConfigError as e:
            if needle not in str(e) or "\n" in str(e):
                raise AssertionError(f"not one line naming {needle!r}: {e}") from e
            return "fine" if _files(run_dir) == before else "lost"
        return "lost"
    return run


def _allowed_change_is_recorded() -> str:
    from forcediff.workspace.train import train

    buf, _, _ = _half()
    run_dir = _copy()
    train(_compose(_common(buf, run_dir) + ["resume=true", "training.num_epochs=3"]))
    s = json.loads((run_dir / "summary.json").read_text())
    ok = s["resumes"][-1]["changed"].get("training.num_epochs") == [2, 3] and len(s["history"]) == 3
    return "fine" if ok and "num_epochs: 3" in (run_dir / "config.yaml").read_text() else "lost"


def _killed_after_latest_then_resumed() -> str:
    """SIGKILL before the 2nd atomic replace of the last save (latest.pt done, best.pt not)."""
    from forcediff.model.export import read_export
    from forcediff.testing.processes import fork_and_kill, killed_at_replace
    from forcediff.workspace.checkpoint import load_checkpoint
    from forcediff.workspace.resume import best_epoch
    from forcediff.workspace.train import train

    buf, _, _ = _half()
    run_dir = _copy()
    cfg = _compose(_common(buf, run_dir) + ["resume=true"])
    got = fork_and_kill(killed_at_replace, lambda: train(cfg), run_dir, 2)
    if got != b"k":
        raise AssertionError("the save was not interrupted")
    train(_compose(_common(buf, run_dir) + ["resume=true"]))
    ck = run_dir / "checkpoints"
    latest, best = load_checkpoint(ck / "latest.pt"), load_checkpoint(ck / "best.pt")
    want = best_epoch(latest["progress"])
    s = json.loads((run_dir / "summary.json").read_text())
    agree = (best["progress"]["epoch"] == want and read_export(ck / "best").config["source"]["epoch"] == want
             and s["best_val_loss"] == latest["progress"]["best_val_loss"]
             and s["final_train_loss"] == latest["progress"]["history"][-1]["train_loss"])
    return "fine" if agree else "lost"


def cases():
    return [
        ("resume training.lr=5e-3", _refused(["training.lr=5e-3"], "training.lr: 0.003 in the checkpoint")),
        ("resume seed=1", _refused(["seed=1"], "seed: 0 in the checkpoint, 1 now")),
        ("resume data.batch_size=2", _refused(["data.batch_size=2"], "data.batch_size: 4 in the checkpoint")),
        ("resume policy.ddim_eta=0.5", _refused(["policy.ddim_eta=0.5"], "policy.ddim_eta")),
        ("resume on another buffer of the same shape", _refused([], "holds other demonstrations",
                                                                other_buffer=True)),
        ("resume with num_epochs=3 (allowed, recorded)", _allowed_change_is_recorded),
        ("SIGKILL after latest.pt of the last save, then resume", _killed_after_latest_then_resumed),
    ]
