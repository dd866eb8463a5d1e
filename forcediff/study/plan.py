"""The ablation study's plan: its settings from the command line (``conf/study/ablation.yaml``
composed with the ``KEY=VALUE`` arguments), the folders it works in and the training config
it trains with.

The settings are a plain dict (``opts``) of the composed config's keys, resolved: ``out`` and
``results`` as absolute paths, ``selection`` (a :class:`~forcediff.study.selection.Selection`),
``stop_after_epoch`` (taken out of the train.py overrides) and ``train_overrides``.
"""

from __future__ import annotations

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
    opts["out"] = Path(opts["out"] or f"outputs/ablation_{opts['scale']}").resolve()
    default_results = ROOT / "results" / "desk" if opts["scale"] == "desk" else opts["out"]
    opts["results"] = Path(opts["results"]).resolve() if opts["results"] else default_results
    opts["selection"] = parse_selection(opts)
    opts["train_overrides"] = list(train_o)
    return opts, train_o, eval_o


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
