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


TINY_POLICY = {"down_dims": [16, 32], "crop_size": [64, 64]}
"""The size of the small policies the unit tests build (seconds to construct and run)."""


def tiny_policy(episode: dict, **fields):
    """A wrench + tactile ``DiffusionPolicy`` of :data:`TINY_POLICY`'s size (``fields`` add or
    override settings), its weights drawn after ``torch.manual_seed(0)``, its normaliser fitted
    to ``episode`` (key -> tensor, e.g. a synthetic episode), in eval mode."""
    import torch

    from forcediff.data.normalizer import Normalizer
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    p = DiffusionPolicy({"wrench": True, "tactile": True}, **{**TINY_POLICY, **fields})
    p.set_normalizer(Normalizer().fit({k: v.numpy() for k, v in episode.items()}))
    return p.eval()


def run_at_once(run, commands: list) -> list:
    """``[run(c) for c in commands]`` with every call started at once (a thread each): for
    commands that launch subprocesses, whose start-ups (Python, torch, Hydra) then overlap on a
    machine with two or more cores. Results in the order of ``commands``; the first exception
    raised is re-raised."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(1, len(commands))) as pool:
        return list(pool.map(run, commands))


def write_random_encoders(folder) -> dict:
    """``forcediff-pretrain``-format files of randomly initialised camera and tactile trunks in
    ``folder`` (``camera.safetensors``, ``tactile.safetensors`` + their JSON, no input geometry
    recorded): ``{"camera": path, "tactile": path}``, for configs that start from sim-pretrained
    encoders on a machine that has none."""
    import torch

    from forcediff.model.pretrained import save_encoder
    from forcediff.model.vision import ResNet18Encoder

    torch.manual_seed(0)
    out = {}
    for kind in ("camera", "tactile"):
        out[kind] = Path(folder) / f"{kind}.safetensors"
        save_encoder(out[kind], kind, ResNet18Encoder((58, 58), name=kind).trunk, {"input": {}})
    return out
