"""The evaluation driver on a constructed environment with known outcomes (no sim, no policy):
records, summary.json, combined table, figures, videos, workers and resume."""

import json

import numpy as np
import pytest

from forcediff.analysis.reactions import count_failed_reactions
from forcediff.analysis.records import json_safe, read_records
from forcediff.modalities import ablation_name
from forcediff.safety import F_NET, Outcome
from forcediff.schema import OBS_FIELDS
from forcediff.task import eval_seed
from forcediff.workspace.evaluate import EvaluationError, PolicyJob, evaluate, lockstep_order


class ScriptedEnv:
    """Outcome by seed: seed % 3 == 0 success at step 10 (success_time 1.0 s), == 1 excessive
    force at step 15, == 2 never ends (cut by max_steps). The TCP follows the commanded x;
    from step 4 to 6 the wrench reads 2 x F_net while the agent stands still."""

    def reset(self, seed=None):
        self.seed, self.t = seed, 0
        self.x = 0.0
        return self._obs(), {"outcome": "running"}

    def _obs(self):
        obs = {k: np.zeros(f.shape, f.dtype) for k, f in OBS_FIELDS.items()}
        obs["tcp_pose"][:] = [self.x, 0, 0.1, 0, 0, 0, 1]
        if 4 <= self.t <= 6:
            obs["wrench"][0] = -2 * F_NET
        return obs

    def step(self, action):
        self.t += 1
        self.x = float(action[0])
        kind = self.seed % 3
        outcome = "running"
        if kind == 0 and self.t == 10:
            outcome = "success"
        if kind == 1 and self.t == 15:
            outcome = "excessive_force"
        info = {"outcome": outcome, "sim_time": self.t / 10,
                "success_time": 1.0 if outcome == "success" else None}
        return self._obs(), 0.0, outcome != "running", False, info

    def render(self):
        return np.full((64, 64, 3), 200, np.uint8)


class StallingAgent:
    """Moves 1 cm per step, except that it stands still from step 2 to 12."""

    name, version, n_obs_steps = "stall", "1", 2

    def __init__(self, env=None):
        self.t = 0

    def reset(self, seed):
        self.t, self.x = 0, 0.0

    def act(self, obs_history, info):
        assert obs_history["camera"].shape == (2, 128, 128, 3)
        out = []
        for _ in range(8):
            if not 2 <= self.t <= 12:
                self.x += 0.01
            self.t += 1
            out.append([self.x, 0, 0.1, 0, 0, 0, 1, 0])
        return np.asarray(out, np.float32)


def _job(tmp_path, name="wrench_tactile"):
    return PolicyJob(name, tmp_path / name, StallingAgent, {"checkpoint": f"{name}.pt",
                                                             "modalities": {"wrench": True, "tactile": True}})


def test_policy_names_from_masks():
    assert ablation_name({"wrench": False, "tactile": False}) == "baseline"
    assert ablation_name({"wrench": True, "tactile": False}) == "wrench"
    assert ablation_name({"wrench": False, "tactile": True}) == "tactile"
    assert ablation_name({"wrench": True, "tactile": True}) == "wrench_tactile"
    assert ablation_name({"tactile": True}) == "tactile"   # a missing key counts as hidden


def test_driver_writes_records_summary_table_figures_and_videos(tmp_path):
    jobs = [_job(tmp_path, "baseline"), _job(tmp_path, "wrench_tactile")]
    s = evaluate(jobs, n_scenes=6, out=tmp_path, env=ScriptedEnv, workers=1, max_steps=30, n_videos=1,
                 progress=False)
    assert [eval_seed(i) % 3 for i in range(3)] == [1, 2, 0]
    for name in ("baseline", "wrench_tactile"):
        summ = json.loads((tmp_path / name / "summary.json").read_text())
        assert (summ["n"], summ["success"], summ["timeout"], summ["excessive_force"]) == (6, 2, 2, 2)
        assert summ["success_time_mean"] == 1.0 and summ["success_time_sem"] == 0.0
        recs = read_records(tmp_path / name)
        assert [r.seed for r in recs] == [eval_seed(i) for i in range(6)]     # the same scenes
        assert [r.n_steps for r in recs] == [15, 30, 10, 15, 30, 10]
        assert recs[0].f_net.shape == (16,) and recs[0].action.shape == (15, 8)
        # TCP at 2 cm for observations 2..13, force over F_net at observations 4..6: 4 and 5 are
        # failed reactions (p[12] = p[4], p[13] = p[5]), 6 is not (p[14] = 3 cm); the 10-step
        # episodes judge only observations 0..2. So 2 + 2 + 0 per 3 scenes.
        expected = sum(count_failed_reactions(r.f_net, r.f_peak, r.tcp_pos) for r in recs)
        assert summ["failed_reactions"] == expected == 8
        assert summ["modalities"] == {"wrench": True, "tactile": True}
        assert [p.name for p in (tmp_path / name / "videos").iterdir()] == ["episode_0000.mp4"]
        assert (tmp_path / name / "videos" / "episode_0000.mp4").stat().st_size > 1000
        assert s[name]["success"] == 2
    table = (tmp_path / "table.md").read_text()
    assert "| baseline | 6 |" in table and "| wrench_tactile | 6 |" in table
    for f in ("table.csv", "heatmaps.png", "heatmaps.pdf", "outcomes.png", "summaries.json"):
        assert (tmp_path / f).stat().st_size > 0
    assert recs[1].outcome == Outcome.TIMEOUT.value and recs[1].meta["max_steps"] == 30


def test_worker_processes_give_the_same_records_and_resume_skips_done(tmp_path):
    one = evaluate([_job(tmp_path / "a")], 3, tmp_path / "a", env=ScriptedEnv, workers=1, max_steps=20,
                   n_videos=0, progress=False, figures=False)
    two = evaluate([_job(tmp_path / "b")], 3, tmp_path / "b", env=ScriptedEnv, workers=2, max_steps=20,
                   n_videos=0, progress=False, figures=False)
    ra, rb = read_records(tmp_path / "a" / "wrench_tactile"), read_records(tmp_path / "b" / "wrench_tactile")
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.tcp_pos, y.tcp_pos)
        assert x.outcome == y.outcome
    assert json_safe(one["wrench_tactile"]) == json_safe(two["wrench_tactile"])
    seen = []
    evaluate([_job(tmp_path / "a")], 4, tmp_path / "a", env=ScriptedEnv, workers=1, max_steps=20, n_videos=0,
             resume=True, progress=False, on_result=seen.append, figures=False)
    assert [r["index"] for r in seen] == [3]     # scenes 0..2 were kept


def test_bad_settings_are_named(tmp_path):
    with pytest.raises(EvaluationError, match="n_scenes"):
        evaluate([_job(tmp_path)], 0, tmp_path, env=ScriptedEnv, workers=1)
    from forcediff.workspace.evaluate import checkpoint_jobs
    with pytest.raises(EvaluationError, match="no checkpoint"):
        checkpoint_jobs([], tmp_path)


def _no_wall(meta):
    return {k: v for k, v in meta.items() if k != "wall_time"}


def test_lockstep_slots_give_the_same_records_and_resume_keeps_done_scenes(tmp_path):
    def run(root, n, slots, **kw):
        jobs = [_job(root, "baseline"), _job(root, "wrench_tactile")]
        return evaluate(jobs, n, root, env=ScriptedEnv, workers=1, envs_per_worker=slots, max_steps=20,
                        n_videos=1, progress=False, figures=False, **kw)

    one, three = run(tmp_path / "a", 5, 1), run(tmp_path / "b", 5, 3)
    assert json_safe(one) == json_safe(three)
    for name in ("baseline", "wrench_tactile"):
        ra, rb = read_records(tmp_path / "a" / name), read_records(tmp_path / "b" / name)
        assert [r.index for r in rb] == list(range(5))
        for x, y in zip(ra, rb):
            assert ((x.seed, x.outcome, x.n_steps, x.success_time)
                    == (y.seed, y.outcome, y.n_steps, y.success_time))
            assert _no_wall(x.meta) == _no_wall(y.meta) and set(x.meta) == set(y.meta)
            for k in ("f_net", "f_peak", "tcp_pos", "action"):
                np.testing.assert_array_equal(getattr(x, k), getattr(y, k))
        assert [p.name for p in (tmp_path / "b" / name / "videos").iterdir()] == ["episode_0000.mp4"]
    seen = []
    run(tmp_path / "b", 7, 3, resume=True, on_result=seen.append)
    assert sorted((r["policy"], r["index"]) for r in seen) == [(p, i) for p in ("baseline", "wrench_tactile")
                                                               for i in (5, 6)]
    assert len(read_records(tmp_path / "b" / "baseline")) == 7


def test_lockstep_order_takes_scene_blocks_policy_by_policy(tmp_path):
    a, b = _job(tmp_path, "baseline"), _job(tmp_path, "wrench")
    tasks = [(j, i) for i in range(3, 8) for j in (b, a)]     # any order in, scenes 3..7

    def order(block):
        return [(t[0].name, t[1]) for t in lockstep_order(tasks, ["baseline", "wrench"], 3, block)]

    assert order(1) == [(n, i) for i in range(3, 8) for n in ("baseline", "wrench")]
    assert order(2) == [("baseline", 3), ("baseline", 4), ("wrench", 3), ("wrench", 4),
                        ("baseline", 5), ("baseline", 6), ("wrench", 5), ("wrench", 6),
                        ("baseline", 7), ("wrench", 7)]
    assert order(10) == [(n, i) for n in ("baseline", "wrench") for i in range(3, 8)]
    with pytest.raises(EvaluationError, match="block"):
        lockstep_order(tasks, ["baseline", "wrench"], 3, 0)


def test_envs_per_worker_must_be_positive(tmp_path):
    with pytest.raises(EvaluationError, match="envs_per_worker"):
        evaluate([_job(tmp_path)], 2, tmp_path, env=ScriptedEnv, workers=1, envs_per_worker=0)


def test_resume_refuses_another_checkpoint_or_other_settings_naming_both(tmp_path):
    def job(ck, cid):
        meta = {"checkpoint": ck, "checkpoint_id": cid, "modalities": {"wrench": True, "tactile": True}}
        return PolicyJob("wt", tmp_path / "wt", StallingAgent, meta)

    run = dict(out=tmp_path, env=ScriptedEnv, workers=1, max_steps=20, n_videos=0, progress=False,
               figures=False)
    evaluate([job("a.pt", "sha256:aaa")], 2, **run)
    with pytest.raises(EvaluationError, match=r"checkpoint a\.pt \(sha256:aaa\), not of b\.pt \(sha256:bbb"):
        evaluate([job("b.pt", "sha256:bbb")], 3, resume=True, **run)
    with pytest.raises(EvaluationError, match="other settings.*max_steps.*20.*25"):
        evaluate([job("a.pt", "sha256:aaa")], 3, resume=True, **{**run, "max_steps": 25})
    # the same content under another path (a copied or exported file) resumes; 3 records, not 6
    seen = []
    s = evaluate([job("copy/a.pt", "sha256:aaa")], 3, resume=True, on_result=seen.append, **run)
    assert [r["index"] for r in seen] == [2] and s["wt"]["n"] == 3
    assert len(read_records(tmp_path / "wt")) == 3
    # without resume the folder is started over for the new checkpoint
    s = evaluate([job("b.pt", "sha256:bbb")], 1, **run)
    assert s["wt"]["n"] == 1 and s["wt"]["checkpoint_id"] == "sha256:bbb"
    # a folder of an older forcediff (no evaluation.json) is judged by its records' paths
    (tmp_path / "wt" / "evaluation.json").unlink()
    with pytest.raises(EvaluationError, match=r"before evaluation\.json existed.*b\.pt.*a\.pt"):
        evaluate([job("a.pt", "sha256:aaa")], 2, resume=True, **run)
    seen.clear()
    evaluate([job("b.pt", "sha256:bbb")], 2, resume=True, on_result=seen.append, **run)
    assert [r["index"] for r in seen] == [1]
