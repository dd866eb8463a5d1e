import os
import sys
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "disabled")
sys.path.insert(0, str(Path(__file__).parent))


def compose_train_config(overrides: list[str]):
    """The training config (``conf/config.yaml``) composed with ``overrides``, as ``train.py`` would."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import forcediff.workspace.config  # noqa: F401  (registers the typed schemas the defaults name)

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(Path(__file__).parents[1] / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)
