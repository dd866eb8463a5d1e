"""The ablation study's ``pretrain`` stage: the encoder weights its training config asks for
(``policy.camera_pretrained=sim`` / ``policy.tactile_pretrained=sim``), built with
``forcediff-pretrain``'s job when a file is missing (resumable: the job keeps its data chunks and
training states under its ``work_dir``), so that one study command also works on a fresh machine.
"""

from __future__ import annotations

from pathlib import Path

from forcediff.study.log import Log, say

SIM = "sim"
ENCODER_KINDS: tuple[str, ...] = ("camera", "tactile")


def wanted_encoders(policy: dict, root: Path) -> dict[str, Path]:
    """{encoder: its weights file} of the encoders the policy config starts from simulated
    pre-training (``<kind>_pretrained == "sim"``); a relative path is relative to ``root`` (where
    the study runs ``train.py``), the default is ``data/encoders/<kind>.safetensors``."""
    from forcediff.model.pretrained import default_path

    out = {}
    for kind in ENCODER_KINDS:
        if policy.get(f"{kind}_pretrained") != SIM:
            continue
        path = Path(policy.get(f"{kind}_pretrained_path") or default_path(kind))
        out[kind] = path if path.is_absolute() else root / path
    return out


def pretrain_config(kinds: list[str], out_dir: Path):
    """``conf/pretrain.yaml`` composed for ``kinds`` into ``out_dir`` (its defaults otherwise)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from forcediff.cli import CONF_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base=None, config_dir=str(CONF_DIR)):
        return compose("pretrain", overrides=[f"encoders=[{','.join(kinds)}]", f"out_dir={out_dir}"])


def pretrain_missing(policy: dict, root: Path, log: Log) -> dict[str, Path]:
    """Build every wanted encoder (:func:`wanted_encoders`) whose file is missing, one timed
    stage each; returns the wanted files. A custom path not named ``<kind>.safetensors`` is
    not built here (SystemExit naming the command that builds it)."""
    from forcediff.pretrain.job import run

    wanted = wanted_encoders(policy, root)
    for kind, path in wanted.items():
        if path.is_file():
            say(f"pretrain: {kind} encoder {path} exists, skipped")
            continue
        if path.name != f"{kind}.safetensors":
            raise SystemExit(f"[ablation] pretrain: {path} is missing and is not named {kind}.safetensors; "
                             f"build it with forcediff-pretrain encoders=[{kind}] out_dir=DIR and rename it")
        c = pretrain_config([kind], path.parent)
        log.timed(f"pretrain:{kind}",
                  f"forcediff-pretrain encoders=[{kind}] out_dir={path.parent} "
                  f"(forcediff.pretrain.job.run; resumable under {c.work_dir})",
                  lambda c=c: run(c, progress=bool(c.progress_bar)))
    return wanted
