"""``OUT/settings.json``: what DAgger's stored stages depend on, written by the first call and
checked by every later one, so a rerun with other settings never reuses rounds made with the
old ones.

Recorded: the base policy (path and content id) and the demonstrations it starts from, the
settings that shape a round (episodes, scenes, step limits, seeds, training steps, evaluation
scenes), the β of each round, and the composed training config every round's training starts
from. A later call may add rounds (``rounds=6`` after 4: the first four β must be the same) and
change how or where it runs (``workers``, ``rollout_workers``, ``device``, ``progress``,
``envs_per_worker``, ``results``, ``study_results``, ``final_evaluation``, and the training
keys a resumed training may change, :data:`forcediff.workspace.resume.MAY_CHANGE_ON_RESUME`);
any other difference is refused with one line naming each key and both values.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from forcediff.dagger.rounds import DaggerError, Settings, _write_json

RECORD = "settings.json"
SHAPING_KEYS: tuple[str, ...] = (
    "base_buffer", "episodes_per_round", "first_scene", "max_steps", "seed", "steps_per_round",
    "lr_warmup_steps", "val_fraction", "eval_first_scene", "eval_n_scenes", "eval_max_steps",
    "final_first_scene", "final_n_scenes",
)
"""The :class:`~forcediff.dagger.rounds.Settings` fields a stored stage's result depends on
(besides the base policy and the β of its round)."""


def current_record(s: Settings, train_cfg: DictConfig) -> dict[str, Any]:
    """What this call's stages depend on, as plain JSON data."""
    from forcediff.workspace.evaluate import checkpoint_info

    return {"base_checkpoint": str(s.base_checkpoint),
            "base_checkpoint_id": checkpoint_info(s.base_checkpoint)["checkpoint_id"],
            **{k: _plain(getattr(s, k)) for k in SHAPING_KEYS},
            "beta": {str(k + 1): b for k, b in enumerate(s.betas)},
            "training": OmegaConf.to_container(train_cfg, resolve=True)}


def _plain(v: Any) -> Any:
    return str(v) if isinstance(v, Path) else v


def differences(stored: dict[str, Any], now: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{key: (stored, now)}`` of the refused differences (dotted keys; ``beta.<round>`` for a
    round both calls have)."""
    from forcediff.workspace.resume import config_changes, may_change

    out = {}
    for k, (a, b) in config_changes({**stored, "beta": {}}, {**now, "beta": {}}).items():
        if k.startswith("training.") and may_change(k.removeprefix("training.")):
            continue
        if k == "base_checkpoint":            # the same content elsewhere is the same base
            continue
        out[k] = (a, b)
    for r in sorted(set(stored["beta"]) & set(now["beta"]), key=int):
        if stored["beta"][r] != now["beta"][r]:
            out[f"beta.{r}"] = (stored["beta"][r], now["beta"][r])
    return out


def check_settings(s: Settings, train_cfg: DictConfig) -> None:
    """Write ``OUT/settings.json`` on the first call; refuse a later call whose settings
    differ (see the module docstring).

    Raises:
        DaggerError: naming every differing key with both values, and the way out.
    """
    from forcediff.workspace.resume import short_value

    path = s.out / RECORD
    now = current_record(s, train_cfg)
    if path.is_file():
        stored = json.loads(path.read_text())
        diff = differences(stored, now)
        if diff:
            shown = "; ".join(f"{k}: {short_value(a)} before, {short_value(b)} now"
                              for k, (a, b) in diff.items())
            raise DaggerError(f"{s.out} holds DAgger rounds made with other settings ({shown}). Pass "
                              "out=<a new folder> to run with these, or the earlier settings to go on")
        now["beta"] = {**stored["beta"], **now["beta"]}
    s.out.mkdir(parents=True, exist_ok=True)
    _write_json(path, now)
