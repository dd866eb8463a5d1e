"""Figure output shared by every analysis plot."""

from __future__ import annotations

import os
import sys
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


def pyplot():
    """``matplotlib.pyplot`` for the analysis plots: on the file-only Agg backend in scripts
    and worker processes, but on the backend already in use where one was chosen (a notebook's
    inline backend, ``MPLBACKEND``, or pyplot imported by the caller), so figures show inline."""
    import matplotlib

    chosen = "matplotlib.pyplot" in sys.modules or os.environ.get("MPLBACKEND") or "ipykernel" in sys.modules
    if not chosen:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
