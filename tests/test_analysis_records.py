"""Evaluation records round-trip; the summary's counts, times and failed reactions."""

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats as st

from forcediff.analysis.reactions import count_failed_reactions
from forcediff.analysis.records import (
    EpisodeRecord,
    find_evaluations,
    load_evaluations,
    read_record,
    read_records,
    read_summary,
    summarize,
    write_record,
    write_summary,
)
from forcediff.analysis.synthetic import synthetic_records
from forcediff.safety import Outcome


def test_record_round_trip_is_exact(tmp_path):
    recs = synthetic_records("wrench", n=3, seed=1)
    for r in recs:
        write_record(tmp_path, r)
    back = read_records(tmp_path)
    assert [b.index for b in back] == [0, 1, 2]
    for a, b in zip(recs, back):
        assert (a.policy, a.seed, a.outcome, a.success_time, a.n_steps) == \
               (b.policy, b.seed, b.outcome, b.success_time, b.n_steps)
        for k in ("f_net", "f_peak", "tcp_pos", "action"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert not list((tmp_path / "episodes").glob("*.tmp*"))


def test_grasp_and_target_held_traces_round_trip_and_older_records_lack_them(tmp_path):
    old = synthetic_records("wrench", n=2, seed=4)
    T = len(old[0].f_net)
    grasp = np.arange(T) % 3 == 0
    new = dataclasses.replace(old[0], grasp=grasp, target_held=grasp[::-1])
    write_record(tmp_path, new)
    write_record(tmp_path, old[1])            # a record without the optional traces
    back = read_records(tmp_path)
    np.testing.assert_array_equal(back[0].grasp, grasp)
    np.testing.assert_array_equal(back[0].target_held, grasp[::-1])
    assert back[0].grasp.dtype == bool
    assert back[1].grasp is None and back[1].target_held is None
    with pytest.raises(ValueError, match="grasp"):
        dataclasses.replace(new, grasp=grasp[:-1])


def test_summary_counts_times_and_failed_reactions(tmp_path):
    recs = synthetic_records("tactile", n=12, p_success=0.5, p_excessive=0.2, seed=3)
    s = summarize(recs)
    outs = [r.outcome for r in recs]
    assert s["n"] == 12 and s["policy"] == "tactile"
    for o in ("success", "timeout", "excessive_force"):
        assert s[o] == outs.count(o)
    assert s["success"] + s["timeout"] + s["excessive_force"] == 12
    times = [r.success_time for r in recs if r.outcome == "success"]
    assert s["success_time_mean"] == pytest.approx(np.mean(times))
    assert s["success_time_sem"] == pytest.approx(st.sem(times))
    assert s["failed_reactions"] == sum(count_failed_reactions(r.f_net, r.f_peak, r.tcp_pos) for r in recs)
    assert s["failed_reactions"] > 0
    write_summary(tmp_path, s)
    back = read_summary(tmp_path)
    assert back["failed_reactions"] == s["failed_reactions"] and back["seeds"] == s["seeds"]


def test_summary_json_has_null_not_nan_when_nothing_succeeded(tmp_path):
    recs = synthetic_records("baseline", n=2, p_success=0.0, p_excessive=0.0)
    write_summary(tmp_path, summarize(recs))
    raw = json.loads((tmp_path / "summary.json").read_text())   # strict JSON parses
    assert raw["success"] == 0 and raw["success_time_mean"] is None
    assert math.isnan(read_summary(tmp_path)["success_time_mean"])


def test_bad_trace_shape_names_the_key():
    with pytest.raises(ValueError, match="tcp_pos"):
        EpisodeRecord("p", 1, 0, "timeout", None, 4, np.zeros(5), np.zeros(5), np.zeros((5, 2)),
                      np.zeros((4, 8)))
    with pytest.raises(ValueError):
        EpisodeRecord("p", 1, 0, "not_an_outcome", None, 4, np.zeros(5), np.zeros(5), np.zeros((5, 3)),
                      np.zeros((4, 8)))


def test_from_rollout_result_keeps_the_traces():
    T = 10
    res = SimpleNamespace(seed=1_000_003, outcome=Outcome.SUCCESS, success_time=0.9, n_steps=T, sim_time=1.0,
                          wall_time=0.1, limit=None,
                          traces={"f_net": np.arange(T + 1.0), "f_peak": np.zeros(T + 1),
                                  "tcp_pos": np.ones((T + 1, 3)), "action": np.zeros((T, 8))})
    r = EpisodeRecord.from_result(res, "wrench_tactile", 3, meta={"checkpoint": "x.pt"})
    assert (r.outcome, r.success_time, r.seed, r.index) == ("success", 0.9, 1_000_003, 3)
    assert r.meta["checkpoint"] == "x.pt" and r.f_net[-1] == T


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="episodes"):
        read_records(tmp_path)
    bad = tmp_path / "x.npz"
    np.savez(bad, a=np.zeros(1))
    with pytest.raises(ValueError, match="not an evaluation record"):
        read_record(bad)


def test_find_evaluations_single_folder_or_one_per_policy(tmp_path):
    for p in ("baseline", "wrench"):
        for r in synthetic_records(p, n=2):
            write_record(tmp_path / f"run_{p}", r)
    found = find_evaluations(tmp_path)
    assert found == {"baseline": tmp_path / "run_baseline", "wrench": tmp_path / "run_wrench"}
    assert list(find_evaluations(tmp_path / "run_wrench")) == ["wrench"]
    assert [len(v) for v in load_evaluations(tmp_path).values()] == [2, 2]
    with pytest.raises(FileNotFoundError, match="no evaluation records"):
        find_evaluations(tmp_path / "run_wrench" / "episodes")
