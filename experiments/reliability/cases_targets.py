"""Checkpoint `_target_` registry: a config read from a checkpoint or an export (the policy
block, the training task's env) names objects to build, so a forged file could name any
function (`forcediff.schema.np.savetxt` reaches `numpy.savetxt` through Hydra's attribute walk).
Such configs may only name targets registered in `forcediff.stored.targets` (what the
library writes, plus `forcediff.register_target(cls)`), looked up by exact string and built
without Hydra: no `_partial_` / `_args_` / `_recursive_` / `_convert_`, no `${...}`
interpolations, nested blocks checked the same way; `DiffusionPolicy.from_pretrained` also
refuses a registered target of another class before building it. *Refused cleanly*:
`CheckpointError` naming the file and the key, and the attack's side effect (a file written)
did not happen.
Configs a user types (command line, `conf/`) stay free."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _policy_files import BLOCK, MODS, forge_export, workdir, write_checkpoint, write_export  # noqa: E402

CLASS_NAME = "checkpoint target allow-list"


def _attacks(marker: Path) -> dict[str, dict]:
    w = {"fname": str(marker), "X": [1.0]}
    return {
        "numpy.savetxt": {"_target_": "numpy.savetxt", **w},
        "forcediff.schema.np.savetxt (attribute walk)": {"_target_": "forcediff.schema.np.savetxt", **w},
        "forcediff.workspace.checkpoint.os.system": {"_target_": "forcediff.workspace.checkpoint.os.system",
                                                     "command": f"touch {marker}"},
        "registered name + attribute": {"_target_": "forcediff.model.policy.DiffusionPolicy.__init__"},
        "nested in a kwarg": {**BLOCK, "width": {"_target_": "numpy.savetxt", **w}},
        "in a list of dicts": {**BLOCK, "parts": [{"x": 1}, {"_target_": "builtins.exec", "source": "1"}]},
        "_partial_": {**BLOCK, "_partial_": True},
        "_args_": {**BLOCK, "_args_": [str(marker)]},
        "_recursive_": {**BLOCK, "_recursive_": False},
        "interpolation ${oc.env:HOME}": {**BLOCK, "width": "${oc.env:HOME}"},
        "interpolation as the _target_": {**BLOCK, "_target_": "${policy._target_}"},
    }


def _refused(load, marker: Path, *names: str) -> str:
    from forcediff.workspace.checkpoint import CheckpointError

    try:
        load()
    except CheckpointError as e:
        msg = str(e)
        return "fine" if all(n in msg for n in names) and not marker.exists() else "lost"
    return "lost"


def _forged(d: Path, where: str, **blocks) -> Path:
    """A ``.pt`` checkpoint (``where="checkpoint"``) or an export folder holding the given
    ``policy_block`` / ``env``, with valid digests."""
    if where == "checkpoint":
        return write_checkpoint(d / "evil.pt", **blocks)
    return forge_export(write_export(d / "exp"), **blocks)


def _policy_case(where: str, block_name: str):
    def run() -> str:
        import forcediff

        d = workdir()
        marker = d / "pwned"
        path = _forged(d, where, policy_block=_attacks(marker)[block_name])
        return _refused(lambda: forcediff.load_policy(path), marker, str(path), "policy")
    return run


def _from_pretrained_case(block_name: str | None):
    """``DiffusionPolicy.from_pretrained`` on a forged export (``block_name``), or on an honest
    export of another registered class (None): refused before anything is built."""
    def run() -> str:
        from forcediff.model.policy import DiffusionPolicy

        d = workdir()
        marker = d / "pwned"
        path = write_export(d / "exp")
        if block_name is not None:
            forge_export(path, policy_block=_attacks(marker)[block_name])
        names = (str(path), "policy") if block_name is not None else (str(path), "not a forcediff.model")
        return _refused(lambda: DiffusionPolicy.from_pretrained(path), marker, *names)
    return run


def _eval_env_case(where: str):
    def run() -> str:
        from forcediff.workspace.evaluate import checkpoint_info, evaluation_env

        d = workdir()
        marker = d / "pwned"
        path = _forged(d, where, env=_attacks(marker)["forcediff.schema.np.savetxt (attribute walk)"])
        return _refused(lambda: evaluation_env(None, [checkpoint_info(path)]), marker, str(path), "task.env")
    return run


def _typed_stays_free() -> str:
    from forcediff.workspace.evaluate import evaluation_env

    typed = {"_target_": "collections.OrderedDict", "a": 1}
    return "fine" if evaluation_env(typed, [{"checkpoint": "x.pt", "env": MODS}]) == typed else "lost"


def cases():
    names = list(_attacks(Path("x")))
    return ([(f".pt policy: {n}", _policy_case("checkpoint", n)) for n in names]
            + [(f"export policy: {n}", _policy_case("export", n)) for n in names]
            + [(f"from_pretrained: {n}", _from_pretrained_case(n)) for n in names]
            + [("from_pretrained: a registered policy of another class", _from_pretrained_case(None))]
            + [("eval.py env stored in a .pt", _eval_env_case("checkpoint")),
               ("eval.py env stored in an export", _eval_env_case("export")),
               ("a typed env stays free", _typed_stays_free)])
