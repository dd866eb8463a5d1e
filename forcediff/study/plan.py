"""The ablation study's plan: its settings from the command line (``conf/study/ablation.yaml``
composed with the ``KEY=VALUE`` arguments), the folders it works in and the training config
it trains with.

The settings are a plain dict (``opts``) of the composed config's keys, resolved: ``out`` and
``results`` as absolute paths, ``selection`` (a :class:`~forcediff.study.selection.Selection`),
``stop_after_epoch`` (taken out of the train.py overrides) and ``train_overrides``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from forcediff.analysis.study_report import POLICIES
from forcediff.study.config import ABLATION_CONFIG, compose_study, settings, split_arguments
from forcediff.study.resume import CURVE_DIR, TRAIN_DIR
from forcediff.study.selection import Selection, StudyError

CHECKOUT = Path(__file__).resolve().parents[2]
"""The folder above the package: a source checkout's root, or site-packages when installed."""
PACKAGED_ROOT = Path(__file__).resolve().parent / "run_root"
"""``forcediff/study/run_root/``: ``train.py`` and ``eval.py`` for an installed study to run
(links to the checkout's in a source tree, copies in a wheel)."""
ROOT = CHECKOUT if (CHECKOUT / "train.py").is_file() else PACKAGED_ROOT
"""Where the study runs ``python train.py`` and ``python eval.py`` (and, in a checkout, where
``results/`` lies): the checkout, else :data:`PACKAGED_ROOT`."""
ABLATIONS = POLICIES
CURVE_POLICY = "wrench_tactile"
SHIPPED_POLICY = CURVE_POLICY
"""The one trained policy committed with the results (``RESULTS/<name>/``), and evaluated from there."""
SHIP_DTYPE = "int8"
"""Storage of the shipped export: per-channel int8 weights (about a quarter of float32)."""
SCALING_POLICIES: tuple[str, ...] = ("baseline", "wrench_tactile")
"""The policies a data-scaling point (``demos=N``) trains and evaluates."""
SCALING_OFF: tuple[str, ...] = ("expert", "oracle", "curve", "ship")
"""Settings a data-scaling point turns off unless its command line sets them: the reference
rows, the learning curve and the shipped policy belong to the study itself."""
STOP_AFTER_EPOCH = "training.stop_after_epoch"
ABLATION_PROGRAM = "python experiments/ablation_study.py"
"""The study's command in a checkout (as its report names it)."""


def take_stop_after_epoch(train_o: list[str]) -> int | None:
    """Remove ``training.stop_after_epoch=N`` from the train.py overrides ``train_o`` (in
    place) and return N (None without it, or for ``null``): the study combines it with the
    learning curve's pieces."""
    limit = None
    for o in list(train_o):
        if o.startswith(STOP_AFTER_EPOCH + "="):
            train_o.remove(o)
            v = o.split("=", 1)[1]
            try:
                limit = None if v in ("null", "None", "") else int(v)
            except ValueError:
                raise SystemExit(f"train.{STOP_AFTER_EPOCH}={v!r} is not an integer") from None
    return limit


def parse_selection(opts: dict) -> Selection:
    """``opts["only"]`` and ``opts["stop_after"]`` as a Selection (SystemExit naming a bad one)."""
    try:
        return Selection.parse(opts["only"], opts["stop_after"])
    except StudyError as e:
        raise SystemExit(str(e)) from None


def parse_args(argv: list[str], program: str = ABLATION_PROGRAM) -> tuple[dict, list[str], list[str]]:
    """``KEY=VALUE`` arguments -> (settings, train.py overrides, evaluation overrides).

    ``train.training.stop_after_epoch=N`` is taken out of the train overrides into
    ``opts["stop_after_epoch"]`` (the study combines it with the learning-curve pieces).
    Raises SystemExit with one line naming a bad argument."""
    mine, train_o, eval_o = split_arguments(argv, program)
    opts = settings(compose_study(ABLATION_CONFIG, mine))
    opts["stop_after_epoch"] = take_stop_after_epoch(train_o)
    folders = {"out": Path(f"outputs/ablation_{opts['scale']}").resolve(),
               "results": ROOT / "results" / "desk" if opts["scale"] == "desk" else None}
    if opts["demos"] is not None:
        folders = scaling_point(opts, mine, train_o)
    opts["out"] = Path(opts["out"]).resolve() if opts["out"] else folders["out"]
    default_results = folders["results"] or opts["out"]
    opts["results"] = Path(opts["results"]).resolve() if opts["results"] else default_results
    opts["selection"] = parse_selection(opts)
    if opts["demos"] is not None:
        opts["selection"] = replace(opts["selection"], names=frozenset(SCALING_POLICIES))
    opts["train_overrides"] = list(train_o)
    return opts, train_o, eval_o


def shown_path(path: Path) -> str:
    """``path`` relative to the repository when inside it (as a report names it), else as is."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def scaling_folders(scale: str, demos: int, dataset: str | Path) -> dict[str, Path | None]:
    """The folders of the data-scaling point of ``demos`` demonstrations at ``scale``: its
    working folder ``outputs/ablation_<scale>_<N>demos``, its results (at the desk scale
    ``results/desk_<N>demos``, else None: the working folder) and its buffer, the scale's
    ``dataset`` with ``_<N>demos`` added to its folder (``data/x/demos.zarr`` ->
    ``data/x_300demos/demos.zarr``)."""
    tag = f"{demos}demos"
    ds = Path(dataset)
    return {"out": Path(f"outputs/ablation_{scale}_{tag}").resolve(),
            "results": ROOT / "results" / f"desk_{tag}" if scale == "desk" else None,
            "dataset": ds.parent.with_name(f"{ds.parent.name}_{tag}") / ds.name}


def scaling_command(scale: str, demos: int) -> str:
    """The command that runs the data-scaling point of ``demos`` demonstrations."""
    return f"{ABLATION_PROGRAM} scale={scale} demos={demos}"


def scaling_point(opts: dict, mine: list[str], train_o: list[str]) -> dict[str, Path | None]:
    """Settle a data-scaling point's settings in place (``demos=N``): ``task.n_demos=N`` and its
    own buffer (unless ``dataset=`` or ``train.task.dataset_path=`` names one) added to the
    train.py overrides ``train_o``; the reference rows, the learning curve, the shipped policy,
    the earlier study and the scaling rows off unless the command line sets them. Returns its
    folders (:func:`scaling_folders`); SystemExit naming a bad value."""
    n = opts["demos"]
    if n < 1:
        raise SystemExit(f"demos={n}: the number of training demonstrations must be at least 1")
    if any(o.startswith("task.n_demos=") for o in train_o):
        raise SystemExit("demos=N sets the training's task.n_demos: give demos= or train.task.n_demos=, "
                         "not both")
    given = {o.split("=", 1)[0] for o in mine}
    for key in SCALING_OFF:
        if key not in given:
            opts[key] = False
    if "earlier_results" not in given:
        opts["earlier_results"] = None
    if "scaling" not in given:
        opts["scaling"] = []
    base = training_config(opts["scale"], train_o).task.dataset_path
    folders = scaling_folders(opts["scale"], n, base)
    train_o.append(f"task.n_demos={n}")
    if not opts["dataset"] and not any(o.startswith("task.dataset_path=") for o in train_o):
        train_o.append(f"task.dataset_path={folders['dataset']}")
    return folders


def run_dir(opts: dict, ablation: str) -> Path:
    """The fixed run dir of one policy: ``OUT/train/<ablation>/``."""
    return opts["out"] / TRAIN_DIR / ablation


def curve_dir(opts: dict, epoch: int) -> Path:
    """The learning curve's evaluation after ``epoch``: ``OUT/curve/epoch_NNNN/``."""
    return opts["out"] / CURVE_DIR / f"epoch_{epoch:04d}"


def curve_scenes(opts: dict) -> range:
    """Scene indices of the learning curve (``eval_seed`` 40-49 by default: tuning scenes)."""
    return range(opts["curve_first_scene"], opts["curve_first_scene"] + opts["curve_n_scenes"])


def study_scenes(opts: dict) -> range:
    """Scene indices of the study's evaluation: ``first_scene .. first_scene + n_scenes - 1``."""
    return range(opts["first_scene"], opts["first_scene"] + opts["n_scenes"])


def training_config(scale: str, train_o: list[str]):
    """The composed training config (``+ablation=baseline``; the four differ only in masks)."""
    from hydra import compose, initialize_config_dir

    import forcediff.workspace.config  # noqa: F401  (registers the training schema)
    from forcediff.cli import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config", overrides=["+ablation=baseline", f"scale={scale}", *train_o])


def study_config(opts: dict) -> dict:
    """The study's resolved training config (``+ablation=baseline``), for comparing archived runs."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(training_config(opts["scale"], opts["train_overrides"]), resolve=True)


def dataset_path(opts: dict, task: dict) -> Path:
    """The demonstrations: ``dataset=`` when given, else the task's ``dataset_path`` (relative
    to the current directory)."""
    if opts["dataset"]:
        return Path(opts["dataset"]).resolve()
    p = Path(task["dataset_path"])
    return p if p.is_absolute() else (Path.cwd() / p).resolve()
