"""experiments/ablation_study.py: argument handling and the report, on constructed evaluation
records (the full study needs the whole stack and minutes; it is run by hand, see README)."""

import importlib.util
from pathlib import Path

import pytest

from forcediff.analysis.influence import InfluenceReport
from forcediff.analysis.records import write_record
from forcediff.analysis.synthetic import synthetic_records
from forcediff.workspace.evaluate import PolicyJob, write_outputs

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("ablation_study",
                                                  ROOT / "experiments" / "ablation_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_arguments_scales_and_passthrough(study, tmp_path):
    opts, tr, ev = study.parse_args(["scale=paper", f"out={tmp_path}", "train.seed=3",
                                     "eval.latency_steps=2"])
    assert (opts["n_scenes"], opts["max_steps"], opts["out"]) == (40, None, tmp_path.resolve())
    assert tr == ["seed=3"] and ev == ["latency_steps=2"]
    opts, _, _ = study.parse_args(["scale=smoke", "n_scenes=3", "max_steps=50"])
    assert (opts["n_scenes"], opts["max_steps"]) == (3, 50)
    with pytest.raises(SystemExit, match="unknown key"):
        study.parse_args(["n_scene=3"])
    with pytest.raises(SystemExit, match="scale"):
        study.parse_args(["scale=huge"])


def test_report_holds_table_failed_reactions_commands_and_figures(study, tmp_path):
    eval_dir = tmp_path / "eval"
    jobs = []
    for i, name in enumerate(study.ABLATIONS):
        for r in synthetic_records(name, n=3, stall_prob=0.2 * i, n_steps=40, seed=i):
            write_record(eval_dir / name, r)
        jobs.append(PolicyJob(name, eval_dir / name, None, {"checkpoint": f"{name}.pt"}))
    summaries = write_outputs(jobs, eval_dir, figures=False)   # figures: tested in test_analysis_*
    noise = {"pos_mm": 1.0, "yaw_deg": 0.0, "grip": 0.0}
    reports = {j.name: InfluenceReport(j.name, 4, noise, {"camera": {"shuffle": dict(noise, ratio=1.0)}})
               for j in jobs}
    opts, _, _ = study.parse_args(["scale=test", f"out={tmp_path}"])
    log = study.Log(tmp_path)
    log.commands.append("python train.py -m +ablation=baseline,wrench,tactile,wrench_tactile scale=test")
    log.stages.append({"stage": "train", "wall_s": 1.0, "rc": 0})
    path = study.write_report(opts, log, eval_dir, {j.name: j.meta["checkpoint"] for j in jobs}, reports)
    md = path.read_text()
    assert "| wrench_tactile | 3 |" in md                               # the outcome table
    for name in study.ABLATIONS:                                       # failed reactions vs the paper
        paper = study.PAPER_FAILED_REACTIONS[name]
        assert f"| {name} | {summaries[name]['failed_reactions']} | 3 | {paper} (40) |" in md
    assert "python train.py -m +ablation=baseline,wrench,tactile,wrench_tactile" in md
    assert '"torch"' in md and (tmp_path / "versions.json").exists() and (tmp_path / "commands.txt").exists()
    for f in ("influence.png", "influence.pdf"):
        assert (tmp_path / "figures" / f).stat().st_size > 0
