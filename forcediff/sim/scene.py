"""Scene generator (paper §V.A): a 5 x 7 grid on a 38 x 53 cm shelf, one red target in one
of the 3 middle cells of the back row, 25–28 obstacles of 4 kinds in the other cells.

All choices are uniform random and deterministic per seed. Cells are indexed
``(column, row)``: column 0–4 from the left wall (+y) to the right wall, row 0–6 from the
opening (x = 0) to the back wall. Positions are in the cabinet frame (m).

Placement jitter is bounded by the cell's clearance, so no object starts in contact with
another object or a wall: each object keeps at least half the cell's slack (or
``MAX_GAP``) to every cell boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forcediff.sim.objects import OBJECT_KINDS, OBSTACLE_KINDS, TARGET_KINDS, ObjectKind

CABINET_WIDTH: float = 0.38
"""Shelf width along y, m (walls at y = ±CABINET_WIDTH / 2)."""
CABINET_DEPTH: float = 0.53
"""Shelf depth along x, m (opening at x = 0, back wall at x = CABINET_DEPTH)."""
CABINET_HEIGHT: float = 0.32
"""Clear height to the ceiling, m."""
GRID_COLS: int = 5
GRID_ROWS: int = 7
CELL_WIDTH: float = CABINET_WIDTH / GRID_COLS
"""Cell size along y, m (7.6 cm)."""
CELL_DEPTH: float = CABINET_DEPTH / GRID_ROWS
"""Cell size along x, m (≈ 7.57 cm)."""
TARGET_CELLS: tuple[tuple[int, int], ...] = ((1, GRID_ROWS - 1), (2, GRID_ROWS - 1),
                                             (3, GRID_ROWS - 1))
"""The 3 middle cells of the back row, (column, row)."""
N_OBSTACLES_RANGE: tuple[int, int] = (25, 28)
"""Inclusive range of the obstacle count."""
MAX_GAP: float = 0.004
"""Upper bound on the clearance kept to a cell boundary, m (the jitter uses the rest)."""
FLOOR_AREA: float = CABINET_WIDTH * CABINET_DEPTH


def cell_center(col: int, row: int) -> tuple[float, float]:
    """Centre (x, y) of grid cell (col, row) in the cabinet frame, m."""
    if not (0 <= col < GRID_COLS and 0 <= row < GRID_ROWS):
        raise ValueError(f"cell ({col}, {row}) outside the {GRID_COLS} x {GRID_ROWS} grid")
    x = (row + 0.5) * CELL_DEPTH
    y = CABINET_WIDTH / 2 - (col + 0.5) * CELL_WIDTH
    return x, y


@dataclass(frozen=True)
class Placement:
    """One object in a scene.

    Attributes:
        kind: key into :data:`OBJECT_KINDS`.
        cell: (column, row).
        x, y: centre in the cabinet frame, m.
        yaw: rad about +z (0 for boxes, which stay grid-aligned; cans get a random yaw,
            visible only in the texture-free render as nothing).
    """

    kind: str
    cell: tuple[int, int]
    x: float
    y: float
    yaw: float = 0.0

    @property
    def spec(self) -> ObjectKind:
        return OBJECT_KINDS[self.kind]


@dataclass(frozen=True)
class Scene:
    """A sampled scene: the target, the obstacles and the seed that made them."""

    seed: int
    target: Placement
    obstacles: tuple[Placement, ...]
    extras: dict = field(default_factory=dict, compare=False)

    @property
    def objects(self) -> tuple[Placement, ...]:
        """Target first, then obstacles in cell order."""
        return (self.target,) + self.obstacles

    @property
    def occupancy(self) -> float:
        """Footprint area of all objects / shelf floor area."""
        return sum(p.spec.footprint for p in self.objects) / FLOOR_AREA

    def occupied_cells(self) -> set[tuple[int, int]]:
        return {p.cell for p in self.objects}

    def empty_cells(self) -> list[tuple[int, int]]:
        occ = self.occupied_cells()
        return [(c, r) for r in range(GRID_ROWS) for c in range(GRID_COLS) if (c, r) not in occ]


def _jitter(rng: np.random.Generator, kind: ObjectKind) -> tuple[float, float]:
    """Uniform offset (dx, dy) within the cell's clearance for this kind, m."""
    hx, hy, _ = kind.half_extents
    out = []
    for half_cell, h in ((CELL_DEPTH / 2, hx), (CELL_WIDTH / 2, hy)):
        slack = half_cell - h
        if slack <= 0:
            raise ValueError(f"object kind '{kind.name}' does not fit in a grid cell")
        keep = min(0.5 * slack, MAX_GAP)
        out.append(float(rng.uniform(-(slack - keep), slack - keep)))
    return out[0], out[1]


def _place(rng: np.random.Generator, kind_name: str, cell: tuple[int, int]) -> Placement:
    kind = OBJECT_KINDS[kind_name]
    cx, cy = cell_center(*cell)
    dx, dy = _jitter(rng, kind)
    yaw = float(rng.uniform(-np.pi, np.pi)) if kind.shape == "can" else 0.0
    return Placement(kind_name, cell, cx + dx, cy + dy, yaw)


def sample_scene(seed: int, n_obstacles: tuple[int, int] | None = None) -> Scene:
    """The scene of ``seed`` (deterministic): target kind and cell, obstacle count, cells
    and kinds, all uniform random; then a bounded placement jitter per object.

    Args:
        seed: scene seed.
        n_obstacles: inclusive (low, high) range of the obstacle count; default the paper's
            :data:`N_OBSTACLES_RANGE` (25–28). A sparser range is a documented departure for
            quick pipeline runs (the ``smoke`` scale), never for reported results.
    """
    lo, hi = N_OBSTACLES_RANGE if n_obstacles is None else (int(n_obstacles[0]), int(n_obstacles[1]))
    n_cells = GRID_COLS * GRID_ROWS - 1
    if not 0 <= lo <= hi <= n_cells:
        raise ValueError(f"n_obstacles must satisfy 0 <= low <= high <= {n_cells}, got {n_obstacles}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))
    target_kind = TARGET_KINDS[int(rng.integers(len(TARGET_KINDS)))]
    target_cell = TARGET_CELLS[int(rng.integers(len(TARGET_CELLS)))]
    n_obs = int(rng.integers(lo, hi + 1))
    free = [(c, r) for r in range(GRID_ROWS) for c in range(GRID_COLS) if (c, r) != target_cell]
    chosen = rng.choice(len(free), size=n_obs, replace=False)
    cells = sorted((free[i] for i in chosen), key=lambda cr: (cr[1], cr[0]))
    kinds = [OBSTACLE_KINDS[int(k)] for k in rng.integers(len(OBSTACLE_KINDS), size=n_obs)]
    target = _place(rng, target_kind, target_cell)
    obstacles = tuple(_place(rng, k, c) for k, c in zip(kinds, cells))
    return Scene(int(seed), target, obstacles)


def render_schematic(seed: int | Scene, path: str | Path | None = None, ax=None):
    """Draw the scene's schematic (top view, opening at the bottom, like the paper's
    Fig. 4a) — also the sheet a person uses to populate a real shelf.

    Args:
        seed: a scene seed or a :class:`Scene`.
        path: if given, the figure is saved there (.png or .pdf) and closed.
        ax: an existing matplotlib axes to draw into.

    Returns:
        The matplotlib figure.
    """
    import matplotlib

    if ax is None and path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    scene = seed if isinstance(seed, Scene) else sample_scene(seed)
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.2, 5.6))
    else:
        fig = ax.figure
    # Plot coordinates: horizontal = -y (left wall at the left), vertical = x (depth).
    ax.add_patch(Rectangle((-CABINET_WIDTH / 2, 0), CABINET_WIDTH, CABINET_DEPTH,
                           fill=False, lw=2.0, color="k"))
    for c in range(1, GRID_COLS):
        ax.axvline(-CABINET_WIDTH / 2 + c * CELL_WIDTH, color="0.8", lw=0.6, zorder=0)
    for r in range(1, GRID_ROWS):
        ax.axhline(r * CELL_DEPTH, color="0.8", lw=0.6, zorder=0)
    for p in scene.objects:
        k = p.spec
        u, v = -p.y, p.x
        face = k.rgba[:3]
        if k.shape == "can":
            ax.add_patch(Circle((u, v), k.radius, color=face, ec="k", lw=0.6))
        else:
            s = 2 * k.radius
            ax.add_patch(Rectangle((u - s / 2, v - s / 2), s, s, color=face, ec="k", lw=0.6))
    ax.set_xlim(-CABINET_WIDTH / 2 - 0.01, CABINET_WIDTH / 2 + 0.01)
    ax.set_ylim(-0.02, CABINET_DEPTH + 0.01)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"scene {scene.seed}: {len(scene.obstacles)} obstacles, "
                 f"{100 * scene.occupancy:.0f} % occupied", fontsize=8)
    ax.text(0, -0.015, "opening", ha="center", va="center", fontsize=7)
    if path is not None:
        fig.savefig(path, dpi=150, bbox_inches="tight")
        plt.close(fig)
    return fig
