"""Evaluation during training (training.eval_every): closed-loop rollouts of the EMA policy on
held-out scenes through the evaluation driver, a CSV row per evaluation, wandb offline
scalars and video, resume without duplicate rows, and training weights left untouched."""

from __future__ import annotations

import csv
import json
import struct
from pathlib import Path

import pytest
import torch
from conftest import compose_train_config

from forcediff.collect import collect_demos
from forcediff.task import eval_seed
from forcediff.testing.processes import child
from forcediff.workspace.checkpoint import load_checkpoint
from forcediff.workspace.config import ConfigError, validate_config
from forcediff.workspace.train import train
from forcediff.workspace.train_eval import CSV_COLUMNS, EVAL_CSV, epoch_dir

ROOT = Path(__file__).resolve().parents[1]
# the trace environment (tests/_trace_env.py): even seeds succeed at step 8; from step 13 the
# wrench reads 60 N, so odd seeds end with excessive force a few steps later
NET_TRACE = [0.0] * 12 + [60.0] * 20
ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 2, "success_step": 8, "max_steps": 30,
       "net_trace": NET_TRACE}
ENV_OVERRIDES = ["task.env._target_=_trace_env.ForceTraceEnv", "+task.env.success_every=2",
                 "+task.env.success_step=8", "+task.env.max_steps=30",
                 "+task.env.net_trace=[" + ",".join(map(str, NET_TRACE)) + "]"]


_compose = compose_train_config


@pytest.fixture(scope="module")
def buffer(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "demos.zarr"
    collect_demos(path, 3, env=ENV, agent={"_target_": "_trace_env.CountingAgent"}, workers=1,
                  progress=False, keep="all")
    return path


def _common(buffer: Path) -> list[str]:
    return ["+ablation=wrench", "scale=test", f"task.dataset_path={buffer}", "task.n_demos=0",
            "training.num_epochs=2", *ENV_OVERRIDES]


EVAL = ["training.eval_every=1", "training.eval_scenes.first_scene=0", "training.eval_scenes.n_scenes=2"]


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / EVAL_CSV).open(newline="") as f:
        return list(csv.DictReader(f))


def wandb_history(run_file: Path) -> list[dict]:
    """The history rows of an offline wandb run file (``run-ID.wandb``): wandb's record log
    (LevelDB log framing, 32 KiB blocks) of ``wandb_internal_pb2.Record`` messages."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, block, pos = run_file.read_bytes(), 32768, 7
    assert data[:4] == b":W&B"
    chunks, partial = [], b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:
            pos += block - pos % block
            continue
        _, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        payload, pos = data[pos + 7:pos + 7 + n], pos + 7 + n
        if kind == 0 and n == 0:
            break
        partial = payload if kind in (1, 2) else partial + payload
        if kind in (1, 4):
            chunks.append(partial)
    rows = []
    for chunk in chunks:
        rec = pb.Record()
        rec.ParseFromString(chunk)
        if rec.WhichOneof("record_type") == "history":
            rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item})
    return rows


def _train_plain(buffer: Path, run_dir: Path, send) -> None:
    """In a forked child: the same 2-epoch run without evaluation, then ``b"d"``."""
    train(_compose(_common(buffer) + [f"run_dir={run_dir}"]))
    send(b"d")


def test_eval_logs_csv_and_wandb_survives_resume_and_leaves_training_unchanged(tmp_path, buffer):
    """A 2-epoch run with offline wandb, stopped after epoch 1 and resumed: one CSV row per
    evaluated epoch (a stale row of a crashed epoch 2 is dropped), the eval scalars and one
    video per evaluation in the offline run files, and the same weights as without evaluation
    (that run trains in a forked process meanwhile: on a second core it costs no wall time)."""
    run, plain = tmp_path / "run", tmp_path / "plain"
    with child(_train_plain, buffer, plain) as (plain_done, plain_status):
        _evaluated_run(buffer, run)
        assert plain_done() == b"d"
    assert plain_status["exit"] == 0
    # evaluation draws no training randomness: the same weights as a run without it
    a, b = (load_checkpoint(d / "checkpoints" / "latest.pt") for d in (plain, run))
    for key in ("model", "ema_model"):
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), f"{key}.{k}: evaluation changed training"


def _evaluated_run(buffer: Path, run: Path) -> None:
    """The run with evaluation, stopped after epoch 1 and resumed, and its outputs checked."""
    train(_compose(_common(buffer) + EVAL + [f"run_dir={run}", "logging.mode=offline",
                                             "training.stop_after_epoch=1"]))
    assert [r["epoch"] for r in _rows(run)] == ["1"]
    # a process that evaluated epoch 2 and died before its checkpoint left a row behind
    with (run / EVAL_CSV).open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(CSV_COLUMNS)).writerow({"epoch": 2, "step": 99, "n": 2})
    train(_compose(_common(buffer) + EVAL + [f"run_dir={run}", "logging.mode=offline", "resume=true"]))
    rows = _rows(run)
    spe = json.loads((run / "summary.json").read_text())["steps_per_epoch"]
    assert list(rows[0].keys()) == list(CSV_COLUMNS)
    assert [(int(r["epoch"]), int(r["step"])) for r in rows] == [(1, spe), (2, 2 * spe)]
    for r in rows:
        # scene 0 has an even seed (success at step 8), scene 1 an odd one (excessive force)
        assert (int(r["n"]), int(r["success"]), int(r["excessive_force"]), int(r["timeout"])) == (2, 1, 1, 0)
        assert float(r["success_rate"]) == float(r["excessive_force_rate"]) == 0.5
        assert float(r["max_net_force_n"]) == pytest.approx(60.0)
        assert float(r["success_time_mean_s"]) == pytest.approx(0.8)
        assert (run / r["video"]).is_file() and r["video"].endswith("episode_0000.mp4")
    # the evaluation folders are eval.py's: records of the held-out seeds, summary
    s = json.loads((epoch_dir(run, 2) / "summary.json").read_text())
    assert s["seeds"] == [eval_seed(0), eval_seed(1)] and s["epoch"] == 2
    summary = json.loads((run / "summary.json").read_text())
    assert summary["history"][-1]["eval_success_rate"] == 0.5
    # wandb offline (one run folder per process): eval scalars at the evaluation steps, a video each
    evals = []
    for offline in sorted((run / "wandb").glob("offline-run-*")):
        for h in wandb_history(next(offline.glob("run-*.wandb"))):
            if "eval/success_rate" in h:
                evals.append((offline, h))
    assert [h["_step"] for _, h in evals] == [spe, 2 * spe]
    assert all(h["eval/success_rate"] == 0.5 and h["eval/excessive_force_rate"] == 0.5 for _, h in evals)
    assert all(h["eval/max_net_force_n"] == pytest.approx(60.0) for _, h in evals)
    assert all(h["eval/video/_type"] == "video-file" for _, h in evals)
    assert all((d / "files" / h["eval/video/path"]).stat().st_size > 0 for d, h in evals)


def test_eval_settings_are_checked_naming_the_key(tmp_path):
    for override, key in (("training.eval_every=0", "training.eval_every"),
                          ("training.eval_scenes.n_scenes=0", "training.eval_scenes.n_scenes"),
                          ("training.eval_scenes.max_steps=0", "training.eval_scenes.max_steps")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            validate_config(_compose(["+ablation=wrench", "scale=test", override]))
    with pytest.raises(ConfigError, match="no simulator"):
        validate_config(_compose(["+ablation=wrench", "scale=test", "task=real_cabinet",
                                  "training.eval_every=1"]))
