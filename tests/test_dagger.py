"""DAgger with the operator as the labeller (forcediff/dagger): the mixture at β = 1 is a plain
operator episode; a round on a tiny buffer appends episodes labelled with the operator's
actions (checked by replaying a fresh operator on the recorded observations), tagged in their
meta, and resumes after a kill in the rollout and between stages (a rerun with other settings
is refused); training.init_from starts a new run from the given weights; the report starts its
curve at the base policy. Real simulator, real zarr buffer, real Hydra composition."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import compose_train_config

from forcediff.dagger.mixture import MixtureAgent
from forcediff.operator.agent import CHUNK, OperatorAgent
from forcediff.schema import OBS_KEYS
from forcediff.task import is_eval_seed, train_seed

ROOT = Path(__file__).resolve().parents[1]
STEPS = 16
"""Steps of every episode here (1.6 s: four operator chunks, two policy chunks)."""
TRAIN = ["+ablation=wrench_tactile", "scale=test", "task.n_demos=0", "task.only_successful=false",
         "training.num_epochs=1", "training.max_steps_per_epoch=1", "data.batch_size=2"]


def _operator_episode(env, seed: int):
    from forcediff.rollout import run_episode

    return run_episode(env, OperatorAgent(), seed=seed, record=True, max_steps=STEPS)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """(buffer, checkpoint): three 1.6 s operator episodes and a tiny policy trained on them."""
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.sim import CabinetEnv
    from forcediff.workspace.config import register_configs
    from forcediff.workspace.train import train

    root = tmp_path_factory.mktemp("dagger_base")
    buffer = root / "demos.zarr"
    env = CabinetEnv(sensor_noise=True)
    with ReplayBuffer.create(buffer) as buf:
        for i in range(3):
            r = _operator_episode(env, train_seed(i))
            buf.add_episode(r.episode, meta=r.meta)
    env.close()
    register_configs()
    train(compose_train_config([*TRAIN, f"task.dataset_path={buffer}", f"run_dir={root / 'run'}"]))
    return buffer, root / "run" / "checkpoints" / "latest.pt"


def test_mixture_with_beta_one_is_the_operator_episode():
    """β = 1: the same seed gives the plain operator episode's actions and observations
    exactly, every action executed by the operator and labelled with itself."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=True)
    seed = train_seed(7)
    plain = _operator_episode(env, seed)
    mix = MixtureAgent(None, OperatorAgent(), beta=1.0, seed=3)
    mixed = run_episode(env, mix, seed=seed, record=True, max_steps=STEPS)
    env.close()
    assert mixed.n_steps == plain.n_steps == STEPS
    for k in (*OBS_KEYS, "action"):
        np.testing.assert_array_equal(mixed.episode[k], plain.episode[k], err_msg=k)
    np.testing.assert_array_equal(mix.labels[:STEPS], plain.episode["action"])
    assert mix.by_operator.all() and len(mix.by_operator) == STEPS


def test_bad_beta_is_refused():
    with pytest.raises(ValueError, match="beta must be in"):
        MixtureAgent(None, OperatorAgent(), beta=1.5)
    with pytest.raises(ValueError, match="needs a policy"):
        MixtureAgent(None, OperatorAgent(), beta=0.5)


def _operator_replay(episode: dict, seed: int) -> np.ndarray:
    """A fresh operator's actions on the recorded observations (its history of CHUNK frames at
    every CHUNK-th step, padded at the start), the independent oracle of the labels."""
    op = OperatorAgent()
    op.reset(seed)
    out = []
    for t in range(0, len(episode["action"]), CHUNK):
        idx = [max(t - CHUNK + 1 + j, 0) for j in range(CHUNK)]
        out.append(op.act({k: episode[k][idx] for k in OBS_KEYS}, {}))
    return np.concatenate(out)[: len(episode["action"])]


def test_round_appends_operator_labels_and_resumes_after_kills(base, tmp_path, monkeypatch):
    """One round (β = 0: the policy executes every chunk): killed during its second rollout
    episode, then between rollout and training; each rerun goes on. The buffer ends with the
    3 demonstrations and 2 new episodes tagged collection dagger / round 1 / β 0 (source sim), on
    training seeds,
    whose actions are the operator's (a fresh operator replayed on their observations), not the
    executed policy's; training started from the base weights; the final row was written."""
    import forcediff.dagger.stages as stages
    import forcediff.rollout as rollout
    from forcediff import load_policy
    from forcediff.dagger.cli import run
    from forcediff.dagger.rounds import DaggerError
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workspace.checkpoint import load_checkpoint

    buffer, ckpt = base
    out = tmp_path / "dagger"
    argv = [*TRAIN, f"out={out}", f"base_checkpoint={ckpt}", f"base_buffer={buffer}", "rounds=1",
            "episodes_per_round=2", "beta=[0.0]", f"max_steps={STEPS}", "steps_per_round=2",
            "evaluate_every_round=false", "final_evaluation=false", "progress=false", "device=cpu",
            "eval_first_scene=42", "eval_n_scenes=1", "eval_max_steps=8", "final_first_scene=41",
            "final_n_scenes=1", "training.lr=1e-12",
            "rollout_workers=1"]   # in this process: the kill below patches its run_episode
    real_episode, calls = rollout.run_episode, []

    def killed_on_second(*a, **kw):
        calls.append(kw.get("seed"))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_episode(*a, **kw)

    monkeypatch.setattr(rollout, "run_episode", killed_on_second)
    with pytest.raises(KeyboardInterrupt):
        run(argv, log=lambda _: None)
    assert ReplayBuffer.open(out / "buffer.zarr").n_episodes == 4
    monkeypatch.setattr(rollout, "run_episode", real_episode)

    def killed_train(*a, **kw):
        raise KeyboardInterrupt

    real_train = stages.train_round
    monkeypatch.setattr(stages, "train_round", killed_train)
    with pytest.raises(KeyboardInterrupt):
        run(argv, log=lambda _: None)
    state = json.loads((out / "round_1" / "state.json").read_text())
    assert set(state) == {"rollout"} and state["rollout"]["episodes"] == 2
    monkeypatch.setattr(stages, "train_round", real_train)
    lines: list[str] = []
    results, study = tmp_path / "results", tmp_path / "study"
    study.mkdir()
    (study / "summaries.json").write_text(json.dumps(
        {"wrench_tactile": {"n": 40, "success": 3, "excessive_force": 9, "timeout": 28}}))
    with pytest.raises(DaggerError, match=r"other settings \(episodes_per_round: 2 before, 3 now; "
                       r"steps_per_round: 2 before, 4 now; training.training.lr: 1e-12 before, 0.1 now\)"):
        run([*argv, "episodes_per_round=3", "steps_per_round=4", "training.lr=0.1"], log=lambda _: None)
    run([*argv, "final_evaluation=true", "workers=1", "envs_per_worker=1", f"results={results}",
         f"study_results={study}", "evaluate_every_round=true"], log=lines.append)

    buf = ReplayBuffer.open(out / "buffer.zarr")
    assert buf.n_episodes == 5
    new = [buf.episode_meta(i) for i in range(3, 5)]
    assert [m["seed"] for m in new] == [train_seed(500), train_seed(501)]
    assert not any(is_eval_seed(m["seed"]) for m in new)
    assert all(m["collection"] == "dagger" and m["source"] == "sim" and m["round"] == 1 and m["beta"] == 0.0
               and m["agent"] == "operator"
               and m["operator_fraction"] == 0.0 and m["length"] == STEPS for m in new)
    for i, m in zip(range(3, 5), new):
        ep = buf.get_episode(i)
        np.testing.assert_array_equal(ep["action"], _operator_replay(ep, m["seed"]))
    state = json.loads((out / "round_1" / "summary.json").read_text())
    assert set(state) == {"round", "rollout", "train", "evaluate"}
    assert state["train"]["init_from"] == str(ckpt)
    assert state["evaluate"]["scenes"] == [42, 42] and state["evaluate"]["n"] == 1
    written = json.loads((results / "dagger.json").read_text())
    row = written["row"]
    assert row["row"] == "wrench_tactile+dagger" and row["scenes"] == [41, 41] and row["n"] == 1
    assert row["timeout"] == 1 and row["comparison"]["study_n"] == 40   # cut at 8 steps
    assert [r["round"] for r in written["rounds"]] == [1]
    assert written["base"]["evaluate"]["scenes"] == [42, 42]      # round 0: the base policy
    report = (results / "dagger.md").read_text()
    assert "`python experiments/dagger.py " in report
    assert "| `wrench_tactile+dagger` | 1 | 0 (0 %) |" in report
    assert "| `wrench_tactile` (study) | 40 | 3 (8 %) |" in report
    assert "| 0 (base) |" in report and "| 1 | 0 | 2 (2 timeout) | 32 | 0 % | 5 | 2 |" in report
    assert (results / "figures" / "dagger_rounds.png").stat().st_size > 0
    # training.init_from: with a vanishing learning rate (1e-12: Adam moves a weight by about
    # that a step) the round's weights are the base policy's (its EMA weights), not the new
    # run's seeded initialisation
    source = load_policy(ckpt).state_dict()
    got = load_checkpoint(out / "round_1" / "train" / "checkpoints" / "latest.pt")["model"]
    assert set(got) == set(source)
    for k, v in source.items():
        torch.testing.assert_close(got[k], v, rtol=0, atol=1e-9, msg=k)
    assert state["train"]["global_step"] == 2 and state["train"]["train_episodes"] >= 4
    assert "init_from: " + str(ckpt) in (out / "round_1" / "train" / "config.yaml").read_text()
    assert any(line.startswith("round 0 (the base policy): eval_seed 42-42: success 0/1") for line in lines)
    assert any(line.startswith("round 1: beta 0, +2 episodes (32 labelled steps, 0 % executed by the "
                               "operator")
               for line in lines), lines


def test_rollouts_in_two_worker_processes_append_the_episodes_one_process_would(base, tmp_path):
    """rollout_workers=2 runs a round's episodes in two processes (one thread each) and appends
    them in seed order, each equal, array for array, to the same round run in this process with
    one thread (β = 0.5: policy and operator chunks mixed); a rerun appends nothing."""
    import shutil
    from types import SimpleNamespace

    from forcediff.dagger.rounds import rollout
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.sim import CabinetEnv

    buffer, ckpt = base
    env_spec = {"_target_": f"{CabinetEnv.__module__}.CabinetEnv", "sensor_noise": True}
    labeller = {"_target_": f"{OperatorAgent.__module__}.OperatorAgent"}
    got = {}
    threads = torch.get_num_threads()
    for workers in (2, 1):
        path = tmp_path / f"w{workers}.zarr"
        shutil.copytree(buffer, path)
        s = SimpleNamespace(betas=[0.5], device="cpu", seed=0, max_steps=STEPS, rollout_workers=workers,
                            progress=False, first_scene=500, episodes_per_round=2)
        torch.set_num_threads(1)
        try:
            summary = rollout(s, 1, ckpt, env_spec, labeller, path)
            assert rollout(s, 1, ckpt, env_spec, labeller, path)["episodes"] == 2   # nothing new
        finally:
            torch.set_num_threads(threads)
        assert summary["workers"] == workers and summary["episodes"] == 2
        buf = ReplayBuffer.open(path)
        assert buf.n_episodes == 5
        got[workers] = [(buf.episode_meta(i), buf.get_episode(i)) for i in range(3, 5)]
    assert [m["seed"] for m, _ in got[2]] == [train_seed(500), train_seed(501)]
    assert 0.0 < sum(m["operator_fraction"] for m, _ in got[2]) < 2.0   # both kinds of chunk ran
    for (m2, e2), (m1, e1) in zip(got[2], got[1]):
        assert m2["operator_fraction"] == m1["operator_fraction"] and m2["outcome"] == m1["outcome"]
        for k in e1:
            np.testing.assert_array_equal(e2[k], e1[k], err_msg=k)


def test_the_buffer_copy_takes_the_base_buffers_caches_along(base, tmp_path):
    """OUT/buffer.zarr holds the base buffer's episodes and meta, and its sidecar caches (the
    frozen encoders' features, the aux loss's target poses) come along, byte for byte."""
    from types import SimpleNamespace

    from forcediff.dagger.rounds import prepare_buffer
    from forcediff.data.aux_target import cache_path
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.model.feature_cache import cache_dir

    buffer, _ = base
    src = tmp_path / "base" / "demos.zarr"
    import shutil

    shutil.copytree(buffer, src)
    cache_dir(src).mkdir()
    (cache_dir(src) / "camera.npz").write_bytes(b"camera features")
    cache_path(src).write_bytes(b"target poses")
    s = SimpleNamespace(out=tmp_path / "out", base_buffer=src, progress=False)
    path = prepare_buffer(s)
    a, b = ReplayBuffer.open(src), ReplayBuffer.open(path)
    assert b.n_episodes == a.n_episodes == 3 and b.episode_meta(2)["seed"] == a.episode_meta(2)["seed"]
    np.testing.assert_array_equal(a.get_episode(1)["action"], b.get_episode(1)["action"])
    assert (cache_dir(path) / "camera.npz").read_bytes() == b"camera features"
    assert cache_path(path).read_bytes() == b"target poses"
    assert not (s.out / "buffer.zarr.partial").exists()


def test_policy_chunks_are_not_the_labels(base):
    """β = 0 executes the policy's chunks (whole, in operator-sized pieces) and records the
    operator's: the executed actions are the policy's own, and they differ from the labels."""
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv
    from forcediff.workspace.evaluate import policy_agent

    _, ckpt = base
    env = CabinetEnv(sensor_noise=True)
    seed = train_seed(9)
    policy = policy_agent(str(ckpt), device="cpu")   # its noise restarts at every episode's reset
    plain = run_episode(env, policy, seed=seed, record=True, max_steps=STEPS)
    mix = MixtureAgent(policy, OperatorAgent(), beta=0.0)
    mixed = run_episode(env, mix, seed=seed, record=True, max_steps=STEPS)
    env.close()
    np.testing.assert_array_equal(mixed.traces["action"], plain.traces["action"])
    np.testing.assert_array_equal(mixed.episode["camera"], plain.episode["camera"])
    assert not mix.by_operator.any() and len(mix.labels) == STEPS
    assert np.abs(mix.labels - mixed.traces["action"]).max() > 1e-3


def test_overrides_split_between_dagger_and_training():
    """Keys of conf/dagger.yaml go to DAgger, the rest (groups, nested and top-level training
    keys, seed= included) compose the training config."""
    from omegaconf import OmegaConf

    from forcediff.dagger.cli import split_overrides

    keys = set(OmegaConf.load(ROOT / "conf" / "dagger.yaml").keys())
    mine, train = split_overrides(["scale=desk", "+ablation=wrench_tactile", "seed=3", "rollout_seed=2",
                                   "beta=[0.5,0]", "rounds=2", "training.lr=1e-4", "+task.env.x=1"], keys)
    assert mine == ["rollout_seed=2", "beta=[0.5,0]", "rounds=2"]
    assert train == ["scale=desk", "+ablation=wrench_tactile", "seed=3", "training.lr=1e-4", "+task.env.x=1"]


@pytest.mark.parametrize("override, message", [
    ("beta=[0.5,0.2]", "config key `beta`: 2 values for rounds=4"),
    ("beta=1.2", "config key `beta`: values must lie in"),
    ("rounds=0", "rounds must be >= 1"),
    ("val_fraction=1.0", "config key `val_fraction`"),
])
def test_bad_settings_name_their_key(override, message):
    from forcediff.dagger.cli import compose
    from forcediff.dagger.rounds import DaggerError, settings

    train_cfg = compose("config", ["+ablation=wrench_tactile", "scale=desk"])
    with pytest.raises(DaggerError, match=message.replace("[", r"\[")):
        settings(compose("dagger", [override]), train_cfg, "wrench_tactile")


def test_desk_defaults_fit_the_issue():
    """The desk defaults: 4 rounds, β falling to 0, rollouts on training scenes only, the
    study's policy as the base, the final row under results/desk_beyond."""
    from forcediff.dagger.cli import compose
    from forcediff.dagger.rounds import round_seeds, settings

    train_cfg = compose("config", ["+ablation=wrench_tactile", "scale=desk"])
    s = settings(compose("dagger", []), train_cfg, "wrench_tactile")
    assert s.rounds == 4 and s.betas == [0.5, 0.25, 0.125, 0.0]
    assert s.base_checkpoint == Path("outputs/ablation_desk/train/wrench_tactile/checkpoints/best")
    assert s.base_buffer == Path(train_cfg.task.dataset_path) and s.results == Path("results/desk_beyond")
    assert (s.eval_first_scene, s.eval_n_scenes, s.final_first_scene, s.final_n_scenes) == (40, 10, 0, 40)
    seeds = [x for k in range(1, s.rounds + 1) for x in round_seeds(s, k)]
    assert s.episodes_per_round == 10 and s.steps_per_round == 1000
    assert len(set(seeds)) == 40 and not any(is_eval_seed(x) for x in seeds)


def test_final_row_is_compared_with_the_study_by_z_tests(tmp_path):
    """The final row beside the study's row of the same mask (the study's summaries.json):
    the pooled two-proportion z of success and excessive force, computed here by hand."""
    import math

    from forcediff.dagger.cli import compose
    from forcediff.dagger.rounds import settings
    from forcediff.dagger.stages import final_row

    train_cfg = compose("config", ["+ablation=wrench_tactile", "scale=desk"])
    study = tmp_path / "study"
    study.mkdir()
    ref = {"n": 40, "success": 2, "excessive_force": 17, "timeout": 21}
    summaries = {"wrench_tactile": ref, "baseline": dict(ref, success=0)}
    (study / "summaries.json").write_text(json.dumps(summaries))
    s = settings(compose("dagger", [f"study_results={study}"]), train_cfg, "wrench_tactile")
    final = {"scenes": [0, 39], "n": 40, "success": 6, "excessive_force": 10, "timeout": 24}
    row = final_row(s, "wrench_tactile", final)
    assert row["row"] == "wrench_tactile+dagger" and row["reference"] == "wrench_tactile"
    for o in ("success", "excessive_force"):
        k1, k2, n = final[o], ref[o], ref["n"]
        p = (k1 + k2) / (40 + n)
        z = (k1 / 40 - k2 / n) / math.sqrt(p * (1 - p) * (1 / 40 + 1 / n))
        assert row["comparison"][o]["study"] == k2
        assert row["comparison"][o]["z"] == pytest.approx(z, rel=1e-12)
        assert row["comparison"][o]["p"] == pytest.approx(math.erfc(abs(z) / math.sqrt(2)), rel=1e-9)
    elsewhere = settings(compose("dagger", [f"study_results={tmp_path}"]), train_cfg, "wrench_tactile")
    missing = final_row(elsewhere, "wrench_tactile", final)
    assert missing["comparison"].startswith("no row 'wrench_tactile'")


def test_report_curve_starts_at_the_base_policy_and_counts_dagger_steps(tmp_path):
    """The rounds' curve: round 0 is the base policy at step 0, round k at the optimiser steps
    DAgger trained up to it; the table gives each round's outcomes; a round without an
    evaluation has no point; a stage result without the failure details is completed from its
    evaluation folder's summary.json."""
    from forcediff.dagger.report import curve_rows, rounds_table, write_report

    def ev(success, ef, timeout, fr=0):
        return {"scenes": [40, 49], "n": 10, "success": success, "excessive_force": ef,
                "timeout": timeout, "success_rate": success / 10, "success_time_mean": None,
                "failed_reactions": fr, "wall_s": 60.0}

    def rnd(k, steps, e):
        st = {"round": k,
              "rollout": {"beta": 0.5 / k, "episodes": 5, "outcomes": {"success": 3, "timeout": 2},
                          "labelled_steps": 4000, "operator_fraction": 0.25, "buffer_episodes": 110 + 5 * k,
                          "wall_s": 120.0},
              "train": {"global_step": steps, "final_train_loss": 0.0123, "wall_s": 240.0}}
        return {**st, "evaluate": e} if e else st

    base = {"evaluate": ev(0, 2, 8, 19)}
    third = {k: v for k, v in ev(3, 1, 6).items() if k != "failed_reactions"}   # read from its folder
    (tmp_path / "round_3" / "eval").mkdir(parents=True)
    (tmp_path / "round_3" / "eval" / "summary.json").write_text(json.dumps({**third, "failed_reactions": 4}))
    states = [rnd(1, 200, ev(1, 2, 7)), rnd(2, 200, None), rnd(3, 200, third)]
    rows = curve_rows(base, states, tmp_path)
    assert [(r["epoch"], r["step"], r["success"], r["excessive_force"]) for r in rows] == [
        (0, 0, 0, 2), (1, 200, 1, 2), (3, 600, 3, 1)]
    assert rows[2]["success_ci_lo"] > 0
    assert rows[0]["failed_reactions"] == 19 and rows[2]["failed_reactions"] == 4
    table = rounds_table(base, states, tmp_path)
    assert table[2] == "| 0 (base) | – | – | – | – | – | – | – | 0/10 | 2 | 8 | 19 | – / – / 1.0 |"
    assert table[4].startswith("| 2 | 0.25 | 5 (3 success, 2 timeout) | 4000 | 25 % | 120 | 200 | 0.0123 "
                               "| – |")
    path = write_report(tmp_path, tmp_path, "python experiments/dagger.py", None, base, states, ["settings"])
    assert "## Rounds" in path.read_text() and (tmp_path / "figures" / "dagger_rounds.png").is_file()


def test_a_rerun_may_add_rounds_and_move_files_but_not_change_what_rounds_were_made_with():
    """settings.json: more rounds (the earlier rounds' β unchanged), another path to the same
    base content and the training keys a resume may change pass; another β for a recorded
    round, another base content or a training setting are named."""
    from forcediff.dagger.record import differences

    stored = {"base_checkpoint": "a/best", "base_checkpoint_id": "sha256:1", "episodes_per_round": 5,
              "beta": {"1": 0.5, "2": 0.25},
              "training": {"training": {"lr": 1e-4, "num_epochs": 3}, "run_dir": "x", "seed": 0}}
    grown = {**stored, "base_checkpoint": "b/best", "beta": {"1": 0.5, "2": 0.25, "3": 0.125},
             "training": {"training": {"lr": 1e-4, "num_epochs": 5}, "run_dir": "y", "seed": 0}}
    assert differences(stored, grown) == {}
    assert differences(stored, {**stored, "beta": {"1": 0.5}}) == {}
    changed = {**stored, "base_checkpoint_id": "sha256:2", "beta": {"1": 0.5, "2": 0.3},
               "training": {"training": {"lr": 1e-3, "num_epochs": 3}, "run_dir": "x", "seed": 0}}
    assert differences(stored, changed) == {"base_checkpoint_id": ("sha256:1", "sha256:2"),
                                            "training.training.lr": (1e-4, 1e-3), "beta.2": (0.25, 0.3)}
