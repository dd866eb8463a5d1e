"""The package's dependency rules (docs/architecture.md), read from the source: every
``import`` and ``from ... import`` of every module, lazy ones inside functions included, and
``importlib.import_module("forcediff....")`` with a constant name."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "forcediff"

FORBIDDEN: dict[str, tuple[str, ...]] = {
    "schema": ("*",),
    "hardware": ("sim", "workspace", "analysis", "sessions"),
    "sim": ("workspace", "hardware", "sessions"),
    "model": ("sim", "hardware", "workspace", "sessions"),
    "data": ("model", "sim", "hardware", "workspace", "sessions"),
    "analysis": ("model", "sim", "hardware", "workspace", "sessions"),
    "rollout": ("sim", "hardware", "workspace", "sessions"),
    "workspace": ("hardware", "sessions"),
    "dagger": ("hardware", "sessions"),
    "study": ("hardware", "sessions"),
    "operator": ("sim", "hardware", "workspace", "sessions"),
    "pretrain": ("hardware", "workspace", "sessions"),
}
"""room -> rooms it must not import (``*``: nothing of the package but itself)."""

ALLOWED: dict[str, tuple[str, ...]] = {
    "hardware": ("schema", "tactile", "safety", "task", "handoff"),
    "operator": ("schema", "tactile", "safety", "task"),
    "perturbation": ("schema", "task"),
    "testing": ("data",),
}
"""room -> the only other rooms it may import (a backend: drivers over the shared contract)."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in ``source``, anywhere in the tree.

    ``from forcediff import x`` yields ``forcediff.x`` (a submodule or a name of the root
    package); relative imports are resolved against ``module``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out += [(f"{name}.{a.name}", node.lineno) for a in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, (ast.Attribute, ast.Name))
              and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            out.append((node.args[0].value, node.lineno))
    return [(n, line) for n, line in out if n == "forcediff" or n.startswith("forcediff.")]


def room(module: str) -> str:
    """``forcediff.hardware.flexiv`` -> ``hardware``; ``forcediff.safety.Outcome`` ->
    ``safety``; ``forcediff.__version__`` (a name of the root package) -> ``forcediff``."""
    parts = module.split(".")
    if len(parts) == 1:
        return "forcediff"
    top = PACKAGE / parts[1]
    return parts[1] if top.is_dir() or top.with_suffix(".py").exists() else "forcediff"


@functools.lru_cache(maxsize=1)
def edges() -> list[tuple[str, str, str, int, str]]:
    """(from room, to room, file, line, imported name) for every cross-room import."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        mod = module_name(path)
        for name, line in imported_modules(path.read_text(), mod, path.name == "__init__.py"):
            src, dst = room(mod), room(name)
            if src != dst:
                out.append((src, dst, str(path.relative_to(PACKAGE.parent)), line, name))
    return out


def test_parser_sees_lazy_relative_and_importlib_imports():
    src = ("import forcediff.sim.env\nfrom ..workspace import train\ndef f():\n"
           "    from forcediff import analysis\n    import importlib\n"
           "    importlib.import_module('forcediff.hardware.flexiv')\n")
    got = [n for n, _ in imported_modules(src, "forcediff.model.policy")]
    assert got == ["forcediff.sim.env", "forcediff.workspace.train", "forcediff.analysis",
                   "forcediff.hardware.flexiv"]
    assert [room(n) for n in got] == ["sim", "workspace", "analysis", "hardware"]
    assert room("forcediff.__version__") == "forcediff" and room("forcediff.safety.Outcome") == "safety"


def test_operator_reaches_no_simulator_state():
    """The operator demonstrator decides from observations only: none of its modules imports
    MuJoCo (or any other physics handle), lazily or not."""
    bad = []
    for path in sorted((PACKAGE / "operator").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.name}:{node.lineno} imports {n}" for n in names
                    if n.split(".")[0] in ("mujoco", "gymnasium", "dm_control")]
    assert (PACKAGE / "operator" / "agent.py").exists()
    assert not bad, "\n".join(bad)


def test_operator_reads_no_privileged_state():
    """Nor does it read what the simulator hands every agent besides the observations: no
    function of the operator reads its ``info`` or ``env`` argument (``del env`` aside), and no
    module names the privileged state."""
    bad = []
    for path in sorted((PACKAGE / "operator").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            args = {a.arg for a in fn.args.args + fn.args.kwonlyargs} & {"info", "env"}
            deleted = {id(t) for n in ast.walk(fn) if isinstance(n, ast.Delete) for t in n.targets}
            bad += [f"{path.name}:{n.lineno} {fn.name} reads {n.id}" for n in ast.walk(fn)
                    if isinstance(n, ast.Name) and n.id in args and id(n) not in deleted]
        bad += [f"{path.name}:{n.lineno} names {n.value!r}" for n in ast.walk(tree)
                if isinstance(n, ast.Constant) and n.value in ("privileged", "unwrapped")]
        bad += [f"{path.name}:{n.lineno} reads .{n.attr}" for n in ast.walk(tree)
                if isinstance(n, ast.Attribute) and n.attr in ("privileged", "unwrapped", "data")]
    assert not bad, "\n".join(bad)


def test_expert_phases_use_only_the_public_expert_interface():
    """The scripted expert's phases reach the expert only through the members that the
    ``PhaseExpert`` protocol of ``sim/expert_phases.py`` declares, none of them private."""
    tree = ast.parse((PACKAGE / "sim" / "expert_phases.py").read_text())
    proto = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "PhaseExpert")
    members = {n.target.id for n in proto.body if isinstance(n, ast.AnnAssign)}
    members |= {n.name for n in proto.body if isinstance(n, ast.FunctionDef)}
    assert members and not any(m.startswith("_") for m in members), sorted(members)
    used = {(n.attr, n.lineno) for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "ex"}
    assert {a for a, _ in used} >= {"set_phase", "plan", "begin_reentry"}   # the check sees them
    bad = sorted(f"expert_phases.py:{line} uses ex.{a}" for a, line in used if a not in members)
    assert not bad, "\n".join(bad)


def test_rules_name_existing_rooms():
    rooms = {room(f"forcediff.{p.stem}") for p in PACKAGE.iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").exists()}
    named = set(FORBIDDEN) | set(ALLOWED) | {r for v in ALLOWED.values() for r in v}
    assert named <= rooms, sorted(named - rooms)
    assert {"schema", "hardware", "sim", "model", "data", "analysis", "rollout", "workspace",
            "sessions"} <= rooms


@pytest.mark.parametrize("src", sorted(set(FORBIDDEN) | set(ALLOWED)))
def test_dependency_rules(src):
    bad = []
    for a, b, path, line, name in edges():
        if a != src:
            continue
        forbidden = FORBIDDEN.get(src, ())
        if "*" in forbidden or b in forbidden or (src in ALLOWED and b not in ALLOWED[src]):
            bad.append(f"{path}:{line} imports {name}")
    assert not bad, f"{src} breaks its dependency rule:\n" + "\n".join(bad)


def assert_acyclic(graph: dict[str, set[str]]) -> None:
    """Raise AssertionError naming the first cycle of ``graph`` (node -> nodes it imports)."""
    state: dict[str, int] = {}

    def visit(n, path):
        if state.get(n) == 1:
            raise AssertionError("import cycle: " + " -> ".join(path + [n]))
        if state.get(n) == 2:
            return
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            visit(m, path + [n])
        state[n] = 2

    for n in sorted(graph):
        visit(n, [])


def test_rooms_form_no_cycle():
    """The room graph, the root package included, has no cycle."""
    graph: dict[str, set[str]] = {}
    for a, b, *_ in edges():
        graph.setdefault(a, set()).add(b)
    assert_acyclic(graph)


def module_of(name: str) -> str:
    """The module an imported name lives in: ``forcediff.data.convert.main`` ->
    ``forcediff.data.convert`` (the longest prefix that is a module or package)."""
    parts = name.split(".")
    while len(parts) > 1:
        path = PACKAGE.parent.joinpath(*parts)
        if path.with_suffix(".py").exists() or (path / "__init__.py").exists():
            break
        parts.pop()
    return ".".join(parts)


def test_modules_form_no_cycle():
    """Nor do the modules, inside a room too, the root package included: shared definitions
    sit in a module below the ones that use them."""
    graph: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        mod = module_name(path)
        for name, _ in imported_modules(path.read_text(), mod, path.name == "__init__.py"):
            target = module_of(name)
            if target != mod:
                graph.setdefault(mod, set()).add(target)
    assert_acyclic(graph)


MAX_FUNCTION_LINES = 80
"""Longest function body (lines after its docstring) without a reason in the docstring."""


def test_no_long_function_without_a_reason():
    """A function whose body (after its docstring) is over MAX_FUNCTION_LINES lines says why
    in its docstring ("Long: ...", e.g. one string template)."""
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            doc = ast.get_docstring(node) or ""
            first = node.body[1] if doc and len(node.body) > 1 else node.body[0]
            n = node.end_lineno - first.lineno + 1
            if n > MAX_FUNCTION_LINES and "Long:" not in doc:
                long.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "\n".join(long)


MAX_MODULE_LINES = 600
"""Longest module (lines of the file) in ``forcediff/``."""
MAX_CLASS_LINES = 300
"""Longest class (from its ``class`` line to its last line, docstrings included)."""


def test_no_module_over_max_lines():
    """Every module of ``forcediff/`` has at most MAX_MODULE_LINES lines: a bigger one holds
    several jobs (split it into modules of one job each)."""
    big = [f"{path.relative_to(PACKAGE.parent)} ({n} lines)" for path in package_modules()
           if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not big, "\n".join(big)


def test_no_class_over_max_lines():
    """Every class of ``forcediff/`` spans at most MAX_CLASS_LINES lines."""
    big = []
    for path in package_modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and (n := node.end_lineno - node.lineno + 1) > MAX_CLASS_LINES:
                big.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({n} lines)")
    assert not big, "\n".join(big)


def package_modules() -> list[Path]:
    """The package's own module files: symlinks to scripts shipped with it (``cli/study_root``)
    are not modules of the package."""
    return [p for p in sorted(PACKAGE.rglob("*.py")) if not any(q.is_symlink() for q in (p, *p.parents))]


def test_no_module_imports_the_root_package():
    """The root package only re-exports (``forcediff.load_policy``, ``save_policy``,
    ``register_target``, ``__version__``): no module inside it imports ``forcediff`` itself or a
    name of the root, so the public entry points sit above everything they call."""
    bad = []
    for path in package_modules():
        if path == PACKAGE / "__init__.py":
            continue
        mod = module_name(path)
        for name, line in imported_modules(path.read_text(), mod, path.name == "__init__.py"):
            if module_of(name) == "forcediff":
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


MODEL_MAY_USE: tuple[str, ...] = ("schema", "tactile", "modalities", "data", "adapters", "stored", "version",
                                  "atomic")
"""What ``model`` stands on: the data contract, the data room, the interface adapters, atomic
file writes and the stored-file checks (the policy's own export format lives in ``model``)."""


def test_model_imports_nothing_above_it():
    bad = [f"{path}:{line} imports {name}" for a, b, path, line, name in edges()
           if a == "model" and b not in MODEL_MAY_USE]
    assert not bad, "\n".join(bad)


def test_no_module_of_the_package_imports_the_testing_helpers():
    """``testing`` (forked processes, storage faults, a writer process) serves ``tests/`` and
    ``experiments/reliability/`` only: the library itself never depends on it."""
    bad = [f"{path}:{line} imports {name}" for a, b, path, line, name in edges() if b == "testing"]
    assert not bad, "\n".join(bad)


def test_stored_imports_nothing_of_the_package():
    """``stored`` (target registry, cost limits, digests) sits below every room that reads files."""
    bad = [f"{path}:{line} imports {name}" for a, b, path, line, name in edges() if a == "stored"]
    assert not bad, "\n".join(bad)


EXPERIMENTS = PACKAGE.parent / "experiments"


def experiments_imports(path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """(name, line) of every import in ``path`` of a module of ``experiments/`` (by its file
    name, as a script's own folder on ``sys.path`` would find it, or as ``experiments.x``),
    lazy ones and ``importlib.import_module("x")`` included, in line order."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] if not node.level else [f".{node.module or ''}"]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              == "import_module" and node.args and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]
        else:
            continue
        for name in names:
            top = name.lstrip(".").split(".")[0]
            if top == "experiments" or top in modules or name.startswith("."):
                out.append((name, node.lineno))
    return sorted(out, key=lambda x: x[1])


def experiments_violations(root: Path) -> list[str]:
    """``file:line imports name`` for every import in ``root`` (an ``experiments/`` tree) of
    another of its modules, except a private helper (``_name.py``) of the importer's own folder."""
    files = sorted(root.rglob("*.py"))
    modules = {p.stem: p for p in files}
    assert len(modules) == len(files), "two experiments modules share a file name"
    bad = []
    for path in files:
        for name, line in experiments_imports(path, modules):
            target = modules.get(name.lstrip(".").split(".")[0])
            private = target is not None and target.stem.startswith("_") and target.parent == path.parent
            if not private:
                bad.append(f"{path.relative_to(root.parent)}:{line} imports {name}")
    return bad


def test_no_experiments_module_imports_another():
    """``experiments/`` holds thin entry scripts, benchmarks and reliability cases, each standing
    on the library alone: none imports another module of ``experiments/``, apart from its own
    folder's private helpers (``_name.py``: the reliability cases' shared fixtures, the
    benchmarks' shared inputs)."""
    assert {"ablation_study.py", "beyond_study.py"} <= {p.name for p in EXPERIMENTS.glob("*.py")}
    bad = experiments_violations(EXPERIMENTS)
    assert not bad, "\n".join(bad)


def test_experiments_rule_sees_sibling_package_and_foreign_private_imports(tmp_path):
    """The rule flags a script importing a sibling (as beyond_study once imported
    ablation_study), lazily, through ``experiments.``, through importlib, and another folder's
    private helper; a folder's own private helper passes."""
    root = tmp_path / "experiments"
    for f in ("one.py", "a/_shared.py", "a/case.py", "b/two.py"):
        (root / f).parent.mkdir(parents=True, exist_ok=True)
        (root / f).write_text("")
    (root / "a" / "case.py").write_text("import os\nfrom _shared import x\n")
    (root / "b" / "two.py").write_text("import one\ndef f():\n    from experiments import one\n"
                                        "    import importlib\n    importlib.import_module('one')\n"
                                        "from _shared import x\n")
    assert experiments_violations(root) == [
        "experiments/b/two.py:1 imports one", "experiments/b/two.py:3 imports experiments",
        "experiments/b/two.py:5 imports one", "experiments/b/two.py:6 imports _shared"]
