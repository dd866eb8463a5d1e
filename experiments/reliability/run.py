"""Regenerate ``docs/reliability.md``: try every attack / accident case and tabulate the result.

    python experiments/reliability/run.py                     # all classes -> docs/reliability.md
    python experiments/reliability/run.py --only buffer_meta  # cases_buffer_meta.py only, print only

Every ``experiments/reliability/cases_*.py`` module is one class of failure. It exposes

* ``CLASS_NAME``: str, the class's name in the table;
* ``cases()``: a list of ``(name, callable)``; each callable runs one case (an attack or an
  accident) on real components and returns ``"fine"`` (refused cleanly with a clear error, or
  handled correctly) or ``"lost"`` (data lost, or a silently wrong result);
* its module docstring: what the class is and what "refused cleanly" means for it (the doc's
  text for the class).

A case that raises, or returns anything else, counts as *unclean* (an unexpected exception
type or a crash is not a clean refusal). The exit status is 1 when any case is unclean or lost.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
DOC = HERE.parents[1] / "docs" / "reliability.md"
FINE, LOST, UNCLEAN = "fine", "lost", "unclean"


@dataclass
class ClassResult:
    """The outcome of one class's cases. ``verdicts``: case name -> fine / lost / unclean."""

    module: str
    name: str
    doc: str
    verdicts: dict[str, str] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, verdict: str) -> int:
        return sum(v == verdict for v in self.verdicts.values())


def case_modules(folder: Path = HERE, only: list[str] | None = None) -> list[Path]:
    """``cases_*.py`` files in ``folder`` (sorted); ``only`` keeps the named ones
    (``buffer_meta`` or ``cases_buffer_meta``). An unknown name is an error."""
    files = sorted(folder.glob("cases_*.py"))
    if not only:
        return files
    by_name = {f.stem.removeprefix("cases_"): f for f in files}
    picked = []
    for name in only:
        key = name.removeprefix("cases_").removesuffix(".py")
        if key not in by_name:
            raise SystemExit(f"--only {name}: no cases_{key}.py in {folder} "
                             f"(have: {', '.join(sorted(by_name)) or 'none'})")
        picked.append(by_name[key])
    return picked


def load(path: Path):
    """Import one case module by file path, checking its interface."""
    spec = importlib.util.spec_from_file_location(f"reliability_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses (and pickling) look their module up
    spec.loader.exec_module(module)
    for attr in ("CLASS_NAME", "cases"):
        if not hasattr(module, attr):
            raise SystemExit(f"{path}: a case module must define {attr}")
    return module


def run_module(path: Path, verbose: bool = False) -> ClassResult:
    """Run every case of one module; exceptions become ``unclean`` with the error as a note."""
    module = load(path)
    result = ClassResult(path.stem, str(module.CLASS_NAME), inspect.cleandoc(module.__doc__ or ""))
    t0 = time.perf_counter()
    for name, fn in module.cases():
        if name in result.verdicts:
            raise SystemExit(f"{path}: case name {name!r} used twice")
        try:
            verdict = fn()
        except Exception as e:  # noqa: BLE001 - any exception is the finding
            verdict = UNCLEAN
            result.notes[name] = f"{type(e).__name__}: {e}"
            if verbose:
                traceback.print_exc()
        else:
            if verdict not in (FINE, LOST):
                result.notes[name] = f"returned {verdict!r}"
                verdict = UNCLEAN
        result.verdicts[name] = verdict
        if verbose or verdict != FINE:
            print(f"  {result.name} / {name}: {verdict} {result.notes.get(name, '')}", flush=True)
    result.seconds = time.perf_counter() - t0
    return result


def table(results: list[ClassResult]) -> str:
    """The markdown table: class | cases tried | refused cleanly | unclean | data lost."""
    lines = ["| class | cases tried | refused cleanly | unclean | data lost |",
             "| --- | ---: | ---: | ---: | ---: |"]
    for r in results:
        lines.append(f"| {r.name} | {len(r.verdicts)} | {r.count(FINE)} | {r.count(UNCLEAN)} "
                     f"| {r.count(LOST)} |")
    total = [sum(len(r.verdicts) for r in results)] + [
        sum(r.count(v) for r in results) for v in (FINE, UNCLEAN, LOST)]
    lines.append("| **all** | {} | {} | {} | {} |".format(*total))
    return "\n".join(lines)


def render(results: list[ClassResult]) -> str:
    """The whole document: intro, table, then one section per class (text + its cases)."""
    parts = [
        "# Reliability: attacks and accidents tried",
        "",
        "<!-- generated by `python experiments/reliability/run.py`; edit the case modules, "
        "not this file -->",
        "",
        "Each class below is a way that untrusted bytes, a faulty sensor or a mistyped argument "
        "could make forcediff lose data, invent data, run code or keep moving the arm blind. "
        "Every case is run on the real components (MuJoCo, a zarr buffer on disk, a policy, "
        "Hydra). *Refused cleanly*: the library refused with its own error naming what was "
        "wrong, or handled the case correctly; *unclean*: some other exception escaped; "
        "*data lost*: data was lost or a silently wrong result came back. Data lost must be 0.",
        "",
        table(results),
        "",
    ]
    for r in results:
        parts += [f"## {r.name}", "", r.doc or "(no description)", "",
                  f"Cases (`experiments/reliability/{r.module}.py`): "
                  + ", ".join(f"`{n}`" + ("" if v == FINE else f" (**{v}**)")
                              for n, v in r.verdicts.items()) + ".", ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="case modules to run (default all); "
                                              "with --only the doc is not rewritten")
    ap.add_argument("--out", type=Path, default=None, help=f"document to write (default {DOC})")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    results = []
    for path in case_modules(only=args.only):
        print(f"{path.name} ...", flush=True)
        results.append(run_module(path, args.verbose))
        print(f"  {results[-1].seconds:.1f} s", flush=True)
    text = render(results)
    print(table(results))
    out = args.out if args.out is not None else (None if args.only else DOC)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}")
    return int(any(r.count(UNCLEAN) or r.count(LOST) for r in results))


if __name__ == "__main__":
    sys.exit(main())
