"""Batched inference for lockstep evaluation: per-row noise generators and PolicyAgent.act_batch
against the one-episode path (the same policy, one episode at a time)."""

import numpy as np
import pytest
import torch

from forcediff.agents import PolicyAgent
from forcediff.data.normalizer import Normalizer
from forcediff.data.synthetic import synthetic_episode
from forcediff.model.policy import DiffusionPolicy
from forcediff.model.schedulers import randn
from forcediff.schema import ACTION_KEY, OBS_KEYS

TINY = dict(down_dims=[16, 32], crop_size=[64, 64])
SEEDS = list(range(100, 112))     # 12 scenes


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(64, seed=5)


def _policy(episode, **kw):
    torch.manual_seed(0)
    p = DiffusionPolicy({"wrench": True, "tactile": True}, **TINY, **kw)
    p.set_normalizer(Normalizer().fit(episode))
    return p.eval()


def _histories(episode):
    """A different observation history per scene: frames (3 i, 3 i + 1) of the episode."""
    return [{k: episode[k][3 * i:3 * i + 2] for k in OBS_KEYS} for i in range(len(SEEDS))]


def test_one_generator_per_row_draws_what_a_batch_of_one_draws():
    gens = [torch.Generator().manual_seed(s) for s in SEEDS[:4]]
    batch = randn((4, 16, 8), gens, "cpu")
    for s, row in zip(SEEDS[:4], batch):
        want = torch.randn((1, 16, 8), generator=torch.Generator().manual_seed(s))
        np.testing.assert_array_equal(row[None], want)
    with pytest.raises(ValueError, match="3 generators for a batch of 4"):
        randn((4, 16, 8), gens[:3], "cpu")


@pytest.mark.parametrize("sampler", [dict(), dict(scheduler="ddpm", num_inference_steps=20),
                                     dict(ddim_eta=1.0)], ids=["ddim", "ddpm", "ddim_eta1"])
def test_batched_first_chunks_match_the_one_episode_path(episode, sampler):
    policy = _policy(episode, **sampler)
    hist = _histories(episode)
    single = PolicyAgent(policy, seed=7)
    ref = []
    for seed, h in zip(SEEDS, hist):
        single.reset(seed)
        ref.append(single.act(h, {}))
    batched = PolicyAgent(policy, seed=7)
    slots = list(range(len(SEEDS)))[::-1]        # slots in any order
    for slot, seed in zip(slots, SEEDS):
        batched.reset_slot(slot, seed)
    got = batched.act_batch(slots, hist, [{}] * len(SEEDS))
    norm = policy.normalizer
    for a, b in zip(ref, got):
        assert a.shape == b.shape == (policy.n_action_steps, 8)
        diff = norm.normalize(ACTION_KEY, torch.from_numpy(a)) - norm.normalize(ACTION_KEY,
                                                                                torch.from_numpy(b))
        assert diff.abs().max().item() <= 1e-3
    # a second chunk continues each slot's own generator: equal to the one-episode second chunk
    single.reset(SEEDS[0])
    single.act(hist[0], {})
    second = single.act(hist[1], {})
    again = batched.act_batch(slots[:2], [hist[1], hist[0]], [{}, {}])[0]
    np.testing.assert_allclose(second, again, atol=1e-3)


def test_noise_of_one_scene_does_not_depend_on_its_batch(episode):
    """The same scene in batches with different partners gets the same chunk."""
    policy = _policy(episode, scheduler="ddpm", num_inference_steps=20)
    hist = _histories(episode)
    outs = []
    for partners in ([], [1, 2], [3, 4, 5, 6]):
        agent = PolicyAgent(policy, seed=0)
        slots = [0] + partners
        for s in slots:
            agent.reset_slot(s, SEEDS[s])
        outs.append(agent.act_batch(slots, [hist[s] for s in slots], [{}] * len(slots))[0])
    for o in outs[1:]:
        np.testing.assert_allclose(o, outs[0], atol=1e-4)
    other = PolicyAgent(policy, seed=0)
    other.reset_slot(0, SEEDS[1])                   # another scene seed: other noise, other chunk
    assert np.abs(other.act_batch([0], [hist[0]], [{}])[0] - outs[0]).max() > 1e-3


@pytest.mark.slow   # 20 CabinetEnv resets and 5 envs: seconds quiet, minutes on a loaded machine
def test_eval_driver_lockstep_on_the_real_env_matches_one_episode_at_a_time(tmp_path, episode):
    """10 scenes of the real CabinetEnv (physics and force sensors; no renderer, so the camera
    reads zeros), cut after the first chunk: records of envs_per_worker=4
    have the fields of the one-episode run and first chunks within 1e-3 (normalised units)."""
    from forcediff.analysis.records import read_records
    from forcediff.sim.env import CabinetEnv
    from forcediff.workspace.evaluate import PolicyJob, evaluate

    policy = _policy(episode)
    out = {}
    for slots in (1, 4):
        job = PolicyJob("wrench_tactile", tmp_path / str(slots), lambda env=None: PolicyAgent(policy, seed=3),
                        {"checkpoint": "tiny.pt", "modalities": {"wrench": True, "tactile": True}})
        s = evaluate([job], 10, tmp_path / str(slots), env=lambda: CabinetEnv(camera=False), workers=1,
                     envs_per_worker=slots,
                     max_steps=policy.n_action_steps, n_videos=0, progress=False, figures=False)
        out[slots] = (s["wrench_tactile"], read_records(tmp_path / str(slots)))
    (s1, r1), (s4, r4) = out[1], out[4]
    assert set(s1) == set(s4) and s1["n"] == s4["n"] == 10 and s1["seeds"] == s4["seeds"]
    norm = policy.normalizer
    for a, b in zip(r1, r4):
        assert (a.index, a.seed, a.n_steps) == (b.index, b.seed, b.n_steps) and set(a.meta) == set(b.meta)
        # the jump metrics are computed from the actions, so they carry the batch's kernel rounding
        floats = {"wall_time", "max_jump_mm", "within_jump_mm", "boundary_jump_mm"}
        assert {k: v for k, v in a.meta.items() if k not in floats} == {k: v for k, v in b.meta.items()
                                                                        if k not in floats}
        for k in floats - {"wall_time"}:
            assert a.meta[k] == pytest.approx(b.meta[k], rel=1e-4, nan_ok=True), k
        assert a.f_net.shape == b.f_net.shape and a.action.shape == b.action.shape == (8, 8)
        diff = (norm.normalize(ACTION_KEY, torch.from_numpy(a.action))
                - norm.normalize(ACTION_KEY, torch.from_numpy(b.action)))
        assert diff.abs().max().item() <= 1e-3
