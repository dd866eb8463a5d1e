"""The ablation study (forcediff/study/, run by experiments/ablation_study.py): arguments,
stage selection and per-stage resume on constructed working folders (real checkpoint files,
real records on disk; nothing is trained or rolled out here: the full study needs hours,
docs/study.md), and the results folder built from synthetic records."""

import csv
import json
import types
from pathlib import Path

import numpy as np
import pytest

from forcediff.analysis.demonstrations import demonstration_stats, demonstration_traces
from forcediff.analysis.learning_curve import curve_row, read_curve
from forcediff.analysis.records import summarize, write_record
from forcediff.analysis.study_report import StudyResults, success_times, write_study_report
from forcediff.analysis.synthetic import synthetic_records
from forcediff.data.synthetic import make_synthetic_buffer
from forcediff.study.resume import TrainStatus, curve_epochs, next_stop, train_command, train_status
from forcediff.study.selection import Selection, StudyError
from forcediff.workspace.checkpoint import save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
ENV = {"_target_": "forcediff.sim.env.CabinetEnv", "sensor_noise": True, "n_obstacles": [16, 20]}
SUMMARY_FIELDS = (
    "n",
    "success",
    "timeout",
    "excessive_force",
    "success_rate",
    "success_ci95",
    "success_time_mean",
    "success_time_sem",
    "failed_reactions",
    "seeds",
    "truncated",
)


@pytest.fixture(scope="module")
def study():
    """The study's functions under the names these tests call (forcediff.study's modules)."""
    from forcediff.study import archive, evaluation, log, plan, report, training

    return types.SimpleNamespace(
        ABLATIONS=plan.ABLATIONS, parse_args=plan.parse_args, run_dir=plan.run_dir,
        curve_dir=plan.curve_dir, study_config=plan.study_config, Log=log.Log,
        train_policy=training.train_policy, curve_overrides=training.curve_overrides,
        evaluate_all=evaluation.evaluate_all, evaluation_jobs=evaluation.evaluation_jobs,
        shipped_policy=evaluation.shipped_policy, restore_archive=archive.restore_archive,
        save_archive=archive.save_archive, curve_rows=report.curve_rows, run_wall_s=report.run_wall_s)


def fake_run(
    run_dir: Path, epoch: int, steps_per_epoch: int = 5, summary: bool = True, digest: str = "d0"
) -> Path:
    """A run dir as train.py leaves it after ``epoch`` epochs: a real (tiny) checkpoint file with
    its progress, the resolved config and, when ``summary``, the run's summary.json."""
    ck = run_dir / "checkpoints" / "latest.pt"
    save_checkpoint(
        {
            "config_yaml": "",
            "modalities": {"wrench": True, "tactile": True},
            "model": {},
            "shapes": {},
            "progress": {"epoch": epoch, "global_step": epoch * steps_per_epoch, "best_val_loss": 0.1},
        },
        ck,
    )
    (run_dir / "config.yaml").write_text(json.dumps({"task": {"env": ENV}}))
    if summary:
        (run_dir / "summary.json").write_text(
            json.dumps(
                {
                    "global_step": epoch * steps_per_epoch,
                    "steps_per_epoch": steps_per_epoch,
                    "epochs": epoch,
                    "history": [{"epoch": epoch, "epoch_time_s": 10.0}],
                    "best_val_loss": 0.1,
                    "rank_weight_digests": [digest],
                }
            )
        )
    return ck


def test_arguments_scales_and_passthrough(study, tmp_path):
    opts, tr, ev = study.parse_args(
        ["scale=paper", f"out={tmp_path}", "train.seed=3", "eval.latency_steps=2"]
    )
    assert (opts["n_scenes"], opts["max_steps"], opts["out"], opts["results"]) == (
        40,
        None,
        tmp_path.resolve(),
        tmp_path.resolve(),
    )
    assert tr == ["seed=3"] and ev == ["latency_steps=2"]
    opts, tr, _ = study.parse_args(
        ["scale=desk", "train.training.stop_after_epoch=2", "train.seed=1", "only=train:wrench_tactile"]
    )
    assert opts["stop_after_epoch"] == 2 and tr == ["seed=1"]  # taken out of the overrides
    assert opts["results"] == ROOT / "results" / "desk" and opts["curve"] and opts["n_scenes"] == 40
    assert opts["selection"].wants("train", "wrench_tactile") and not opts["selection"].wants(
        "train", "wrench"
    )
    assert opts["envs_per_worker"] == 8          # the desk evaluation batches its episodes
    opts, _, _ = study.parse_args(["scale=smoke", "n_scenes=3", "max_steps=50", "expert=false"])
    assert (opts["n_scenes"], opts["max_steps"], opts["expert"], opts["envs_per_worker"]) == (3, 50, False, 1)
    assert study.parse_args(["scale=desk", "envs_per_worker=2"])[0]["envs_per_worker"] == 2
    for bad, msg in (
        (["n_scene=3"], "unknown key"),
        (["scale=huge"], "scale"),
        (["only=trian"], "unknown stage"),
        (["stop_after=eval"], "stop_after"),
        (["envs_per_worker=many"], "integer"),
    ):
        with pytest.raises(SystemExit, match=msg):
            study.parse_args(bad)


def test_selection_runs_named_pieces_and_stops_after_a_stage():
    sel = Selection.parse("train:wrench_tactile,evaluate", None)
    assert sel.wants("train", "wrench_tactile") and not sel.wants("train", "baseline")
    assert sel.wants("evaluate", "expert") and not sel.stage("report") and not sel.stage("collect")
    sel = Selection.parse(None, "train")
    assert sel.stage("collect") and sel.stage("train") and not sel.stage("evaluate")
    assert Selection.parse("train", None).wants("train", "wrench")  # a bare stage: every policy
    with pytest.raises(StudyError, match="unknown stage 'curve'"):
        Selection.parse("curve", None)


def test_learning_curve_points_are_quarters_and_pieces_stop_at_them():
    assert curve_epochs(8) == [2, 4, 6, 8] and curve_epochs(2) == [1, 2] and curve_epochs(3) == [1, 2, 3]
    pts = curve_epochs(8)
    assert [next_stop(e, 8, pts) for e in (0, 2, 5, 7)] == [2, 4, 6, 8]
    assert next_stop(0, 8) == 8  # no curve: one piece
    assert next_stop(2, 8, pts, limit=3) == 3  # the session's epoch limit comes first
    assert next_stop(3, 8, pts, limit=3) is None  # nothing left within the limit
    assert next_stop(8, 8, pts) is None


def test_training_wall_counts_only_the_stages_of_the_current_run(tmp_path):
    """A policy's run removed and trained again: the study log keeps both runs' stages; the
    report's training wall is the stages that ended after the current run's train.log began."""
    import calendar
    import time

    from forcediff.study.resume import run_started_s, training_wall_s

    stages = [{"stage": "train:wrench_tactile", "wall_s": 4925.2, "when": "2026-12-18 18:15"},
              {"stage": "train:baseline", "wall_s": 1058.1, "when": "2026-12-18 19:08"},
              {"stage": "train:wrench_tactile", "wall_s": 5157.0, "when": "2026-12-19 23:01"},
              {"stage": "train:wrench_tactile", "wall_s": 700.0, "when": "2026-12-20 00:31"}]
    began = calendar.timegm(time.strptime("2026-12-19 23:34:07", "%Y-%m-%d %H:%M:%S"))   # UTC
    start = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(began))    # logging's local time
    (tmp_path / "train.log").write_text(f"[{start},513][forcediff.train][INFO] - ablation ...\n")
    started = run_started_s(tmp_path)
    assert training_wall_s(stages, "wrench_tactile", started) == 700.0
    assert training_wall_s(stages, "wrench_tactile", None) == 4925.2 + 5157.0 + 700.0
    assert training_wall_s(stages, "baseline", started) == 0.0
    assert run_started_s(tmp_path / "missing") is None


def test_a_runs_wall_is_what_train_recorded_else_never_less_than_its_logged_epochs(study, tmp_path):
    """A run trained in pieces whose first piece was killed (its stage never recorded): its
    train.log still times those epochs, and the report's wall counts them."""
    from forcediff.study.resume import logged_epoch_seconds

    assert logged_epoch_seconds(tmp_path) is None
    head = "[forcediff.train][INFO] - "
    (tmp_path / "train.log").write_text(
        f"[2026-12-20 06:00:49,419]{head}epoch=1 train_loss=0.17 epoch_time_s=563.84 val_loss=0.07\n"
        f"[2026-12-20 06:09:21,892]{head}epoch=2 train_loss=0.089 lr=9e-05 epoch_time_s=497.5\n"
        f"[2026-12-20 06:57:35,939]{head}resumed from latest.pt at epoch 1 (step 200)\n"
        f"[2026-12-20 07:07:07,855]{head}epoch=2 train_loss=0.04 lr=1.6e-05 epoch_time_s=500.0\n"
    )
    assert logged_epoch_seconds(tmp_path) == 563.84 + 500.0  # epoch 2's rerun replaces the lost one
    facts = {"training_wall_s": None, "logged_epoch_s": 1063.84}
    assert study.run_wall_s(facts, 520.0) == 1063.84  # the killed piece's epochs count
    assert study.run_wall_s(facts, 1500.0) == 1500.0  # stages (with start-up) when larger
    assert study.run_wall_s({"training_wall_s": 1234.5, "logged_epoch_s": 1063.84}, 99.0) == 1234.5
    assert study.run_wall_s({}, 99.0) == 99.0


def test_train_status_reads_new_partial_and_done_runs(tmp_path):
    assert train_status(tmp_path / "none", 8) == TrainStatus("new", 0, 8)
    fake_run(tmp_path / "half", epoch=3)
    assert train_status(tmp_path / "half", 8) == TrainStatus("partial", 3, 8, 15)
    fake_run(tmp_path / "nosummary", epoch=8, summary=False)  # killed before summary.json
    assert train_status(tmp_path / "nosummary", 8).state == "partial"
    fake_run(tmp_path / "done", epoch=8)
    assert train_status(tmp_path / "done", 8).done


def test_partial_run_continues_with_resume_and_its_run_dir(tmp_path):
    rd = tmp_path / "train" / "wrench"
    fake_run(rd, epoch=3)
    st = train_status(rd, 8)
    cmd = train_command("python", "wrench", "desk", tmp_path / "d.zarr", rd, st, 4, ["seed=1"])
    assert cmd == [
        "python",
        "train.py",
        "+ablation=wrench",
        "scale=desk",
        f"task.dataset_path={tmp_path / 'd.zarr'}",
        f"run_dir={rd}",
        "resume=true",
        "training.stop_after_epoch=4",
        "seed=1",
    ]
    fresh = train_command(
        "python", "wrench", "desk", tmp_path / "d.zarr", rd, TrainStatus("new", 0, 8), 8, []
    )
    assert "resume=true" not in fresh and not any("stop_after_epoch" in a for a in fresh)


TASK = {"env": ENV, "agent": {"_target_": "forcediff.operator.agent.OperatorAgent"}}


def _write(recs, job, out, offset=0):
    """Write records as the evaluation driver does for ``job`` (its meta and step limit)."""
    for r in recs:
        r.index += offset
        r.meta.update({**job.meta, "max_steps": None})
        write_record(out, r)


def _study_folder(study, tmp_path):
    """A desk working folder: every policy trained, every scene of every policy (and the expert)
    recorded by the evaluation of its final checkpoint, and the learning curve's final point."""
    from forcediff.workspace.evaluate import checkpoint_jobs

    opts, _, _ = study.parse_args(
        ["scale=desk", f"out={tmp_path / 'out'}", f"results={tmp_path / 'res'}", "n_scenes=3", "ship=false"]
    )
    for a in study.ABLATIONS:
        fake_run(study.run_dir(opts, a), epoch=8)
    for i, job in enumerate(study.evaluation_jobs(opts, TASK, 8, [])):
        _write(synthetic_records(job.name, n=3, n_steps=30, seed=i), job, job.out)
    ck = study.run_dir(opts, "wrench_tactile") / "checkpoints" / "latest.pt"
    curve = study.curve_dir(opts, 8)
    job = checkpoint_jobs([str(ck)], curve, names=["wrench_tactile"])[0]
    _write(synthetic_records("wrench_tactile", n=10, n_steps=20, seed=8), job, curve, offset=40)
    return opts


def test_study_skips_finished_training_and_recorded_episodes(study, tmp_path):
    opts = _study_folder(study, tmp_path)
    log = study.Log(opts["out"])
    for a in study.ABLATIONS:  # finished (and its curve point recorded): no train.py, no evaluation
        assert study.train_policy(opts, a, tmp_path / "d.zarr", 8, ENV, log, [], []) is True
    study.evaluate_all(opts, TASK, 8, log, [])  # every scene recorded: nothing evaluated
    assert log.stages == [] and not [c for c in log.commands if not c.startswith("#")]


def test_missing_scenes_are_evaluated_and_half_trained_policies_wait(study, tmp_path):
    from forcediff.workspace.evaluate import recorded_scenes

    opts = _study_folder(study, tmp_path)
    jobs = {j.name: j for j in study.evaluation_jobs(opts, TASK, 8, [])}
    assert set(jobs) == {*study.ABLATIONS, "operator", "oracle"}   # the demonstrator and the oracle
    assert recorded_scenes(jobs["baseline"], range(3)) == [0, 1, 2]
    assert recorded_scenes(jobs["baseline"], range(4)) == [0, 1, 2]  # scene 3 still to do
    (jobs["wrench"].out / "episodes" / "episode_0001.npz").unlink()  # a killed evaluation
    assert recorded_scenes(jobs["wrench"], range(3)) == [0, 2]
    # a demonstrator with other settings is a different evaluation: its scenes are not recorded
    other = {**TASK, "agent": {**TASK["agent"], "home_dwell_s": 1.6, "home_lift_m": 0.015}}
    moved = [j for j in study.evaluation_jobs(opts, other, 8, []) if j.name == "operator"]
    assert recorded_scenes(jobs["operator"], range(3)) == [0, 1, 2]
    assert recorded_scenes(moved[0], range(3)) == []
    fake_run(study.run_dir(opts, "tactile"), epoch=5)  # half-trained: not evaluated
    assert "tactile" not in {j.name for j in study.evaluation_jobs(opts, TASK, 8, [])}
    sel = study.parse_args(["scale=desk", "only=evaluate:oracle"])[0]["selection"]
    assert [j.name for j in study.evaluation_jobs({**opts, "selection": sel}, TASK, 8, [])] == ["oracle"]


def test_study_refuses_policies_trained_on_another_env(study, tmp_path):
    opts = _study_folder(study, tmp_path)
    task = {**TASK, "env": {**ENV, "n_obstacles": [25, 28]}}
    with pytest.raises(SystemExit, match="trained on task.env"):
        study.evaluation_jobs(opts, task, 8, [])


def test_report_writes_every_file_from_synthetic_records(tmp_path):
    records = {
        a: synthetic_records(a, n=6, p_success=0.2 * i, n_steps=40, seed=i)
        for i, a in enumerate(("baseline", "wrench", "tactile", "wrench_tactile", "operator", "oracle"))
    }
    buf = make_synthetic_buffer(tmp_path / "demos.zarr", 4, (20, 30))
    traces = demonstration_traces(buf, range(4))
    buf.close()
    curve = [
        curve_row(e, 100 * e, summarize(synthetic_records("wrench_tactile", n=4, seed=e)), "40..43")
        for e in (2, 4, 6, 8)
    ]
    res = StudyResults(
        scale="desk",
        command="python experiments/ablation_study.py scale=desk",
        scenes=list(range(6)),
        records=records,
        curve_rows=curve,
        demo_traces=traces,
        demo_stats=demonstration_stats(traces),
        training={
            "wrench": {"epoch": 8, "num_epochs": 8, "global_step": 3200, "step_time_s": 1.1, "state": "done"}
        },
        stages=[{"stage": "train:wrench", "wall_s": 12.0, "rc": 0}],
        commands=["python train.py x"],
        references=("operator", "oracle"),
        demonstrator="operator",
    )
    md = write_study_report(tmp_path / "res", res).read_text()
    out = tmp_path / "res"
    summaries = json.loads((out / "summaries.json").read_text())
    assert list(summaries) == ["baseline", "wrench", "tactile", "wrench_tactile", "operator", "oracle"]
    for name, s in summaries.items():  # the fields of eval.py's summary.json, same numbers
        assert all(k in s for k in SUMMARY_FIELDS)
        assert s["success"] == sum(r.outcome == "success" for r in records[name]) and s["n"] == 6
    with (out / "table.csv").open() as f:
        assert [r["policy"] for r in csv.DictReader(f)] == list(summaries)
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 36 and {r["policy"] for r in rows} == set(summaries)
    assert [r["step"] for r in read_curve(out / "learning_curve.csv")] == [200, 400, 600, 800]
    assert json.loads((out / "demonstrations.json").read_text())["n_episodes"] == 4
    for fig in ("outcomes", "heatmaps", "demonstrations_heatmap", "learning_curve"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 0
    for paper in ("412", "17 (0.4 per episode)", "72", "22"):
        assert paper in md
    assert "| wrench_tactile | 6 |" in md and "What it implies" in md
    assert "`eval_seed` indices 40–99" in md and "`eval_seed` indices 0–99" in md   # operator, oracle notes
    assert "the reference rows `operator`, `oracle`" in md and "## The paper's direction" in md
    assert "| wrench | 8 / 8 | 3200 | 1.10 |" in md and "python train.py x" in md
    wins = sum(r.outcome == "success" for r in records["wrench_tactile"])
    assert f"| wrench_tactile | 6 | – | – | – | – | {wins} |" in md     # synthetic records: no grasp traces


def test_success_times_read_none_one_and_many():
    rows = {"a": {"success": 0, "success_time_mean": None, "success_time_sem": None},
            "b": {"success": 1, "success_time_mean": 52.94, "success_time_sem": None},
            "c": {"success": 35, "success_time_mean": 32.61, "success_time_sem": 2.04}}
    assert success_times(rows) == ("`a` – (no success); `b` 52.9 s (1 success); "
                                   "`c` 32.6 ± 2.0 s (35 successes)")


def test_report_names_what_is_missing(tmp_path):
    recs = {"baseline": synthetic_records("baseline", n=2, n_steps=30)}
    md = write_study_report(tmp_path, StudyResults("desk", "cmd", [0, 1], records=recs)).read_text()
    assert "**Not evaluated yet:** `wrench`, `tactile`, `wrench_tactile`, `expert`." in md
    assert "No point of the learning curve" in md and "not been analysed" in md
    assert list(json.loads((tmp_path / "summaries.json").read_text())) == ["baseline"]


def test_curve_rows_read_the_evaluated_points(study, tmp_path):
    opts, _, _ = study.parse_args(["scale=desk", f"out={tmp_path}"])
    for e in (2, 4):
        d = study.curve_dir(opts, e)
        for r in synthetic_records("wrench_tactile", n=10, n_steps=20, seed=e):
            r.index += 40
            write_record(d, r)
        (d / "point.json").write_text(json.dumps({"epoch": e, "step": 400 * e}))
    rows, missing = study.curve_rows(opts, 8)
    assert [(r["epoch"], r["step"], r["n"]) for r in rows] == [(2, 800, 10), (4, 1600, 10)] and missing == [
        6,
        8,
    ]
    assert rows[0]["scenes"] == "40..49" and np.isfinite(rows[0]["success_ci_hi"])


def test_curve_rows_join_the_pieces_and_the_trainers_own_evaluations(study, tmp_path):
    te = pytest.importorskip("forcediff.workspace.train_eval")  # evaluation during training
    opts, _, _ = study.parse_args(["scale=desk", f"out={tmp_path}"])
    d = study.curve_dir(opts, 2)  # epoch 2 evaluated after a training piece
    for r in synthetic_records("wrench_tactile", n=10, n_steps=20, seed=2):
        r.index += 40
        write_record(d, r)
    (d / "point.json").write_text(json.dumps({"epoch": 2, "step": 800}))
    rd = study.run_dir(opts, "wrench_tactile")  # epoch 4 by the trainer (training.eval_every)
    for r in synthetic_records("wrench_tactile", n=10, n_steps=20, seed=4):
        r.index += 40
        write_record(te.epoch_dir(rd, 4), r)
    with (rd / te.EVAL_CSV).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(te.CSV_COLUMNS))
        w.writeheader()
        w.writerow({"epoch": 4, "step": 1600, "n": 10})
    rows, missing = study.curve_rows(opts, 8)
    assert [(r["epoch"], r["step"]) for r in rows] == [(2, 800), (4, 1600)] and missing == [6, 8]
    assert study.curve_overrides(opts, 8)[:3] == [
        "training.eval_every=2", "training.eval_scenes.first_scene=40", "training.eval_scenes.n_scenes=10"]


def _archived_study(study, tmp_path):
    """A finished desk working folder whose runs carry the study's own resolved config, its
    archive saved into the results folder, and a second, empty working folder (another machine)."""
    import yaml

    opts = _study_folder(study, tmp_path)
    (study.curve_dir(opts, 8) / "point.json").write_text(json.dumps({"epoch": 8, "step": 40}))
    cfg = study.study_config(opts)
    for a in study.ABLATIONS:
        (study.run_dir(opts, a) / "config.yaml").write_text(yaml.safe_dump({**cfg, "run_dir": "elsewhere"}))
    study.save_archive(opts, 8, study.Log(opts["out"]))
    fresh, _, _ = study.parse_args(
        ["scale=desk", f"out={tmp_path / 'fresh'}", f"results={tmp_path / 'res'}", "n_scenes=3", "ship=false"]
    )
    return opts, fresh


def test_archive_keeps_records_and_finished_runs_but_no_checkpoints(study, tmp_path):
    from forcediff.study import archive as study_archive

    opts, _ = _archived_study(study, tmp_path)
    arc = tmp_path / "res" / "archive"
    for a in study.ABLATIONS:
        assert all((arc / "train" / a / f).is_file() for f in ("summary.json", "config.yaml"))
        assert sorted(p.name for p in (arc / "eval" / a / "episodes").iterdir()) == [
            f"episode_{i:04d}.npz" for i in range(3)]
    assert len(list((arc / "curve" / "epoch_0008" / "episodes").glob("*.npz"))) == 10
    assert not list(arc.rglob("*.pt")) and not list(arc.rglob("*.mp4"))
    for f in arc.rglob("*.npz"):   # byte-identical copies
        assert f.read_bytes() == (opts["out"] / f.relative_to(arc)).read_bytes()
    assert study_archive.save(opts["out"], tmp_path / "res", list(study.ABLATIONS)) == 0  # nothing changed
    # a half-trained run is not archived (its summary is not final), its records are
    fake_run(study.run_dir(opts, "wrench"), epoch=5)
    (arc / "train" / "wrench" / "summary.json").unlink()
    study.save_archive(opts, 8, study.Log(opts["out"]))
    assert not (arc / "train" / "wrench" / "summary.json").exists()
    assert (arc / "train" / "baseline" / "summary.json").is_file()
    assert len(list((arc / "eval" / "wrench" / "episodes").glob("*.npz"))) == 3


def test_study_goes_on_from_the_archive_on_a_fresh_machine(study, tmp_path):
    from forcediff.workspace.evaluate import recorded_scenes

    _, fresh = _archived_study(study, tmp_path)
    n = study.restore_archive(fresh)
    assert n > 0 and study.restore_archive(fresh) == 0   # a second restore copies nothing
    log = study.Log(fresh["out"])
    stages, commands = list(log.stages), list(log.commands)   # the earlier sessions' log, restored
    for a in study.ABLATIONS:
        st = train_status(study.run_dir(fresh, a), 8)
        assert st.archived and st.done and st.global_step == 40
        assert study.train_policy(fresh, a, tmp_path / "d.zarr", 8, ENV, log, [], []) is True
    task = {**TASK, "env": study.study_config(fresh)["task"]["env"]}
    jobs = study.evaluation_jobs(fresh, task, 8, [])
    assert [j.name for j in jobs] == ["operator", "oracle"]
    assert all(recorded_scenes(j, range(3)) == [0, 1, 2] for j in jobs)
    study.evaluate_all(fresh, task, 8, log, [])
    assert (log.stages, log.commands) == (stages, commands)   # nothing trained or evaluated
    rows, missing = study.curve_rows(fresh, 8)
    assert [r["epoch"] for r in rows] == [8] and rows[0]["n"] == 10
    # an archived policy whose evaluation lacks a scene cannot be evaluated without its checkpoint
    (fresh["out"] / "eval" / "tactile" / "episodes" / "episode_0002.npz").unlink()
    with pytest.raises(SystemExit, match="earlier session"):
        study.evaluation_jobs(fresh, task, 8, [])


def test_archived_runs_of_other_settings_are_refused(study, tmp_path):
    import yaml

    _, fresh = _archived_study(study, tmp_path)
    study.restore_archive(fresh)
    rd = study.run_dir(fresh, "baseline")
    cfg = yaml.safe_load((rd / "config.yaml").read_text())
    cfg["policy"]["down_dims"] = [64, 128, 256]
    cfg["training"]["stop_after_epoch"] = 2           # a session limit: allowed to differ
    (rd / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(SystemExit, match=r"policy\.down_dims"):
        study.train_policy(fresh, "baseline", tmp_path / "d.zarr", 8, ENV, study.Log(fresh["out"]), [], [])


def test_desk_study_ships_wrench_tactile_as_int8_and_evaluates_that_export(study, tmp_path):
    import torch
    from test_export import MODS, Net

    import forcediff
    from forcediff.workspace.export import policy_source

    opts, _, _ = study.parse_args(["scale=desk", f"out={tmp_path / 'out'}", f"results={tmp_path / 'res'}"])
    assert opts["ship"] and not study.parse_args(["scale=smoke"])[0]["ship"]
    rd = study.run_dir(opts, "wrench_tactile")
    fake_run(rd, epoch=8)
    p, ema = Net(MODS), Net(MODS)
    with torch.no_grad():
        ema.a.weight.add_(0.5)
    ck = save_checkpoint({"config_yaml": f"policy:\n  _target_: {Net.__module__}.Net\n"
                                         "  modalities: {wrench: false, tactile: true}\n"
                                         f"task:\n  env: {json.dumps(ENV)}\n",
                          "modalities": MODS, "model": p.state_dict(), "ema_model": ema.state_dict(),
                          "shapes": {}, "progress": {"epoch": 8, "global_step": 40, "best_val_loss": 0.1}},
                         rd / "checkpoints" / "latest.pt")
    st = train_status(rd, 8)
    ship = study.shipped_policy(opts, rd, st)
    assert ship == tmp_path / "res" / "wrench_tactile"
    cfg = json.loads((ship / "config.json").read_text())
    assert cfg["dtype"] == "int8" and cfg["source"]["checkpoint_id"] == policy_source(ck).content_id
    assert cfg["env"] == ENV and cfg["weights"] == "ema"
    stamp = (ship / "model.safetensors").stat().st_mtime_ns
    assert study.shipped_policy(opts, rd, st) == ship                    # the same checkpoint: kept
    assert (ship / "model.safetensors").stat().st_mtime_ns == stamp
    w = forcediff.load_policy(ship).a.weight
    assert torch.allclose(w, ema.a.weight, atol=ema.a.weight.abs().max().item() / 127)
    jobs = {j.name: j for j in study.evaluation_jobs(opts, TASK, 8, [])}
    assert jobs["wrench_tactile"].agent["checkpoint"] == str(ship)     # the report measures the export
