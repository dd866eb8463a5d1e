"""Scene generator: the paper's distribution (§V.A), determinism, bounded jitter."""

import itertools

import numpy as np
import pytest

from forcediff.sim.objects import OBJECT_KINDS, OBSTACLE_KINDS, TARGET_KINDS
from forcediff.sim.scene import (
    CABINET_DEPTH,
    CABINET_WIDTH,
    CELL_DEPTH,
    CELL_WIDTH,
    FLOOR_AREA,
    TARGET_CELLS,
    cell_center,
    render_schematic,
    sample_scene,
)

N_SEEDS = 300


@pytest.fixture(scope="module")
def scenes():
    return [sample_scene(s) for s in range(N_SEEDS)]


def test_footprints_are_the_papers():
    paper = {"blue": 34.26, "green": 26.32, "black": 40.97, "yellow": 57.03,
             "red_tea_box": 55.87, "red_large_can": 34.25, "red_small_can": 25.87}
    for name, cm2 in paper.items():
        k = OBJECT_KINDS[name]
        area = np.pi * k.radius ** 2 if k.shape == "can" else (2 * k.radius) ** 2
        assert area * 1e4 == pytest.approx(cm2, rel=1e-9), name
        assert k.height < 0.32
    assert {OBJECT_KINDS[k].shape for k in ("blue", "green")} == {"can"}
    assert OBJECT_KINDS["black"].shape == OBJECT_KINDS["yellow"].shape == "box"


def test_grid_geometry():
    assert CELL_WIDTH == pytest.approx(0.076) and CELL_DEPTH == pytest.approx(0.53 / 7)
    assert cell_center(0, 0) == pytest.approx((CELL_DEPTH / 2, CABINET_WIDTH / 2 - CELL_WIDTH / 2))
    assert cell_center(4, 6)[1] < 0  # column 4 at the right wall (-y)
    with pytest.raises(ValueError, match="outside"):
        cell_center(5, 0)


def test_same_seed_same_scene_and_seeds_differ():
    assert sample_scene(123) == sample_scene(123)
    assert sample_scene(123) != sample_scene(124)


def test_distribution_matches_paper(scenes):
    counts = [len(s.obstacles) for s in scenes]
    assert set(counts) == {25, 26, 27, 28}
    for s in scenes:
        assert s.target.kind in TARGET_KINDS and s.target.cell in TARGET_CELLS
        assert all(p.kind in OBSTACLE_KINDS for p in s.obstacles)
        cells = [p.cell for p in s.objects]
        assert len(set(cells)) == len(cells)  # one object per cell
    # uniform choices: every target kind / cell and obstacle kind shows up with ~equal share
    tk = [s.target.kind for s in scenes]
    for k in TARGET_KINDS:
        assert abs(tk.count(k) / N_SEEDS - 1 / 3) < 0.08
    ok = [p.kind for s in scenes for p in s.obstacles]
    for k in OBSTACLE_KINDS:
        assert abs(ok.count(k) / len(ok) - 0.25) < 0.02
    occ = np.array([s.occupancy for s in scenes])
    # the paper's clutter: mean occupancy ≈ 54 %
    assert 0.44 < occ.min() and occ.max() < 0.70 and 0.52 < occ.mean() < 0.56


def test_occupancy_is_footprint_over_floor():
    s = sample_scene(7)
    total = sum(OBJECT_KINDS[p.kind].footprint for p in s.objects)
    assert s.occupancy == pytest.approx(total / FLOOR_AREA)


def _footprint_gap(a, b) -> float:
    """Lower bound of the distance between two placements' footprints (axis-aligned boxes
    for boxes, circles for cans), m."""
    ka, kb = a.spec, b.spec
    dx, dy = abs(a.x - b.x), abs(a.y - b.y)
    if ka.shape == "can" and kb.shape == "can":
        return np.hypot(dx, dy) - ka.radius - kb.radius
    # separating-axis distance on the grid axes (exact for box-box, conservative otherwise)
    return max(dx - ka.radius - kb.radius, dy - ka.radius - kb.radius)


def test_no_object_starts_touching_another_or_a_wall(scenes):
    min_gap = np.inf
    for s in scenes:
        for p in s.objects:
            r = p.spec.radius
            min_gap = min(min_gap, CABINET_WIDTH / 2 - abs(p.y) - r, CABINET_DEPTH - p.x - r,
                          p.x - r)
        for a, b in itertools.combinations(s.objects, 2):
            if abs(a.cell[0] - b.cell[0]) <= 1 and abs(a.cell[1] - b.cell[1]) <= 1:
                min_gap = min(min_gap, _footprint_gap(a, b))
    assert min_gap > 0


def test_no_initial_contacts_in_mujoco():
    """Independent check with MuJoCo's collision detection: at the initial poses only
    floor contacts exist."""
    import mujoco

    import forcediff.sim  # noqa: F401  (GL backend selection before mujoco use)
    from forcediff.sim.mjcf import build_mjcf

    for seed in range(20):
        m = mujoco.MjModel.from_xml_string(build_mjcf(sample_scene(seed)))
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        floor = m.geom("floor").id
        pairs = [(int(d.contact.geom1[i]), int(d.contact.geom2[i])) for i in range(d.ncon)]
        assert all(floor in p for p in pairs), [(m.geom(a).name, m.geom(b).name) for a, b in pairs
                                                if floor not in (a, b)]


def test_render_schematic_writes_png(tmp_path):
    path = tmp_path / "scene.png"
    render_schematic(3, path)
    assert path.stat().st_size > 1000


def test_sparse_obstacle_range_is_opt_in_and_keeps_the_paper_default():
    from forcediff.sim.scene import N_OBSTACLES_RANGE, sample_scene

    for seed in range(20):
        assert sample_scene(seed) == sample_scene(seed, n_obstacles=N_OBSTACLES_RANGE)
        sparse = sample_scene(seed, n_obstacles=(16, 20))
        assert 16 <= len(sparse.obstacles) <= 20
        paper = sample_scene(seed).target  # same target kind and cell draw
        assert (sparse.target.kind, sparse.target.cell) == (paper.kind, paper.cell)
    with pytest.raises(ValueError, match="n_obstacles"):
        sample_scene(0, n_obstacles=(10, 40))
