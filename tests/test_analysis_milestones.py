"""forcediff.analysis.milestones: how far episodes got, from constructed traces."""

from __future__ import annotations

import numpy as np

from forcediff.analysis.milestones import episode_milestones, milestone_counts, milestone_markdown
from forcediff.analysis.records import EpisodeRecord


def record(x, grasp=None, held=None, outcome="timeout", index=0):
    x = np.asarray(x, dtype=np.float32)
    T = len(x)
    tcp = np.stack([x, np.zeros(T), np.full(T, 0.06)], axis=1)
    return EpisodeRecord("p", 1000 + index, index, outcome, 12.0 if outcome == "success" else None, T - 1,
                         np.zeros(T), np.zeros(T), tcp, np.zeros((T - 1, 8)), grasp=grasp, target_held=held)


def test_each_milestone_is_read_from_its_trace():
    x = [-0.12, 0.1, 0.4, 0.2, -0.05, -0.12]
    carried = record(x, grasp=[0, 0, 1, 1, 1, 0], held=[0, 0, 1, 1, 1, 0], index=0)
    inside = record(x, grasp=[0, 0, 1, 1, 0, 0], held=[0, 0, 1, 1, 0, 0], index=1)   # dropped in the shelf
    obstacle = record(x, grasp=[0, 1, 1, 0, 0, 0], held=[0] * 6, index=2)           # sealed something else
    nothing = record(x, grasp=[0] * 6, held=[0] * 6, index=3)
    won = record(x, grasp=[0, 0, 1, 1, 1, 1], held=[0, 0, 1, 1, 1, 1], outcome="success", index=4)
    near = record(x[:-1] + [-0.125], grasp=[0, 0, 1, 1, 1, 1], held=[0, 0, 1, 1, 1, 1], index=5)  # 5 mm off
    past = record(x[:-1] + [-0.155], grasp=[0, 0, 1, 1, 1, 1], held=[0, 0, 1, 1, 1, 1], index=6)  # 3.5 cm out
    assert episode_milestones(carried) == {"sealed": True, "held_target": True, "target_out": True,
                                           "target_home": False, "success": False}
    assert episode_milestones(inside) == {"sealed": True, "held_target": True, "target_out": False,
                                          "target_home": False, "success": False}
    assert episode_milestones(obstacle) == {"sealed": True, "held_target": False, "target_out": False,
                                            "target_home": False, "success": False}
    assert episode_milestones(nothing)["sealed"] is False
    assert episode_milestones(won)["target_home"] and episode_milestones(near)["target_home"]
    assert episode_milestones(past) == {"sealed": True, "held_target": True, "target_out": True,
                                        "target_home": False, "success": False}
    counts = milestone_counts([carried, inside, obstacle, nothing, won])
    assert counts == {"n": 5, "sealed": 4, "held_target": 3, "target_out": 2, "target_home": 1, "success": 1}
    assert "| run | 5 | 4 | 3 | 2 | 1 | 1 |" in milestone_markdown({"run": counts})


def test_records_without_the_traces_say_unknown_not_zero():
    x = [-0.12, 0.2, -0.12]
    real_robot = record(x, grasp=[0, 1, 0], held=None)
    old = record(x)
    assert episode_milestones(real_robot) == {"sealed": True, "held_target": None, "target_out": None,
                                              "target_home": None, "success": False}
    counts = milestone_counts([real_robot, old])
    assert counts == {"n": 2, "sealed": None, "held_target": None, "target_out": None, "target_home": None,
                      "success": 0}
    assert "| old | 2 | – | – | – | – | 0 |" in milestone_markdown({"old": counts})
