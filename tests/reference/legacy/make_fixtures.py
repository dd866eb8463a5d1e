"""Write the legacy-format fixtures of tests/test_legacy_files.py (run once, at the commit
that still wrote this format): ``python -m tests.reference.legacy.make_fixtures``.

A checkpoint and an export of a policy whose weights are too large to commit (two full
ResNet-18s) are frozen as what the weights do not determine — the exact bytes of the export's
``config.json`` and ``model.safetensors`` header, the checkpoint's plain entries and digest —
plus the actions of the policy read back from each file. The weights are the seeded ones
(``torch.manual_seed(0)``, then the policy block of ``train.py +ablation=wrench_tactile
scale=test``) with the frozen normaliser of ``tests/reference/normalizer.safetensors``, so the
test rebuilds the files byte for byte (it checks the digests) and loads them with today's code.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
OVERRIDES = ["+ablation=wrench_tactile", "scale=test", "task.dataset_path=data/legacy.zarr",
             "run_dir=outputs/legacy"]
"""The training command whose composed config the legacy checkpoint stores."""
WEIGHT_SEED = 0
NOISE_SEED = 1
TENSOR_ENTRIES = ("model", "ema_model", "normalizer")
"""Checkpoint entries rebuilt from the seeded policy (the rest is frozen in ``checkpoint_plain.pt``)."""


def composed_yaml() -> str:
    """The resolved training config as ``train.py`` stores it (``config_yaml``)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import forcediff.workspace.config  # noqa: F401  (registers train_schema)
    from forcediff.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=OVERRIDES)
    return OmegaConf.to_yaml(cfg, resolve=True)


def main() -> None:
    from omegaconf import OmegaConf
    from safetensors.torch import load_file

    import forcediff
    from forcediff.workspace.checkpoint import build_policy, load_checkpoint, payload_digest, save_checkpoint
    from forcediff.workspace.train import shape_metadata
    from tests.reference import cases

    yaml = composed_yaml()
    cfg = OmegaConf.create(yaml)
    mods = dict(cfg.modalities)
    torch.manual_seed(WEIGHT_SEED)
    policy = build_policy(cfg.policy, mods)
    policy.normalizer.load_state_dict(load_file(str(HERE.parent / "normalizer.safetensors")))
    policy.eval()
    obs = cases.observations(load_file(str(HERE.parent / cases.INPUTS_FILE)))
    with tempfile.TemporaryDirectory() as tmp:
        export = forcediff.save_policy(policy, Path(tmp) / "export", env=dict(cfg.task.env),
                                       source={"checkpoint": "outputs/legacy/checkpoints/best.pt",
                                               "epoch": 2, "global_step": 4, "val_loss": 0.5})
        raw = (export / "model.safetensors").read_bytes()
        n = int.from_bytes(raw[:8], "little")
        (HERE / "export_config.json").write_bytes((export / "config.json").read_bytes())
        (HERE / "export_header.json").write_bytes(raw[8:8 + n])
        payload = {"config_yaml": yaml, "modalities": mods, "model": policy.state_dict(),
                   "ema_model": policy.state_dict(), "normalizer": policy.normalizer.state_dict(),
                   "shapes": shape_metadata(policy),
                   "progress": {"epoch": 2, "global_step": 4, "best_val_loss": 0.5},
                   "metrics": {"train_loss": 0.75, "val_loss": 0.5, "lr": 1.0e-4},
                   "forcediff_version": forcediff.__version__, "torch_version": str(torch.__version__)}
        ck = save_checkpoint(payload, Path(tmp) / "latest.pt")
        data = load_checkpoint(ck)
        plain = {k: v for k, v in data.items() if k not in TENSOR_ENTRIES}
        torch.save(plain, HERE / "checkpoint_plain.pt")
        actions = {}
        for kind, path in (("export", export), ("checkpoint", ck)):
            p = forcediff.load_policy(path)
            actions[kind] = p.predict_action(obs, generator=torch.Generator().manual_seed(NOISE_SEED))
        assert torch.equal(actions["export"], actions["checkpoint"])
        from safetensors.torch import save_file

        save_file({"action": actions["export"].contiguous()}, str(HERE / "actions.safetensors"))
        digests = {"model.safetensors": hashlib.sha256(raw).hexdigest(),
                   "checkpoint_payload": payload_digest(data),
                   "state_dict": payload_digest(dict(policy.state_dict())), "platform": cases.platform(),
                   "made_by": "forcediff at commit 85c1435 (before the typed policy config)"}
        (HERE / "digests.json").write_text(json.dumps(digests, indent=2) + "\n")
    print("wrote", sorted(p.name for p in HERE.iterdir()))


if __name__ == "__main__":
    with torch.no_grad():
        torch.set_num_threads(1)
        main()
