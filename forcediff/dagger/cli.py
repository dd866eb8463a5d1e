"""``forcediff-dagger`` / ``python experiments/dagger.py``: DAgger rounds with the operator as
the labeller.

    python experiments/dagger.py scale=desk +ablation=wrench_tactile [rounds=4 beta=[0.5,0.25] ...]

Overrides whose key is one of ``conf/dagger.yaml``'s (``rounds``, ``beta``, ``out``, ...) set
DAgger; every other one composes the training config (``conf/config.yaml``: ``scale=``,
``+ablation=``, ``task.*``, ``training.*``, ...) that every round's training starts from.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from forcediff.cli import CONF_DIR, exit_on_user_error

DAGGER_CONFIG = "dagger"


def compose(config_name: str, overrides: list[str], conf_dir: Path = CONF_DIR) -> DictConfig:
    """``conf_dir/<config_name>.yaml`` composed with ``overrides`` (Hydra's compose API)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from forcediff.workspace.config import register_configs

    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(Path(conf_dir).resolve()), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides))


def split_overrides(argv: list[str], dagger_keys: set[str]) -> tuple[list[str], list[str]]:
    """(DAgger overrides, training overrides): by the first segment of each override's key."""
    mine, train = [], []
    for a in argv:
        key = a.split("=", 1)[0].lstrip("+~").split(".", 1)[0]
        (mine if key in dagger_keys else train).append(a)
    return mine, train


def run(argv: list[str], conf_dir: Path = CONF_DIR, log=print) -> list[dict]:
    """Compose both configs from ``argv`` and run every round (:func:`forcediff.dagger.stages.run_dagger`)."""
    from forcediff.dagger.rounds import settings
    from forcediff.dagger.stages import run_dagger
    from forcediff.modalities import ablation_name

    keys = set(OmegaConf.load(Path(conf_dir) / f"{DAGGER_CONFIG}.yaml").keys())
    mine, train_overrides = split_overrides(argv, keys)
    d = compose(DAGGER_CONFIG, mine, conf_dir)
    train_cfg = compose("config", train_overrides, conf_dir)
    ablation = ablation_name(OmegaConf.to_container(train_cfg.modalities))
    s = settings(d, train_cfg, ablation)
    log(f"DAgger: {s.rounds} rounds of {s.episodes_per_round} episodes, beta {s.betas}, "
        f"{s.steps_per_round} training steps a round, from {s.base_checkpoint}; working folder {s.out}")
    return run_dagger(s, train_cfg, lambda extra: compose("config", train_overrides + extra, conf_dir),
                      ablation, log, command=" ".join(["python experiments/dagger.py", *argv]))


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if {"-h", "--help"} & set(argv):
        settings_file = (CONF_DIR / f"{DAGGER_CONFIG}.yaml").read_text()
        print(__doc__.strip() + "\n\nconf/dagger.yaml:\n\n" + settings_file)
        return
    run(argv)


if __name__ == "__main__":
    main()
