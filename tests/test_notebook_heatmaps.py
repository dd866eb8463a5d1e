"""notebooks/heatmaps.ipynb executes (nbclient) on small records made here, shows its figures
inline and writes its outputs; the committed copy holds its executed outputs with small PNGs."""

from pathlib import Path

import nbformat
from nbclient import NotebookClient

from forcediff.analysis.records import summarize, write_record, write_summary
from forcediff.analysis.synthetic import synthetic_records

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "heatmaps.ipynb"


def test_heatmaps_notebook_executes_on_small_records(tmp_path, monkeypatch):
    root = tmp_path / "eval"
    for i, (p, sp) in enumerate([("baseline", 0.9), ("wrench_tactile", 0.1)]):
        recs = synthetic_records(p, n=3, stall_prob=sp, n_steps=60, seed=i)
        for r in recs:
            write_record(root / p, r)
        write_summary(root / p, summarize(recs))
    monkeypatch.setenv("FORCEDIFF_EVAL_ROOT", str(root))
    monkeypatch.delenv("MPLBACKEND", raising=False)   # the kernel's own inline backend
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=120, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "baseline" in text and "wrench_tactile" in text and "failed reactions" in text
    for f in ("heatmaps.png", "heatmaps.pdf", "outcomes.png", "outcome_table.md", "outcome_table.csv"):
        assert (root / "figures" / f).stat().st_size > 0, f
    assert "| baseline |" in (root / "figures" / "outcome_table.md").read_text()
    assert len(_inline_pngs(nb)) == 2   # outcomes and heatmaps, shown inline


def _inline_pngs(nb) -> list[str]:
    return [o["data"]["image/png"] for c in nb.cells if c.cell_type == "code"
            for o in c.get("outputs", []) if "image/png" in o.get("data", {})]


def test_committed_notebook_holds_small_executed_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    pngs = _inline_pngs(nb)
    assert len(pngs) == 2 and all(len(p) < 200_000 for p in pngs)   # base64 characters (< 150 KB)
    assert NOTEBOOK.stat().st_size < 300_000
    assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code")
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "records: synthetic records" in text and "/tmp" not in text
    # ... and the notebook says so before anything else: its saved figures are not a result
    assert "saved in this notebook come from synthetic records" in "".join(nb.cells[0].source)
