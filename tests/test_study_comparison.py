"""A study beside an earlier one and the paper (forcediff/analysis/study_comparison.py), the
study's reference rows (the demonstrator by name, the oracle) and the encoder record of a run."""

import json

import pytest
import yaml

from forcediff.analysis.study_comparison import (
    EarlierStudy,
    beside_markdown,
    changes_markdown,
    direction_markdown,
    direction_rows,
)
from forcediff.analysis.study_report import demonstrator_row


def _summary(n=40, success=0, excessive_force=0, **kw):
    return {"n": n, "success": success, "excessive_force": excessive_force,
            "timeout": n - success - excessive_force, "failed_reactions": 0, **kw}


SUMMARIES = {
    "baseline": _summary(success=10, excessive_force=12),
    "wrench": _summary(success=20, excessive_force=5),
    "tactile": _summary(success=8, excessive_force=4),
    "wrench_tactile": _summary(success=24, excessive_force=2, success_time_mean=41.25),
}


def test_the_paper_s_direction_and_its_z_tests_match_statsmodels():
    from statsmodels.stats.proportion import proportions_ztest

    rows = {r["policy"]: r for r in direction_rows(SUMMARIES)}
    assert list(rows) == ["wrench", "tactile", "wrench_tactile"]
    assert rows["wrench"]["paper_direction"] and rows["wrench_tactile"]["paper_direction"]
    assert not rows["tactile"]["paper_direction"]          # fewer successes than baseline
    for name, r in rows.items():
        for o in ("success", "excessive_force"):
            _, p = proportions_ztest([SUMMARIES[name][o], SUMMARIES["baseline"][o]], [40, 40])
            assert r[f"{o}_p"] == pytest.approx(p, rel=1e-9)
    md = direction_markdown(SUMMARIES)
    assert "| wrench | 20 / 40 (10 / 40) |" in md and "| tactile |" in md and md.count("| yes |") == 2
    assert direction_rows({"wrench": SUMMARIES["wrench"]}) == [] and direction_markdown({}) == ""


def test_the_earlier_study_is_read_back_and_put_beside_with_its_expert_as_the_oracle(tmp_path):
    folder = tmp_path / "desk_first"
    folder.mkdir()
    earlier = {"baseline": _summary(success=0, excessive_force=13),
               "wrench_tactile": _summary(success=1, excessive_force=19, success_time_mean=52.9),
               "expert": _summary(success=35, checkpoint="forcediff.sim.expert.ScriptedExpert")}
    (folder / "summaries.json").write_text(json.dumps(earlier))
    (folder / "training.json").write_text(json.dumps({"wrench_tactile": {"global_step": 1600}}))
    study = EarlierStudy.read(folder).with_reference_rows(demonstrator_row)
    assert study.label == "desk_first" and set(study.summaries) == {"baseline", "wrench_tactile", "oracle"}
    now = {**SUMMARIES, "operator": _summary(success=30), "oracle": _summary(success=34)}
    md = beside_markdown(now, study)
    assert "| wrench_tactile | 1 → 24 | 19 → 2 | 20 → 14 | 52.9 → 41.2 | 0 → 0 | 22 |" in md
    assert "| oracle | 35 → 34 |" in md and "| operator | – → 30 |" in md and "| wrench | – → 20 |" in md
    frozen_sim = {"camera_pretrained": "sim", "freeze_camera": True, "tactile_pretrained": "sim",
                  "freeze_tactile": True}
    training = {"wrench_tactile": {"global_step": 6800, "encoders": frozen_sim}}
    changes = changes_markdown(training, study, "operator", "oracle")
    assert "- demonstrator: `oracle` → `operator`" in changes
    assert ("- `wrench_tactile`: steps 1600 → 6800; encoders both random init, trained → camera sim, "
            "frozen; tactile sim, frozen") in changes
    with pytest.raises(FileNotFoundError, match="no summaries.json"):
        EarlierStudy.read(tmp_path / "nowhere")


@pytest.mark.parametrize("agent, expert, oracle, rows", [
    ("forcediff.operator.agent.OperatorAgent", True, True, ["operator", "oracle"]),
    ("forcediff.sim.expert.ScriptedExpert", True, True, ["oracle"]),     # the demonstrator is the oracle
    ("forcediff.operator.agent.OperatorAgent", False, True, ["oracle"]),
    ("forcediff.operator.agent.OperatorAgent", True, False, ["operator"]),
    ("my.Agent", True, False, ["expert"]),
])
def test_reference_rows_name_the_demonstrator_and_add_the_oracle(agent, expert, oracle, rows):
    from forcediff.study.evaluation import reference_agents
    from forcediff.study.plan import parse_args

    opts = parse_args(["scale=desk", f"expert={str(expert).lower()}", f"oracle={str(oracle).lower()}"])[0]
    task = {"agent": {"_target_": agent, "home_dwell_s": 1.6}}
    got = reference_agents(opts, task)
    assert list(got) == rows
    if "oracle" in got and agent.endswith("OperatorAgent"):   # the oracle's own desk settings
        assert got["oracle"] == {"_target_": "forcediff.sim.expert.ScriptedExpert", "max_extract": 0,
                                 "release_sealed": True, "home_dwell_s": 1.6}
    else:
        assert got[rows[0]] == task["agent"]


def test_a_run_records_which_encoder_weights_it_started_from(tmp_path):
    from forcediff.study.resume import TrainStatus, run_encoders, run_facts

    assert run_encoders(tmp_path) is None
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(
        {"policy": {"camera_pretrained": "sim", "freeze_camera": True, "down_dims": [8]}}))
    want = {"camera_pretrained": "sim", "freeze_camera": True, "tactile_pretrained": False,
            "freeze_tactile": False}
    assert run_encoders(tmp_path) == want
    facts = run_facts(tmp_path, TrainStatus("done", 8, 8, 1600))
    assert facts["encoders"] == want


def test_the_study_finds_its_earlier_results_or_names_them_missing(tmp_path):
    from forcediff.study.plan import parse_args
    from forcediff.study.report import earlier_study

    (tmp_path / "summaries.json").write_text(json.dumps({"baseline": _summary()}))
    opts = parse_args(["scale=desk", f"earlier_results={tmp_path}"])[0]
    study, missing = earlier_study(opts)
    assert missing is None and study.summaries == {"baseline": _summary()}
    gone = str(tmp_path / "gone")
    assert earlier_study({**opts, "earlier_results": gone}) == (None, gone)
    assert earlier_study({**opts, "earlier_results": None}) == (None, None)
    assert parse_args(["scale=desk"])[0]["earlier_results"] == "results/desk_first"


def test_the_pretrain_stage_builds_only_the_missing_sim_encoders(tmp_path, monkeypatch):
    from forcediff.study import pretraining
    from forcediff.study.log import Log

    policy = {"camera_pretrained": "sim", "camera_pretrained_path": None, "tactile_pretrained": "sim",
              "tactile_pretrained_path": str(tmp_path / "enc" / "tactile.safetensors")}
    wanted = pretraining.wanted_encoders(policy, tmp_path)
    assert wanted == {"camera": tmp_path / "data/encoders/camera.safetensors",
                      "tactile": tmp_path / "enc/tactile.safetensors"}
    assert pretraining.wanted_encoders({"camera_pretrained": "imagenet", "tactile_pretrained": False},
                                       tmp_path) == {}
    (tmp_path / "enc").mkdir()
    (tmp_path / "enc" / "tactile.safetensors").write_bytes(b"x")     # exists: not rebuilt
    calls = []
    monkeypatch.setattr("forcediff.pretrain.job.run", lambda c, progress: calls.append(c) or {})
    log = Log(tmp_path / "out")
    pretraining.pretrain_missing(policy, tmp_path, log)
    assert [(list(c.encoders), c.out_dir) for c in calls] == [(["camera"], str(tmp_path / "data/encoders"))]
    assert calls[0].camera.steps == 2000 and calls[0].work_dir == str(tmp_path / "data/encoders/work")
    assert [s["stage"] for s in log.stages] == ["pretrain:camera"]
    odd = {"camera_pretrained": "sim", "camera_pretrained_path": str(tmp_path / "mine.safetensors")}
    with pytest.raises(SystemExit, match="not named camera.safetensors"):
        pretraining.pretrain_missing(odd, tmp_path, log)


def test_data_scaling_rows_sit_beside_the_study_s_with_z_tests():
    from statsmodels.stats.proportion import proportions_ztest

    from forcediff.analysis.study_comparison import ScalingPoint, scaling_markdown, scaling_rows

    more = EarlierStudy("results/desk_300demos", "results/desk_300demos",
                        {"baseline": _summary(success=14, excessive_force=6),
                         "wrench_tactile": _summary(success=31, excessive_force=1)}, {})
    points = [ScalingPoint(300, "results/desk_300demos", "cmd 300", more),
              ScalingPoint(1000, "results/desk_1000demos", "python experiments/ablation_study.py "
                           "scale=desk demos=1000")]
    rows = scaling_rows(SUMMARIES, 100, points)
    assert [(r["policy"], r["demos"]) for r in rows] == [
        ("baseline", 100), ("baseline", 300), ("wrench_tactile", 100), ("wrench_tactile", 300)]
    for r in rows[1::2]:
        for o in ("success", "excessive_force"):
            _, p = proportions_ztest([more.summaries[r["policy"]][o], SUMMARIES[r["policy"]][o]], [40, 40])
            assert r[f"{o}_p"] == pytest.approx(p, rel=1e-9)
    md = scaling_markdown(SUMMARIES, 100, points)
    assert "| wrench_tactile | 100 | 24 / 40 | 2 / 40 | 14 / 40 | this study | – |" in md
    assert f"| wrench_tactile | 300 | 31 / 40 | 1 / 40 | 8 / 40 | {rows[3]['success_p']:.3f} |" in md
    assert ("_The point of 1000 demonstrations (results/desk_1000demos) has not run: "
            "`python experiments/ablation_study.py scale=desk demos=1000`._") in md
    assert scaling_markdown(SUMMARIES, 100, []) == ""


def test_demos_makes_a_data_scaling_point_with_its_own_buffer_and_folders(tmp_path, monkeypatch):
    from forcediff.study.plan import ROOT, SCALING_POLICIES, parse_args

    opts, train_o, _ = parse_args(["scale=desk", "demos=300"])
    assert train_o == ["task.n_demos=300",
                       "task.dataset_path=data/sim_cabinet_desk_operator_300demos/demos.zarr"]
    assert opts["train_overrides"] == train_o
    assert opts["out"].name == "ablation_desk_300demos"
    assert opts["results"] == ROOT / "results" / "desk_300demos"
    assert not any(opts[k] for k in ("expert", "oracle", "curve", "ship"))
    assert opts["earlier_results"] is None and opts["scaling"] == []
    sel = opts["selection"]
    assert sel.names == frozenset(SCALING_POLICIES)
    assert sel.wants("train", "wrench_tactile") and not sel.wants("train", "wrench")
    assert not sel.wants("evaluate", "operator")
    kept, train_o, _ = parse_args(["scale=desk", "demos=300", "curve=true", f"dataset={tmp_path}"])
    assert kept["curve"] and train_o == ["task.n_demos=300"]          # dataset= is used as it is
    assert parse_args(["scale=desk"])[0]["scaling"] == [300]
    assert parse_args(["scale=desk"])[0]["selection"].names is None
    with pytest.raises(SystemExit, match="at least 1"):
        parse_args(["scale=desk", "demos=0"])
    with pytest.raises(SystemExit, match="not both"):
        parse_args(["scale=desk", "demos=300", "train.task.n_demos=50"])


def test_the_study_report_shows_its_scaling_points(tmp_path, monkeypatch):
    from forcediff.analysis.study_report import StudyResults, write_study_report
    from forcediff.study.plan import parse_args
    from forcediff.study.report import scaling_points

    monkeypatch.chdir(tmp_path)                        # scale=test: the point's results are its out folder
    opts = parse_args(["scale=test", "scaling=[300,500]"])[0]
    task = {"dataset_path": "data/x/demos.zarr", "n_demos": 100}
    folder = tmp_path / "outputs" / "ablation_test_300demos"
    folder.mkdir(parents=True)
    (folder / "summaries.json").write_text(json.dumps({"wrench_tactile": _summary(success=30)}))
    points = scaling_points(opts, task)
    assert [(p.demos, p.study is not None) for p in points] == [(300, True), (500, False)]
    assert points[1].command.endswith("scale=test demos=500")
    md = write_study_report(tmp_path / "results", StudyResults(
        "test", "cmd", [0], base_demos=100, scaling=points)).read_text()
    assert "## Data scaling" in md and "| wrench_tactile | 300 | 30 / 40 |" in md
    assert "demos=500`._" in md
