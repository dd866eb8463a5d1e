"""The study beyond the paper (forcediff/study/beyond*.py, run by experiments/beyond_study.py):
arguments, resume (finished training and recorded rows are kept), options eval.py rejects, and
the report on synthetic records; end to end at smoke scale (slow)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_eval_ablation_study import ENV, fake_run

from forcediff.analysis.records import summarize, write_record
from forcediff.analysis.stats import two_proportion_ztest
from forcediff.analysis.synthetic import synthetic_records
from forcediff.study import beyond_report
from forcediff.study.log import Log

ROOT = Path(__file__).resolve().parents[1]
TASK = {"env": ENV, "agent": {"_target_": "forcediff.sim.expert.ScriptedExpert"}}


@pytest.fixture(scope="module")
def beyond():
    from forcediff.study import beyond

    return beyond


def _opts(beyond, tmp_path, *extra):
    return beyond.parse_args(
        [
            "scale=desk",
            f"out={tmp_path / 'out'}",
            f"study_out={tmp_path / 'study'}",
            f"results={tmp_path / 'res'}",
            f"study_results={tmp_path / 'study_res'}",
            "n_scenes=3",
            *extra,
        ]
    )[0]


def _trained(beyond, opts):
    """The study's four policies and the dropout policy, each finished after 8 epochs."""
    for name in ("baseline", "wrench", "tactile", "wrench_tactile", "dropout"):
        fake_run(beyond.trained_run(opts, beyond.Row(name, (), name)), epoch=8)


def _record(beyond, opts, name, n=3, seed=0, p_success=0.5):
    """Records of row ``name`` as its eval.py call leaves them (the meta of its job)."""
    from forcediff.workspace.evaluate import checkpoint_jobs

    ck = beyond.trained_run(opts, beyond.ROWS[name]) / "checkpoints" / "latest.pt"
    job = checkpoint_jobs([str(ck)], opts["out"] / "eval" / beyond.row_dir(name), names=[name])[0]
    recs = synthetic_records(name, n=n, n_steps=30, p_success=p_success, seed=seed)
    for r in recs:
        r.meta.update({**job.meta, "max_steps": None})
        write_record(job.out, r)
    return recs


def test_arguments_defaults_and_passthrough(beyond, tmp_path):
    opts, tr, ev = beyond.parse_args(["scale=desk", "train.training.stop_after_epoch=2", "eval.seed=1"])
    assert (
        opts["results"] == ROOT / "results" / "desk_beyond"
        and opts["study_results"] == ROOT / "results" / "desk"
    )
    assert opts["n_scenes"] == 40 and opts["stop_after_epoch"] == 2 and tr == [] and ev == ["seed=1"]
    assert opts["study_out"].name == "ablation_desk" and opts["out"].name == "beyond_desk"
    row = beyond.ROWS["wrench_tactile+blend"]
    cmd = beyond.eval_command(opts, "wrench_tactile+blend", row, tmp_path / "ck.pt", ev)
    assert "envs_per_worker=8" in cmd and cmd[-2:] == ["execution.handoff=blend", "seed=1"]
    opts = beyond.parse_args(["scale=smoke", "only=evaluate:dropout:tactile"])[0]
    assert opts["envs_per_worker"] == 1
    assert opts["selection"].wants("evaluate", "dropout:tactile") and not opts["selection"].wants(
        "evaluate", "baseline+guard"
    )
    assert opts["results"] == opts["out"] / "results" and opts["study_results"] == opts["study_out"]
    for bad, msg in (
        (["n_scene=3"], "unknown key"),
        (["scale=huge"], "scale"),
        (["only=trian"], "unknown stage"),
    ):
        with pytest.raises(SystemExit, match=msg):
            beyond.parse_args(bad)
    assert list(beyond.ROWS) == [
        "dropout:baseline",
        "dropout:wrench",
        "dropout:tactile",
        "dropout:wrench_tactile",
        "baseline+guard",
        "wrench_tactile+guard",
        "wrench_tactile+ensemble",
        "wrench_tactile+blend",
    ]


def test_resume_keeps_recorded_rows_and_waits_for_untrained_policies(beyond, tmp_path, monkeypatch):
    opts = _opts(beyond, tmp_path)
    monkeypatch.setattr(beyond, "rejected_override", lambda o: None)  # whatever eval.py has today
    plan = beyond.evaluation_plan(opts, TASK, 8, [])
    assert plan["waiting"] == list(beyond.ROWS) and not plan["todo"]  # nothing trained yet
    _trained(beyond, opts)
    _record(beyond, opts, "dropout:tactile")
    _record(beyond, opts, "baseline+guard", n=2)  # one scene still missing
    plan = beyond.evaluation_plan(opts, TASK, 8, ["seed=3"])
    assert plan["done"] == ["dropout:tactile"] and not plan["waiting"]
    todo = dict(plan["todo"])
    assert set(todo) == set(beyond.ROWS) - {"dropout:tactile"}
    cmd = todo["dropout:wrench"]
    assert cmd[1] == "eval.py" and "mask=wrench" in cmd and "resume=true" in cmd and cmd[-1] == "seed=3"
    assert f"checkpoint={opts['out'] / 'train' / 'dropout' / 'checkpoints' / 'latest.pt'}" in cmd
    assert not any(a.startswith("names=") for a in cmd)  # eval.py names it dropout:wrench
    cmd = todo["baseline+guard"]
    assert "guard=on" in cmd and "names=['baseline+guard']" in cmd and "n_scenes=3" in cmd
    assert f"checkpoint={opts['study_out'] / 'train' / 'baseline' / 'checkpoints' / 'latest.pt'}" in cmd
    assert "execution.handoff=blend" in todo["wrench_tactile+blend"]
    fake_run(beyond.trained_run(opts, beyond.ROWS["dropout:wrench"]), epoch=5)  # half-trained again
    assert set(beyond.evaluation_plan(opts, TASK, 8, [])["waiting"]) == {
        f"dropout:{m}" for m in ("baseline", "wrench", "tactile", "wrench_tactile")
    }


def test_options_eval_py_rejects_are_named(beyond, tmp_path):
    assert beyond.rejected_override(["mask=tactile", "seed=2"]) is None
    assert "no_such_option" in beyond.rejected_override(["no_such_option=on"])
    opts = _opts(beyond, tmp_path)
    _trained(beyond, opts)
    plan = beyond.evaluation_plan(opts, TASK, 8, ["no_such_option=on"])
    assert [n for n, _ in plan["rejected"]] == list(beyond.ROWS) and not plan["todo"]


def test_report_on_synthetic_records_against_the_study(beyond, tmp_path):
    opts = _opts(beyond, tmp_path)
    _trained(beyond, opts)
    recs = {
        name: _record(beyond, opts, name, seed=i, p_success=0.2 + 0.1 * i)
        for i, name in enumerate(beyond.ROWS)
        if name != "wrench_tactile+blend"
    }
    study_rows = {
        a: summarize(synthetic_records(a, n=3, n_steps=30, p_success=0.4, seed=20 + i), a)
        for i, a in enumerate(("baseline", "wrench", "tactile", "wrench_tactile"))
    }
    opts["study_results"].mkdir(parents=True)
    (opts["study_results"] / "summaries.json").write_text(json.dumps(study_rows))
    path = beyond.report(opts)
    summaries = json.loads((opts["results"] / "summaries.json").read_text())
    assert list(summaries) == [n for n in beyond.ROWS if n != "wrench_tactile+blend"]
    for name, s in summaries.items():
        want = summarize(recs[name], name)
        assert (s["n"], s["success"], s["excessive_force"], s["seeds"]) == (
            want["n"],
            want["success"],
            want["excessive_force"],
            want["seeds"],
        )
        assert set(study_rows["baseline"]) <= set(s)  # the study's fields
    comps = json.loads((opts["results"] / "comparisons.json").read_text())
    ref = study_rows["tactile"]
    s = summaries["dropout:tactile"]
    t = two_proportion_ztest(s["success"], s["n"], ref["success"], ref["n"])
    assert comps["dropout:tactile"]["reference"] == "tactile"
    assert comps["dropout:tactile"]["success"]["p"] == pytest.approx(t.p, nan_ok=True)
    assert comps["wrench_tactile+ensemble"]["reference"] == "wrench_tactile"
    md = path.read_text()
    assert "| `dropout:tactile` | `mask=tactile` | 3 |" in md and "## The gentleness guard" in md
    assert "too few for a z-test" in md  # 3 scenes can never show a halving
    assert "## Not evaluated yet" in md and "`wrench_tactile+blend`" in md
    assert "## Chunk hand-off" in md and "| `wrench_tactile+ensemble` |" in md
    assert f"(`{opts['study_results']}/summaries.json`)" in md  # outside the repository: as given
    assert "## One model for every sensor set" in md
    s, ref = summaries["dropout:tactile"], study_rows["tactile"]
    pairs = f"{s['success']} / {ref['success']} | {s['excessive_force']} / {ref['excessive_force']}"
    assert f"| `tactile` | {pairs} |" in md
    assert "One training took" not in md  # no training wall recorded in these runs
    (opts["out"] / "train" / "dropout" / "summary.json").write_text(json.dumps({"training_wall_s": 100.0}))
    (opts["study_results"] / "training.json").write_text(
        json.dumps({a: {"wall_time_s": 50.0} for a in ("baseline", "wrench", "tactile", "wrench_tactile")}))
    assert beyond_report.training_walls(opts) == (100.0, 200.0)
    md = beyond.report(opts).read_text()
    assert "One training took 100 s; the study's four dedicated policies took 200 s" in md


def test_handoff_table_puts_each_handoff_row_beside_its_study_row(beyond):
    row = {"chunks": 10, "boundary_jump_mm": 6.14, "within_jump_mm": 7.0, "max_jump_mm": 28.04,
           "failed_reactions": 3}
    guard = dict(row, chunks=99)
    study_row = {"chunks": 4, "boundary_jump_mm": 12.5, "within_jump_mm": None, "max_jump_mm": 43.6,
                 "failed_reactions": 41}
    lines = beyond_report.handoff_table({"baseline+guard": guard, "wrench_tactile+blend": row},
                                 {"wrench_tactile": study_row, "baseline": guard})
    assert lines[2:4] == ["| `wrench_tactile` (study) | 4 | 12.5 | – | 43.6 | 41 |",
                          "| `wrench_tactile+blend` | 10 | 6.1 | 7.0 | 28.0 | 3 |"]
    assert sum(line.startswith("| `") for line in lines) == 2  # a guard row is no hand-off
    assert beyond_report.handoff_table({"baseline+guard": guard}, {"baseline": guard}) == []
    assert beyond_report.shown_path(beyond.ROOT / "results" / "desk") == "results/desk"


@pytest.mark.slow
def test_beyond_study_end_to_end_at_smoke_scale(tmp_path):
    """Smoke: the study's baseline and wrench_tactile (2 steps each) by ablation_study.py, then
    the beyond study: dropout trained, every row evaluated on 1 scene (guard/hand-off rows when
    eval.py has them, else named in the failure), the report against the study's results."""
    from forcediff.data.synthetic import make_synthetic_buffer

    make_synthetic_buffer(tmp_path / "buf.zarr", 3, 30)
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    common = [
        "scale=smoke",
        f"dataset={tmp_path / 'buf.zarr'}",
        "n_scenes=1",
        "max_steps=4",
        "workers=1",
        "n_videos=0",
        "train.task.n_demos=0",
        "train.training.num_epochs=1",
        "train.training.max_steps_per_epoch=2",
        "train.data.batch_size=4",
        "train.policy.crop_size=[32,32]",
        "train.policy.down_dims=[16,32]",
    ]

    def run(script, *args):
        return subprocess.run(
            [sys.executable, str(ROOT / "experiments" / script), *common, *args],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=1800,
        )

    r = run(
        "ablation_study.py",
        f"out={tmp_path / 'study'}",
        "only=train:baseline,train:wrench_tactile,evaluate,report",
        "expert=false",
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    r = run(
        "beyond_study.py",
        f"out={tmp_path / 'out'}",
        f"study_out={tmp_path / 'study'}",
        f"results={tmp_path / 'res'}",
    )
    summaries = json.loads((tmp_path / "res" / "summaries.json").read_text())
    for m in ("baseline", "wrench", "tactile", "wrench_tactile"):
        assert summaries[f"dropout:{m}"]["n"] == 1 and summaries[f"dropout:{m}"]["policy"] == f"dropout:{m}"
    for name in ("baseline+guard", "wrench_tactile+guard", "wrench_tactile+ensemble", "wrench_tactile+blend"):
        assert name in summaries or (r.returncode != 0 and name in r.stderr + r.stdout), name
    comps = json.loads((tmp_path / "res" / "comparisons.json").read_text())
    assert comps["dropout:baseline"]["reference"] == "baseline"
    assert (tmp_path / "res" / "report.md").is_file()
    r2 = run(
        "beyond_study.py",
        f"out={tmp_path / 'out'}",
        f"study_out={tmp_path / 'study'}",
        f"results={tmp_path / 'res'}",
        "only=train,evaluate:dropout:tactile",
    )  # resumed: nothing redone
    assert "has all 1 scenes recorded, skipped" in r2.stdout and "is finished" in r2.stdout


def test_rows_of_the_shipped_policy_evaluate_the_study_s_export(beyond, tmp_path):
    """The study measures its shipped export, so the beyond rows of that policy evaluate the same
    file; an export of another checkpoint is refused; every other row keeps latest.pt."""
    from forcediff.workspace.export import policy_source

    opts = _opts(beyond, tmp_path)
    _trained(beyond, opts)
    wt, base = beyond.ROWS["wrench_tactile+guard"], beyond.ROWS["baseline+guard"]
    rd = beyond.trained_run(opts, wt)
    latest = rd / "checkpoints" / "latest.pt"
    assert beyond.row_checkpoint(opts, wt, rd) == latest  # nothing shipped yet
    ship = opts["study_results"] / "wrench_tactile"
    ship.mkdir(parents=True)
    source = {"source": {"checkpoint_id": policy_source(latest).content_id}}
    (ship / "config.json").write_text(json.dumps(source))
    assert beyond.row_checkpoint(opts, wt, rd) == ship
    assert beyond.row_checkpoint(opts, beyond.ROWS["wrench_tactile+blend"], rd) == ship
    brd = beyond.trained_run(opts, base)
    assert beyond.row_checkpoint(opts, base, brd) == brd / "checkpoints" / "latest.pt"
    drop = beyond.ROWS["dropout:wrench_tactile"]
    drd = beyond.trained_run(opts, drop)
    assert beyond.row_checkpoint(opts, drop, drd) == drd / "checkpoints" / "latest.pt"
    (ship / "config.json").write_text(json.dumps({"source": {"checkpoint_id": "another"}}))
    with pytest.raises(beyond.StudyError, match="exported from another checkpoint"):
        beyond.row_checkpoint(opts, wt, rd)
    latest.unlink()  # an archived run (trained in an earlier session): the export is all there is
    assert beyond.row_checkpoint(opts, wt, rd) == ship


def test_archive_carries_rows_to_a_fresh_machine(beyond, tmp_path, monkeypatch):
    """What a call leaves in RESULTS/archive brings another machine's OUT back: the rows'
    records and the finished dropout run (no checkpoint); a study run kept only in the study's
    archive counts as trained, its complete row as done and its incomplete one as gone."""
    import shutil

    opts = _opts(beyond, tmp_path)
    monkeypatch.setattr(beyond, "rejected_override", lambda o: None)
    _trained(beyond, opts)
    _record(beyond, opts, "dropout:tactile")
    _record(beyond, opts, "baseline+guard")
    _record(beyond, opts, "wrench_tactile+guard", n=2)  # one scene missing
    log = Log(opts["out"])
    log.commands.append("# beyond: a call")
    assert beyond.save_archive(opts, 8, log) > 0
    arch = opts["results"] / "archive"
    assert (arch / "eval" / "dropout_tactile" / "episodes").is_dir()
    assert (arch / "train" / "dropout" / "summary.json").is_file()
    assert not list(arch.rglob("*.pt")) and (arch / "commands.txt").is_file()
    assert beyond.save_archive(opts, 8, log) == 0  # nothing changed since
    # the study's own archive: its runs' summaries and configs, no checkpoints
    for a in ("baseline", "wrench_tactile"):
        rd = beyond.trained_run(opts, beyond.ROWS[f"{a}+guard"])
        dst = opts["study_results"] / "archive" / "train" / a
        dst.mkdir(parents=True)
        for f in ("summary.json", "config.yaml"):
            shutil.copyfile(rd / f, dst / f)
    shutil.rmtree(opts["out"])
    shutil.rmtree(opts["study_out"])  # another machine: no working folders
    assert beyond.restore_archives(opts) > 0
    assert not (opts["out"] / "train" / "dropout" / "checkpoints").exists()
    assert (opts["study_out"] / "train" / "baseline" / "summary.json").is_file()
    plan = beyond.evaluation_plan(opts, TASK, 8, [])
    assert set(plan["done"]) == {"dropout:tactile", "baseline+guard"}
    # the other rows' policies have no weights here (nothing shipped in this test): gone, not redone
    assert set(plan["gone"]) == set(beyond.ROWS) - set(plan["done"])
    assert not plan["todo"] and not plan["waiting"]
    smoke = beyond.parse_args(["scale=smoke", f"out={tmp_path / 'o2'}"])[0]
    assert not beyond.archived_here(smoke)  # its results lie inside OUT: nothing to archive


def test_report_keeps_earlier_rows_without_records(beyond, tmp_path):
    """A row of RESULTS/summaries.json with no records anywhere is kept when it covers the same
    scenes and step limit, named in the report; records replace an earlier entry."""
    from forcediff.task import eval_seed

    opts = _opts(beyond, tmp_path)
    _trained(beyond, opts)
    recs = _record(beyond, opts, "dropout:tactile", p_success=1.0)
    seeds = [eval_seed(i) for i in range(3)]
    earlier = {
        "dropout:tactile": {"n": 3, "success": 0, "seeds": seeds, "max_steps": None},
        "baseline+guard": {**summarize(synthetic_records("g", n=3, n_steps=30, seed=5), "baseline+guard"),
                           "seeds": seeds, "max_steps": None},
        "wrench_tactile+blend": {"n": 2, "seeds": seeds[:2], "max_steps": None},  # other scenes
        "no_such_row": {"seeds": seeds, "max_steps": None},
    }
    opts["results"].mkdir(parents=True)
    (opts["results"] / "summaries.json").write_text(json.dumps(earlier))
    path = beyond.report(opts)
    summaries = json.loads((opts["results"] / "summaries.json").read_text())
    assert list(summaries) == ["dropout:tactile", "baseline+guard"]
    assert summaries["dropout:tactile"]["success"] == summarize(recs, "dropout:tactile")["success"] == 3
    assert summaries["baseline+guard"] == json.loads(json.dumps(earlier["baseline+guard"]))
    md = path.read_text()
    assert "## Kept from an earlier call" in md and "`baseline+guard`: no episode records" in md
    assert "`wrench_tactile+blend`" in md.split("## Not evaluated yet")[1]


def test_rows_of_another_policy_than_the_study_row_are_shown_but_not_compared(beyond, tmp_path):
    """A row whose weights (content id, or the epoch for records without one) differ from its
    study row's, or a dropout policy trained on other demonstrations than the study's, gets no
    z-tests, no guard verdict and no study row beside it; the report says why."""
    from forcediff.study.beyond_pairing import weights_mismatch
    from forcediff.task import eval_seed

    opts = _opts(beyond, tmp_path)
    _trained(beyond, opts)
    for name in ("baseline+guard", "wrench_tactile+ensemble", "dropout:tactile"):
        _record(beyond, opts, name)
    beyond.report(opts)   # no study results yet: the rows' own summaries, with their content ids
    guard_id = json.loads((opts["results"] / "summaries.json").read_text())["baseline+guard"]["checkpoint_id"]
    assert guard_id.startswith("sha256:")
    seeds = [eval_seed(i) for i in range(3)]
    kept_blend = {**summarize(synthetic_records("b", n=3, n_steps=30, seed=7), "wrench_tactile+blend"),
                  "seeds": seeds, "max_steps": None, "epoch": 8}  # recorded before content ids
    summaries = json.loads((opts["results"] / "summaries.json").read_text())
    summaries["wrench_tactile+blend"] = kept_blend
    (opts["results"] / "summaries.json").write_text(json.dumps(summaries))
    study_rows = {
        a: {**summarize(synthetic_records(a, n=3, n_steps=30, p_success=0.4, seed=20 + i), a), "epoch": 12}
        for i, a in enumerate(("baseline", "wrench", "tactile", "wrench_tactile"))
    }
    study_rows["baseline"]["checkpoint_id"] = guard_id          # the same weights: compared
    study_rows["wrench_tactile"]["checkpoint_id"] = "sha256:" + "f" * 64   # retrained since
    opts["study_results"].mkdir(parents=True)
    (opts["study_results"] / "summaries.json").write_text(json.dumps(study_rows))
    for run, data in ((opts["out"] / "train" / "dropout", "desk_oracle"),
                      (opts["study_out"] / "train" / "tactile", "desk_operator")):
        (run / "config.yaml").write_text(json.dumps({"task": {"dataset_path": f"/d/{data}/demos.zarr"}}))

    md = beyond.report(opts).read_text()
    comps = json.loads((opts["results"] / "comparisons.json").read_text())
    assert comps["baseline+guard"]["success"]["n_ref"] == 3
    summaries = json.loads((opts["results"] / "summaries.json").read_text())
    ens_id = summaries["wrench_tactile+ensemble"]["checkpoint_id"]
    assert comps["wrench_tactile+ensemble"] == {
        "reference": "wrench_tactile", "not_compared": f"weights {ens_id[7:15]}, the study's row ffffffff"}
    assert comps["wrench_tactile+blend"]["not_compared"] == (
        "a policy saved after epoch 8, the study's row after epoch 12")
    assert comps["dropout:tactile"]["not_compared"] == (
        "trained on desk_oracle, the study's `tactile` on desk_operator")
    assert "| `wrench_tactile` | (not compared) | – |" in md.split("\n| `wrench_tactile+ensemble` |")[1]
    apart = md.split("## Not compared")[1].split("##")[0]
    assert "- `wrench_tactile+blend`: a policy saved after epoch 8" in apart
    assert "`baseline+guard`" not in apart
    assert "- `baseline+guard`:" in md.split("## The gentleness guard")[1]
    assert "(study)" not in md.split("## Chunk hand-off")[1]       # no hand-off row is paired with it
    dropout_row = [line for line in md.splitlines() if line.startswith("| `tactile` |")][0]
    assert dropout_row.count(" / – |") == 4, dropout_row     # no dedicated policy beside it
    shown = f"scale=desk study_out={tmp_path / 'study'} study_results={tmp_path / 'study_res'}"
    assert f"Command: `python experiments/beyond_study.py {shown}`" in md   # the command that wrote it
    assert beyond_report.command_line(beyond.parse_args(["scale=desk"])[0]) == (
        "python experiments/beyond_study.py scale=desk")
    assert weights_mismatch({"checkpoint_id": "a", "epoch": 1}, {"checkpoint_id": "a", "epoch": 2}) is None
    assert weights_mismatch({}, {"epoch": 12}) is None                 # nothing to tell them apart by
