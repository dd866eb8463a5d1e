"""The reliability runner (experiments/reliability/run.py) classifies and tabulates cases."""

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

RUNNER = Path(__file__).resolve().parents[1] / "experiments" / "reliability" / "run.py"


@pytest.fixture(scope="module")
def runner():
    spec = importlib.util.spec_from_file_location("reliability_run", RUNNER)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _write_cases(folder: Path, stem: str, body: str) -> Path:
    path = folder / f"{stem}.py"
    path.write_text(textwrap.dedent(body))
    return path


def test_raising_or_odd_cases_count_as_unclean_and_lost_is_counted(runner, tmp_path):
    _write_cases(tmp_path, "cases_demo", '''
        """Demo class: what it is."""
        CLASS_NAME = "demo faults"

        def cases():
            def boom():
                raise KeyError("deep")
            return [("ok", lambda: "fine"), ("wiped", lambda: "lost"), ("crash", boom),
                     ("odd", lambda: "maybe")]
    ''')
    (path,) = runner.case_modules(tmp_path)
    result = runner.run_module(path)
    assert result.verdicts == {"ok": "fine", "wiped": "lost", "crash": "unclean", "odd": "unclean"}
    assert "KeyError" in result.notes["crash"]
    rows = runner.table([result]).splitlines()
    assert rows[2] == "| demo faults | 4 | 1 | 2 | 1 |"
    doc = runner.render([result])
    assert "## demo faults" in doc and "Demo class: what it is." in doc and "`wiped` (**lost**)" in doc


def test_only_selects_modules_and_unknown_name_is_refused(runner, tmp_path):
    for stem in ("cases_a", "cases_b"):
        _write_cases(tmp_path, stem, 'CLASS_NAME = "x"\ndef cases():\n    return []\n')
    assert [p.stem for p in runner.case_modules(tmp_path, ["b"])] == ["cases_b"]
    with pytest.raises(SystemExit, match="cases_c"):
        runner.case_modules(tmp_path, ["c"])
    _write_cases(tmp_path, "cases_bad", 'CLASS_NAME = "bad"\n')
    with pytest.raises(SystemExit, match="must define cases"):
        runner.run_module(tmp_path / "cases_bad.py")


def test_the_committed_doc_lists_every_case_module(runner):
    """docs/reliability.md is regenerated whenever a case module is added: every module has its
    section, and the table's total counts every case the sections list."""
    doc = runner.DOC.read_text()
    for path in runner.case_modules():
        assert f"(`experiments/reliability/{path.name}`)" in doc, f"{path.name}: rerun {RUNNER.name}"
    listed = sum(line.split("`): ", 1)[1].count("`") // 2 for line in doc.splitlines()
                 if line.startswith("Cases (`"))
    total = next(line for line in doc.splitlines() if line.startswith("| **all** |"))
    assert int(total.split("|")[2]) == listed
