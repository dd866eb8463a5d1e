"""Figure output shared by every analysis plot."""

from __future__ import annotations

from pathlib import Path

FIGURE_FORMATS: tuple[str, ...] = (".png", ".pdf")
FIGURE_DPI: int = 150


def save_figure(fig, out_stem, formats: tuple[str, ...] = FIGURE_FORMATS) -> None:
    """Write ``fig`` as ``<out_stem>.png`` and ``<out_stem>.pdf`` (or the given ``formats``;
    parents created); ``out_stem=None`` writes nothing."""
    if out_stem is None:
        return
    out_stem = Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    for ext in formats:
        fig.savefig(out_stem.with_suffix(ext), dpi=FIGURE_DPI)
