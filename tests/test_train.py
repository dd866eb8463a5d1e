"""Training end to end at test scale: the real CLI (first-use collection, loss falls, checkpoints,
successes only), exact resume, the real task's missing dataset, the paper-scale CPU warning,
wandb offline, a 2-process gloo DDP run and a Hydra multirun sweep."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import compose_train_config, write_random_encoders

import forcediff
from forcediff.collect import collect_demos
from forcediff.data.dataset import SequenceDataset
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.model.feature_cache import cache_dir
from forcediff.model.pretrained import save_encoder
from forcediff.model.vision import ResNet18Encoder
from forcediff.workspace.checkpoint import load_checkpoint, stored_config
from forcediff.workspace.config import ConfigError
from forcediff.workspace.train import train

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
TRAIN = str(ROOT / "train.py")
# fast stand-ins for the simulator and the expert (tests/_trace_env.py): even seeds succeed
ENV = {"_target_": "_trace_env.ForceTraceEnv", "success_every": 2, "success_step": 24, "max_steps": 30}
AGENT = {"_target_": "_trace_env.CountingAgent"}
ENV_OVERRIDES = ["task.env._target_=_trace_env.ForceTraceEnv", "+task.env.success_every=2",
                 "+task.env.success_step=24", "+task.env.max_steps=30",
                 "task.agent._target_=_trace_env.CountingAgent"]


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _run(args: list[str], cwd: Path, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


_compose = compose_train_config


@pytest.fixture(scope="session")
def mixed_buffer(tmp_path_factory) -> Path:
    """5 collected episodes, every outcome kept: seeds 0, 2, 4 succeed, 1 and 3 time out."""
    path = tmp_path_factory.mktemp("data") / "mixed.zarr"
    collect_demos(path, 5, env=ENV, agent=AGENT, workers=1, progress=False, keep="all")
    return path


LAUNCH_TIMEOUT_S = 600
"""Limit of each launched command below (s): they share the machine's cores while they run."""


@pytest.fixture(scope="module")
def launched(tmp_path_factory, mixed_buffer):
    """The ``train.py`` command lines the CLI tests below check, all started at once on first
    use, each in a fresh directory of its own: name -> ``result()``, which waits for that
    command and returns (its CompletedProcess, its directory). Each command runs on one thread
    (the DDP run on two ranks), so on a machine with two or more cores their Python, torch and
    Hydra start-up and their tiny trainings overlap instead of running one after another."""
    from concurrent.futures import ThreadPoolExecutor

    commands = {
        "cli_run": [TRAIN, "+ablation=wrench_tactile", "scale=test", "run_dir=run",
                    "training.num_epochs=4", "training.max_steps_per_epoch=3", "data.batch_size=8",
                    "training.lr=2e-3", *ENV_OVERRIDES],
        "no_ablation": [TRAIN, "scale=test"],
        # one epoch of 2 steps (one save): each rank trains on its own batches, so
        # unsynchronised gradients would leave the ranks' weights apart after the first step
        "ddp": ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", TRAIN,
                "+ablation=wrench", "scale=test", f"task.dataset_path={mixed_buffer}", "task.n_demos=0",
                "training.num_epochs=1", "run_dir=ddp"],
        "multirun": [TRAIN, "-m", "+ablation=baseline,wrench", "seed=0,1", "scale=test",
                     "training.num_epochs=1", "training.max_steps_per_epoch=1",
                     "training.val_max_batches=1", "hydra.sweep.dir=sweep", *ENV_OVERRIDES],
    }
    dirs = {name: tmp_path_factory.mktemp(name) for name in commands}
    with ThreadPoolExecutor(len(commands)) as pool:
        futures = {name: pool.submit(_run, [sys.executable, *args], dirs[name], LAUNCH_TIMEOUT_S)
                   for name, args in commands.items()}
        yield {name: (lambda f=f, d=dirs[name]: (f.result(), d)) for name, f in futures.items()}


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def test_cli_run_collects_first_trains_and_checkpoints(launched):
    """`python train.py +ablation=wrench_tactile scale=test` from a fresh directory: the dataset
    (a relative path, resolved against the start directory) is collected first, loss falls,
    latest/best and the resolved config appear, and every episode trained on is a success."""
    r, tmp_path = launched["cli_run"]()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout + r.stderr
    assert "collecting" in out and "demos_3.zarr" in out
    data = tmp_path / "data" / "sim_cabinet" / "demos_3.zarr"
    buf = ReplayBuffer.open(data)
    assert buf.n_episodes == 3
    run = tmp_path / "run"
    s = _summary(run)
    assert s["modalities"] == {"wrench": True, "tactile": True} and s["global_step"] == 12
    assert set(s["episode_outcomes"].values()) == {"success"}
    assert len(s["train_episodes"]) == 2 and len(s["val_episodes"]) == 1
    hist = s["history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]
    assert (run / "checkpoints" / "latest.pt").is_file() and (run / "checkpoints" / "best.pt").is_file()
    assert (run / ".hydra" / "overrides.yaml").is_file() and not (tmp_path / "outputs").exists()
    # the run's messages are in its train.log too, and it ends with the evaluation command
    log = (run / "train.log").read_text()
    assert "[forcediff.train][INFO]" in log and "episodes used of 3" in log
    assert "evaluate it with:\n  python eval.py checkpoint=run/checkpoints/best out=run/eval" in r.stdout
    resolved = (run / "config.yaml").read_text()
    assert "${" not in resolved and "wrench: true" in resolved
    # the checkpoint is plain data and rebuilds a ready policy with EMA weights
    raw = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert raw["progress"]["epoch"] == 4 and raw["modalities"] == s["modalities"]
    policy = forcediff.load_policy(run / "checkpoints" / "latest.pt")
    ema = raw["ema_model"]
    assert all(torch.equal(v, ema[k]) for k, v in policy.state_dict().items())
    assert policy.modalities == {"wrench": True, "tactile": True} and not policy.training
    batch = SequenceDataset(buf).get_batch([0, 5])
    obs = {k: v for k, v in batch.items() if k != "action"}
    g = torch.Generator().manual_seed(0)
    actions = policy.predict_action(obs, generator=g)
    assert actions.shape == (2, 8, 8) and torch.isfinite(actions).all()
    # the best policy is also exported pickle-free (checkpoints/best/): the same EMA weights as
    # best.pt, the same actions for the same noise, the training task's env block recorded
    best = forcediff.load_policy(run / "checkpoints" / "best")
    best_pt = torch.load(run / "checkpoints" / "best.pt", weights_only=True)
    assert all(torch.equal(v, best_pt["ema_model"][k]) for k, v in best.state_dict().items())
    same = forcediff.load_policy(run / "checkpoints" / "best.pt")
    a1 = best.predict_action(obs, generator=torch.Generator().manual_seed(3))
    a2 = same.predict_action(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a1, a2)
    cfg = json.loads((run / "checkpoints" / "best" / "config.json").read_text())
    assert cfg["env"]["_target_"] == "_trace_env.ForceTraceEnv" and cfg["weights"] == "ema"
    assert cfg["source"]["epoch"] == best_pt["progress"]["epoch"]


def test_cli_without_ablation_stops_naming_the_choices(launched):
    r, _ = launched["no_ablation"]()
    assert r.returncode != 0
    out = r.stdout + r.stderr
    for name in ("baseline", "wrench", "tactile", "wrench_tactile", "+ablation="):
        assert name in out


def _flat_optimizer(state: dict) -> list[torch.Tensor]:
    return [t for s in state["state"].values() for t in s.values() if isinstance(t, torch.Tensor)]


def test_resume_continues_exactly(tmp_path, mixed_buffer):
    """2 epochs straight == 1 epoch, stop, resume=true, 1 more epoch: identical model, EMA,
    optimiser and schedule state. Only successful episodes are trained on."""
    common = ["+ablation=tactile", "scale=test", f"task.dataset_path={mixed_buffer}", "task.n_demos=0",
              "training.num_epochs=2"]
    a, b = tmp_path / "a", tmp_path / "b"
    train(_compose(common + [f"run_dir={a}", "logging.mode=offline"]))
    train(_compose(common + [f"run_dir={b}", "training.stop_after_epoch=1"]))
    half = load_checkpoint(b / "checkpoints" / "latest.pt")
    assert half["progress"]["epoch"] == 1
    torn = b / "checkpoints" / ".latest.pt.k1ll3d.tmp"      # what a kill during a save leaves
    torn.write_bytes(b"PK\x03\x04 half a checkpoint")
    train(_compose(common + [f"run_dir={b}", "resume=true"]))
    assert not torn.exists()
    ca, cb = (load_checkpoint(d / "checkpoints" / "latest.pt") for d in (a, b))
    assert ca["progress"]["global_step"] == cb["progress"]["global_step"] == 4
    for key in ("model", "ema_model"):
        assert ca[key].keys() == cb[key].keys()
        for k in ca[key]:
            assert torch.equal(ca[key][k], cb[key][k]), f"{key}.{k} differs after resume"
    for x, y in zip(_flat_optimizer(ca["optimizer"]), _flat_optimizer(cb["optimizer"])):
        assert torch.equal(x, y)
    assert ca["lr_scheduler"]["last_epoch"] == cb["lr_scheduler"]["last_epoch"] == 4
    assert ca["ema_state"] == cb["ema_state"]
    s = _summary(b)
    assert s["start_epoch"] == 1
    # the summary of the resumed run covers both calls: every epoch's metrics and the wall of both
    assert [h["epoch"] for h in s["history"]] == [1, 2] == [h["epoch"] for h in _summary(a)["history"]]
    assert half["progress"]["history"][0] == s["history"][0]
    assert s["training_wall_s"] > half["progress"]["training_wall_s"] + s["history"][1]["epoch_time_s"]
    assert s["training_wall_s"] > s["wall_time_s"] > 0
    # the mixed buffer holds timeouts (episodes 1 and 3): they are never trained on
    assert sorted(s["train_episodes"] + s["val_episodes"]) == [0, 2, 4]
    assert set(s["episode_outcomes"].values()) == {"success"}
    # wandb offline wrote its run files under the run directory, without any account
    assert list((a / "wandb").glob("offline-run-*"))


def test_resume_refuses_another_ablations_checkpoint(tmp_path, mixed_buffer):
    common = ["scale=test", f"task.dataset_path={mixed_buffer}", "task.n_demos=0", f"run_dir={tmp_path}",
              "training.num_epochs=1", "training.max_steps_per_epoch=1", "data.val_fraction=0"]
    train(_compose(["+ablation=baseline"] + common))
    from forcediff.workspace.checkpoint import CheckpointError
    from forcediff.workspace.config import ConfigError

    with pytest.raises(ConfigError, match="modalities.wrench: False in the checkpoint, True now"):
        train(_compose(["+ablation=wrench", "resume=true"] + common))
    (tmp_path / "checkpoints" / "latest.pt").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CheckpointError, match="latest.pt"):
        train(_compose(["+ablation=baseline", "resume=true"] + common))


def test_real_task_with_missing_dataset_names_the_path(tmp_path):
    missing = tmp_path / "recorded" / "demos.zarr"
    cfg = _compose(["+ablation=wrench", "scale=test", "task=real_cabinet", f"task.dataset_path={missing}",
                    f"run_dir={tmp_path / 'run'}"])
    with pytest.raises(FileNotFoundError, match=str(missing)):
        train(cfg)


def test_paper_scale_on_cpu_prints_duration_and_suggests_smoke(tmp_path, caplog, mixed_buffer):
    # the paper scale's schedule (200 epochs, batch 64) with a tiny network, stopped after one step
    cfg = _compose(["+ablation=wrench_tactile", "scale=paper", f"task.dataset_path={mixed_buffer}",
                    "task.n_demos=0", f"run_dir={tmp_path / 'run'}", "policy.down_dims=[16,32]",
                    "policy.crop_size=[32,32]", "training.device=cpu", "training.max_steps_per_epoch=1",
                    "training.stop_after_epoch=1", "logging.progress_bar=false"])
    with caplog.at_level("INFO", logger="forcediff.train"):
        train(cfg)
    out = caplog.text
    assert "paper scale on a CPU-only machine" in out and "scale=smoke" in out
    # 1 capped step per epoch x 200 epochs x 9 s
    assert "expected duration on this machine's CPU: 200 steps x ~9 s = 0 h" in out


def test_two_process_gloo_ddp_ranks_end_identical(launched):
    r, tmp_path = launched["ddp"]()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = _summary(tmp_path / "ddp")
    assert s["world_size"] == 2
    digests = s["rank_weight_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    assert (tmp_path / "ddp" / "checkpoints" / "latest.pt").is_file()
    # one run directory only: rank 1 used rank 0's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp"]
    ck = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "latest.pt")
    assert len(ck["rng"]) == 2  # every rank's RNG state, for an exact resume


def test_multirun_sweep_collects_once_then_runs_every_job(launched):
    """`train.py -m +ablation=baseline,wrench seed=0,1`: the missing dataset is collected once,
    before the jobs (Hydra callback), then the 4 jobs train with their own masks and seeds."""
    r, tmp_path = launched["multirun"]()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout + r.stderr
    assert out.count("multirun: collecting the dataset") == 1
    assert out.count("collecting the missing 3") == 1
    assert "sweep folder: sweep (one run directory per job)" in out and "evaluate it with" not in out
    summaries = [json.loads(p.read_text()) for p in sorted((tmp_path / "sweep").glob("*/summary.json"))]
    got = sorted((s["ablation"], s["seed"]) for s in summaries)
    assert got == [("baseline", 0), ("baseline", 1), ("wrench", 0), ("wrench", 1)]
    for s in summaries:
        assert s["modalities"] == {"wrench": s["ablation"] == "wrench", "tactile": False}
        assert s["dataset"] == str(tmp_path / "data" / "sim_cabinet" / "demos_3.zarr")


@pytest.mark.parametrize("fused", [True, False])
def test_make_optimizer_follows_the_config_and_fused_equals_the_reference_update(fused):
    cfg = _compose(["+ablation=wrench_tactile", "scale=test", f"training.fused_optimizer={fused}"])
    from forcediff.workspace.optim import make_optimizer

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(12, 32), torch.nn.Mish(), torch.nn.Linear(32, 3))
    ref = torch.nn.Sequential(torch.nn.Linear(12, 32), torch.nn.Mish(), torch.nn.Linear(32, 3))
    ref.load_state_dict(net.state_dict())
    start = net[0].weight.detach().clone()
    opt = make_optimizer(net.parameters(), cfg.training)
    t = cfg.training
    assert opt.defaults["fused"] is (True if fused else None)
    assert (opt.defaults["lr"], opt.defaults["betas"], opt.defaults["weight_decay"]) == (
        t.lr, tuple(t.betas), t.weight_decay)
    # the reference: torch's per-tensor loop with the same hyper-parameters
    ref_opt = torch.optim.AdamW(ref.parameters(), lr=t.lr * 100, betas=tuple(t.betas),
                                weight_decay=t.weight_decay, foreach=False)
    for g in opt.param_groups:
        g["lr"] = t.lr * 100          # large enough that the weights move visibly in 5 steps
    x, y = torch.randn(16, 12), torch.randn(16, 3)
    for _ in range(5):
        for model, o in ((net, opt), (ref, ref_opt)):
            o.zero_grad()
            torch.nn.functional.mse_loss(model(x), y).backward()
            o.step()
    for a, b in zip(net.parameters(), ref.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert (net[0].weight - start).abs().max() > 1e-3        # the update actually moved the weights


def test_policy_agent_applies_inference_overrides_to_a_saved_checkpoint(tmp_path):
    """eval.py / deploy overrides on a checkpoint built from the composed test-scale config."""
    from omegaconf import OmegaConf

    from forcediff.workspace.checkpoint import build_policy, save_checkpoint
    from forcediff.workspace.evaluate import EvaluationError, policy_agent
    from forcediff.workspace.train_checkpoints import shape_metadata

    cfg = _compose(["+ablation=wrench", "scale=test"])
    mods = dict(cfg.modalities)
    policy = build_policy(cfg.policy, mods)
    path = save_checkpoint({"config_yaml": OmegaConf.to_yaml(cfg, resolve=True), "modalities": mods,
                            "model": policy.state_dict(), "ema_model": None,
                            "shapes": shape_metadata(policy)}, tmp_path / "latest.pt")
    plain = policy_agent(str(path), device="cpu")
    assert plain.policy.inference_dtype == cfg.policy.inference_dtype and not plain.policy.compiled
    agent = policy_agent(str(path), device="cpu", num_inference_steps=3, inference_dtype="bfloat16",
                         compile=True)
    p = agent.policy
    assert (p.num_inference_steps, p.inference_dtype, p.compiled) == (3, "bfloat16", True)
    assert p.unet.final[1].inference_dtype == torch.bfloat16
    with pytest.raises(ValueError, match="inference_dtype must be one of"):
        policy_agent(str(path), device="cpu", inference_dtype="int4")
    assert policy_agent(str(path), device="cpu", n_action_steps=3).policy.n_action_steps == 3
    most = policy.horizon - policy.n_obs_steps + 1
    for bad in (0, most + 1):
        with pytest.raises(EvaluationError, match=f"n_action_steps={bad} must be in 1 .. {most}"):
            policy_agent(str(path), device="cpu", n_action_steps=bad)


@pytest.mark.slow
def test_compiled_training_runs_and_its_checkpoint_loads_eager(tmp_path, mixed_buffer):
    """training.compile=true (inductor): loss falls, checkpoint keys are those of an eager policy."""
    r = _run([sys.executable, TRAIN, "+ablation=tactile", "scale=test", "run_dir=run",
              "training.compile=true", "training.num_epochs=2", "training.max_steps_per_epoch=3",
              "data.batch_size=8", "training.lr=2e-3", f"task.dataset_path={mixed_buffer}"],
             cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    hist = _summary(tmp_path / "run")["history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    policy = forcediff.load_policy(tmp_path / "run" / "checkpoints" / "latest.pt")   # strict load
    assert not policy.compiled and policy.modalities == {"wrench": False, "tactile": True}


def test_desk_scale_trains_two_steps_with_validation_demos_after_the_training_ones(tmp_path, mixed_buffer):
    """scale=desk on a tiny buffer: the n_demos successful episodes train, the next n_val_demos
    validate (not a share of the n_demos), and the relative-position normaliser is fitted. The
    run stops after epoch 1 of 2 and resumes, though its stored config holds the pretrained
    encoders' records that a composed config lacks; weights whose content changed are refused."""
    run = tmp_path / "desk"
    encoders = write_random_encoders(tmp_path / "encoders")   # the desk scale's frozen sim encoders
    args = ["+ablation=wrench_tactile", "scale=desk", f"task.dataset_path={mixed_buffer}",
            f"policy.camera_pretrained_path={encoders['camera']}",
            f"policy.tactile_pretrained_path={encoders['tactile']}",
            "task.n_demos=2", "task.n_val_demos=1", "data.batch_size=4", "training.num_epochs=2",
            "training.max_steps_per_epoch=1", "training.val_max_batches=1",
            "training.num_threads=1", "logging.progress_bar=false", f"run_dir={run}"]
    train(_compose(args + ["training.stop_after_epoch=1"]))
    stored = stored_config(load_checkpoint(run / "checkpoints" / "latest.pt"))["policy"]["camera_init"]
    assert stored["digest"].startswith("sha256:")
    train(_compose(args + ["resume=true"]))
    s = _summary(run)
    assert s["scale"] == "desk" and s["global_step"] == 2 and len(s["history"]) == 2
    torch.manual_seed(1)   # same path, new content
    save_encoder(encoders["camera"], "camera", ResNet18Encoder((58, 58), name="camera").trunk, {"input": {}})
    with pytest.raises(ConfigError, match=r"other encoder weights .*policy\.camera_init\.digest: "
                                          r"'sha256:"):
        train(_compose(args + ["resume=true", "training.num_epochs=3"]))
    assert (s["train_episodes"], s["val_episodes"]) == ([0, 2], [4])   # successes only, val after train
    assert {p.name for p in cache_dir(mixed_buffer).iterdir()} >= {"camera.npz", "tactile.npz"}
    ck = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert ck["dataset"]["val_episodes"] == [4]
    # relative targets: the trace env's x advances 1 mm per step and its command leads the TCP by
    # one step, so over a window the command runs 0-15 mm ahead of the current position: the
    # fitted range is that, not the range of the absolute commands
    buf = ReplayBuffer.open(mixed_buffer, mode="r")
    x_abs = buf["action"][:, 0]
    assert float(x_abs.max() - x_abs.min()) > 0.02
    lo, hi = float(ck["normalizer"]["action_min"][0]), float(ck["normalizer"]["action_max"][0])
    assert (lo, hi) == pytest.approx((0.0, 0.015), abs=1e-6)
