"""Policy adapters: LeRobot's select_action / reset (action queue, own observation history),
Diffusion Policy's predict_action(obs_dict) -> {"action", "action_pred"} and a policy loaded with
from_pretrained (the Hub layout, which is the pickle-free export) give the native
DiffusionPolicy.predict_action actions for the same noise."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import tiny_policy
from torch import nn

import forcediff
from forcediff.adapters import DiffusionPolicyAdapter
from forcediff.data.synthetic import synthetic_episode
from forcediff.model.export import CONFIG_FILE, WEIGHTS_FILE, read_export, write_export
from forcediff.model.policy import DiffusionPolicy
from forcediff.schema import OBS_KEYS, SchemaError
from forcediff.stored.targets import register_target
from forcediff.workspace.checkpoint import CheckpointError

STEPS = 18


@pytest.fixture(scope="module")
def episode():
    return {k: torch.from_numpy(v) for k, v in synthetic_episode(STEPS, seed=5).items()}


@pytest.fixture(scope="module")
def policy(episode):
    return tiny_policy(episode, num_inference_steps=3)


def lerobot_batch(ep, t: int) -> dict[str, torch.Tensor]:
    """Step t as LeRobot hands it over: feature names, batch of 1, image (3, H, W) in [0, 1]."""
    return {"observation.images.camera": ep["camera"][t:t + 1].permute(0, 3, 1, 2).float() / 255.0,
            "observation.state": ep["tcp_pose"][t:t + 1], "observation.wrench": ep["wrench"][t:t + 1],
            "observation.tactile": ep["tactile"][t:t + 1],
            "observation.pressure": ep["pressure"][t:t + 1, 0]}


def history(ep, steps: list[int]) -> dict[str, torch.Tensor]:
    return {k: ep[k][steps][None] for k in OBS_KEYS}


def test_select_action_queues_chunks_and_keeps_its_own_history(policy, episode):
    g = torch.Generator().manual_seed(7)
    policy.reset()
    got = torch.stack([policy.select_action(lerobot_batch(episode, t), generator=g)[0] for t in range(STEPS)])
    # native: a chunk at step 0 from (obs0, obs0), at step 8 from (obs7, obs8), at 16 from (obs15, obs16)
    ref_g = torch.Generator().manual_seed(7)
    ref = torch.cat([policy.predict_action(history(episode, h), generator=ref_g)[0]
                     for h in ([0, 0], [7, 8], [15, 16])])[:STEPS]
    assert got.shape == (STEPS, 8)
    assert torch.equal(got, ref)
    # reset: the queue is dropped and the history restarts from the next observation
    policy.reset()
    g = torch.Generator().manual_seed(3)
    first = policy.select_action(lerobot_batch(episode, 12), generator=g)
    ref = policy.predict_action(history(episode, [12, 12]), generator=torch.Generator().manual_seed(3))
    assert torch.equal(first, ref[:, 0])
    with pytest.raises(SchemaError, match="observation.wrench"):
        batch = lerobot_batch(episode, 0)
        policy.select_action({k: v for k, v in batch.items() if k != "observation.wrench"})


def test_diffusion_policy_adapter_returns_native_actions_and_the_whole_horizon(policy, episode):
    adapter = DiffusionPolicyAdapter(policy)
    obs = {k: torch.stack([episode[k][[3, 4]], episode[k][[9, 10]]]) for k in OBS_KEYS}   # B = 2
    dp_obs = dict(obs, camera=obs["camera"].permute(0, 1, 4, 2, 3).float() / 255.0)  # (B, To, 3, H, W)
    out = adapter.predict_action(dp_obs, generator=torch.Generator().manual_seed(11))
    native = policy.predict_action(obs, generator=torch.Generator().manual_seed(11))
    assert set(out) == {"action", "action_pred"}
    assert out["action_pred"].shape == (2, 16, 8) and out["action"].shape == (2, 8, 8)
    assert torch.equal(out["action"], native)
    assert torch.equal(out["action_pred"][:, 1:9], native)      # action = action_pred[To - 1 : To - 1 + 8]
    with pytest.raises(SchemaError, match="expected a float image"):
        adapter.predict_action(obs)                               # uint8 HWC is forcediff's, not DP's


def test_save_pretrained_is_the_export_and_from_pretrained_gives_the_native_actions(policy, episode,
                                                                                    tmp_path):
    hub = policy.save_pretrained(tmp_path / "hub")
    assert sorted(f.name for f in hub.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    assert read_export(hub).config["policy"]["_target_"] == "forcediff.model.policy.DiffusionPolicy"
    # the same format as forcediff.save_policy: the same config bytes and tensors (the
    # safetensors header's metadata order is not fixed, so the weights file is compared by content)
    exported = forcediff.save_policy(policy, tmp_path / "export")
    assert (hub / CONFIG_FILE).read_bytes() == (exported / CONFIG_FILE).read_bytes()
    assert read_export(hub).content_id == read_export(exported).content_id
    obs = history(episode, [4, 5])
    want = policy.predict_action(obs, generator=torch.Generator().manual_seed(21))
    for path in (hub, exported):
        loaded = DiffusionPolicy.from_pretrained(path)
        assert type(loaded) is DiffusionPolicy and not loaded.training
        assert loaded.modalities == policy.modalities
        assert torch.equal(loaded.predict_action(obs, generator=torch.Generator().manual_seed(21)), want)


BUILT = []


@register_target(name="tests.adapters.OtherPolicy")
class OtherPolicy(nn.Module):
    """A registered policy of another class: from_pretrained on DiffusionPolicy must not build it."""

    def __init__(self, modalities):
        super().__init__()
        BUILT.append(self)
        self.modalities, self.config = dict(modalities), {"modalities": dict(modalities)}
        self.lin = nn.Linear(2, 2)


def test_from_pretrained_verifies_digests_and_builds_only_registered_policies(policy, tmp_path):
    hub = policy.save_pretrained(tmp_path / "hub")
    raw = (hub / WEIGHTS_FILE).read_bytes()
    (hub / WEIGHTS_FILE).write_bytes(raw[:-40] + bytes(b ^ 0xFF for b in raw[-40:]))   # weights damaged
    with pytest.raises(CheckpointError, match=rf"{hub}: {WEIGHTS_FILE} is corrupt"):
        DiffusionPolicy.from_pretrained(hub)
    (hub / WEIGHTS_FILE).write_bytes(raw)
    cfg = json.loads((hub / CONFIG_FILE).read_text())
    (hub / CONFIG_FILE).write_text(json.dumps({**cfg, "policy": {**cfg["policy"], "num_inference_steps": 1}}))
    with pytest.raises(CheckpointError, match=rf"{hub}: {CONFIG_FILE} differs"):
        DiffusionPolicy.from_pretrained(hub)
    # a forged folder with valid digests names other code: refused, nothing runs
    marker = tmp_path / "pwned"
    evil = {"_target_": "forcediff.schema.np.savetxt", "fname": str(marker), "X": [1.0]}
    write_export(hub, {**cfg, "policy": evil}, read_export(policy.save_pretrained(tmp_path / "ok")).state)
    with pytest.raises(CheckpointError, match="not a registered target"):
        DiffusionPolicy.from_pretrained(hub)
    assert not marker.exists()
    # a registered policy of another class is refused before it is built
    other = forcediff.save_policy(OtherPolicy(policy.modalities), tmp_path / "other")
    n_built = len(BUILT)
    with pytest.raises(CheckpointError, match="'tests.adapters.OtherPolicy', not a forcediff.model.policy"):
        DiffusionPolicy.from_pretrained(other)
    assert len(BUILT) == n_built
    assert isinstance(forcediff.load_policy(other), OtherPolicy)     # the generic loader builds it
    with pytest.raises(NotADirectoryError, match="'lab/forcediff-policy' is not a local folder"):
        DiffusionPolicy.from_pretrained("lab/forcediff-policy")
