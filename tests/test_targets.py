"""Configs read from checkpoints and exports build only registered targets, without Hydra: every
way a stored config could reach other code is refused naming the key, and nothing runs."""

from __future__ import annotations

import pytest
import torch
import yaml
from torch import nn

import forcediff
from forcediff.model.export import read_export, save_policy, write_export
from forcediff.stored.targets import (
    BUILTIN_TARGETS,
    StoredSpec,
    TargetError,
    build_stored,
    register_target,
    resolve_target,
)
from forcediff.workspace.checkpoint import CheckpointError, load_policy, save_checkpoint
from forcediff.workspace.config import ConfigError, check_targets
from forcediff.workspace.evaluate import evaluation_env

MODS = {"wrench": True, "tactile": False}


@register_target
class Part(nn.Module):
    """A registered sub-block, for nesting."""

    def __init__(self, size: int = 2):
        super().__init__()
        self.size = size


@register_target(name="tests.TinyPolicy")
class TinyPolicy(nn.Module):
    """A researcher's own policy class, registered under an explicit name."""

    def __init__(self, modalities, width: int = 3, parts=()):
        super().__init__()
        self.modalities = dict(modalities)
        self.config = {"modalities": dict(modalities), "width": width}
        self.lin = nn.Linear(2, width)
        self.parts = list(parts)


def _attacks(marker: str) -> dict[str, tuple[dict, str]]:
    """name -> (stored block, the key the error must name). Each would write ``marker`` (or
    run a shell) if it were built the way Hydra builds configs."""
    write = {"fname": marker, "X": [1.0]}
    tiny = {"_target_": "tests.TinyPolicy", "modalities": MODS}
    return {
        "outside the package": ({"_target_": "numpy.savetxt", **write}, "policy._target_"),
        "attribute walk through an imported module": (
            {"_target_": "forcediff.schema.np.savetxt", **write}, "policy._target_"),
        "os through a forcediff module": (
            {"_target_": "forcediff.workspace.checkpoint.os.system", "command": f"touch {marker}"},
            "policy._target_"),
        "registered prefix with a suffix": (
            {"_target_": "forcediff.model.policy.DiffusionPolicy.__init__"}, "policy._target_"),
        "nested in a kwarg": ({**tiny, "width": {"_target_": "numpy.savetxt", **write}},
                              "policy.width._target_"),
        "in a list of dicts": ({**tiny, "parts": [{"_target_": f"{__name__}.Part"},
                                                  {"_target_": "builtins.exec", "source": "1"}]},
                               "policy.parts[1]._target_"),
        "_partial_": ({**tiny, "_partial_": True}, "policy._partial_"),
        "_args_": ({**tiny, "_args_": [marker]}, "policy._args_"),
        "_recursive_ / _convert_": ({**tiny, "_recursive_": False}, "policy._recursive_"),
        "interpolation to a resolver": ({**tiny, "width": "${oc.env:HOME}"}, "policy.width"),
        "interpolation as the target": ({"_target_": "${policy_cls}", "modalities": MODS}, "policy._target_"),
        "a target that is not a string": ({"_target_": ["numpy", "savetxt"]}, "policy._target_"),
    }


def test_stored_blocks_build_only_registered_targets(tmp_path):
    marker = tmp_path / "pwned"
    for name, (block, key) in _attacks(str(marker)).items():
        with pytest.raises(TargetError) as e:
            build_stored(block, "policy", modalities=MODS)
        assert e.value.key == key, name
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            check_targets(block, "policy")     # a training config is refused the same way, at start
    assert not marker.exists()
    # what is registered builds, nested registered blocks included, with plain values untouched
    p = build_stored({"_target_": "tests.TinyPolicy", "modalities": MODS, "width": 5,
                      "parts": [{"_target_": f"{__name__}.Part", "size": 4}, {"plain": "a $ sign"}]})
    assert isinstance(p, TinyPolicy) and p.lin.out_features == 5
    assert isinstance(p.parts[0], Part) and p.parts[0].size == 4 and p.parts[1] == {"plain": "a $ sign"}
    assert all(isinstance(resolve_target(t), type) or callable(resolve_target(t)) for t in BUILTIN_TARGETS)


def test_register_target_names_and_conflicts():
    def factory():
        return 1

    assert forcediff.register_target(factory, name="tests.factory") is factory
    assert build_stored({"_target_": "tests.factory"}) == 1
    with pytest.raises(TargetError, match="already registered"):
        register_target(Part, name="tests.factory")
    with pytest.raises(TargetError, match="not a class or function"):
        register_target(3)


def test_a_checkpoint_with_a_valid_digest_cannot_name_other_code(tmp_path):
    """The digest is no signature: an attacker can write a well-formed checkpoint. Its policy
    block is still built through the registry only."""
    marker = tmp_path / "pwned"
    for _name, (block, key) in _attacks(str(marker)).items():
        path = save_checkpoint({"config_yaml": yaml.safe_dump({"policy": block}), "modalities": MODS,
                                "model": {}, "shapes": {}}, tmp_path / "evil.pt")
        with pytest.raises(CheckpointError, match=rf"evil\.pt: {key.replace('[', '.').replace(']', '.')}"):
            load_policy(path)
    assert not marker.exists()


def test_an_export_with_valid_digests_cannot_name_other_code(tmp_path):
    marker = tmp_path / "pwned"
    d = save_policy(TinyPolicy(MODS), tmp_path / "exp")
    good = read_export(d)
    for _name, (block, key) in _attacks(str(marker)).items():
        write_export(d, {**good.config, "policy": block}, good.state)   # fresh, valid digests
        with pytest.raises(CheckpointError, match=rf"exp: {key.replace('[', '.').replace(']', '.')}"):
            forcediff.load_policy(d)
    assert not marker.exists()


def test_eval_env_stored_in_a_checkpoint_is_checked_a_typed_one_is_free(tmp_path):
    marker = tmp_path / "pwned"
    evil = {"_target_": "forcediff.schema.np.savetxt", "fname": str(marker), "X": [1.0]}
    with pytest.raises(CheckpointError, match=r"a\.pt: task\.env\._target_"):
        evaluation_env(None, [{"checkpoint": "a.pt", "env": evil}])
    spec = evaluation_env(None, [{"checkpoint": "a.pt", "env": {"_target_": "tests.TinyPolicy",
                                                                   "modalities": MODS}}])
    assert isinstance(spec, StoredSpec) and isinstance(spec(), TinyPolicy)
    import pickle

    assert isinstance(pickle.loads(pickle.dumps(spec))(width=2), TinyPolicy)   # ready for spawn workers
    typed = {"_target_": "collections.OrderedDict"}        # the user's own: not restricted
    assert evaluation_env(typed, [{"checkpoint": "a.pt", "env": evil}]) == typed
    assert not marker.exists()


def test_a_registered_policy_round_trips_through_an_export(tmp_path):
    p = TinyPolicy(MODS, width=4)
    q = forcediff.load_policy(forcediff.save_policy(p, tmp_path / "exp"))
    assert isinstance(q, TinyPolicy) and torch.equal(q.lin.weight, p.lin.weight)
