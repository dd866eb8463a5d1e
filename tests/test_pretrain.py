"""Encoder pre-training on simulated data and the policy's pretrained encoders: a tiny
``forcediff-pretrain`` run writes digest-checked files that ``camera_pretrained=sim`` /
``tactile_pretrained=sim`` load exactly; exports record the digest and rebuild without the file;
a missing, damaged or mis-sized file is one clear line; ImageNet weights from a test-made state
dict; the labels against independent computations; evaluation seeds refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from forcediff.model.pretrained import EncoderWeightsError, load_encoder, state_digest, to_trunk_keys
from forcediff.model.resnet import resnet18

TINY = ["camera.scenes=2", "camera.poses_per_scene=3", "camera.heldout_scenes=1", "camera.scenes_per_chunk=1",
        "camera.steps=2", "camera.batch_size=4", "tactile.scenes=1", "tactile.pushes_per_scene=2",
        "tactile.heldout_scenes=1", "tactile.steps=2", "tactile.batch_size=4", "threads=1",
        "progress_bar=false"]
DESK = dict(down_dims=[16, 32, 64], camera_resize=[64, 64], crop_size=[58, 58])
BOTH = {"wrench": True, "tactile": True}


def _compose(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(Path(__file__).parents[1] / "conf"), version_base="1.3"):
        return compose(config_name="pretrain", overrides=overrides)


@pytest.fixture(scope="module")
def encoders(tmp_path_factory) -> tuple[Path, dict]:
    from forcediff.pretrain.job import run

    out = tmp_path_factory.mktemp("encoders")
    return out, run(_compose(TINY + [f"out_dir={out}"]), progress=False)


def _policy(**kw):
    from forcediff.model.policy import DiffusionPolicy

    torch.manual_seed(0)
    return DiffusionPolicy(BOTH, **{**DESK, **kw})


def test_tiny_pretraining_writes_files_with_digest_data_and_heldout_errors(encoders):
    out, infos = encoders
    for kind in ("camera", "tactile"):
        state, info = load_encoder(out / f"{kind}.safetensors", kind)
        assert info["digest"] == infos[kind]["digest"] == state_digest(state)
        assert "fc.weight" not in state and state["bn1.weight"].shape == (64,)
        assert info["training"]["steps"] == 2 and info["data"]["heldout_scenes"] == 1
        json.loads((out / f"{kind}.json").read_text())           # strict JSON (no NaN)
    cam = infos["camera"]
    assert cam["data"]["samples"] == 6 and cam["input"] == {"camera_resize": [64, 64], "crop_size": [58, 58]}
    assert cam["heldout_errors"]["n_frames"] == 3
    assert 0.0 <= infos["tactile"]["heldout_errors"]["side_accuracy"] <= 1.0


def test_rerun_resumes_from_the_kept_chunks_and_state(encoders):
    from forcediff.pretrain.job import run

    out, infos = encoders
    again = run(_compose(TINY + [f"out_dir={out}", "encoders=[camera]"]), progress=False)
    assert again["camera"]["digest"] == infos["camera"]["digest"]   # nothing retrained or redrawn


def test_a_chunk_of_another_label_version_is_generated_again(tmp_path):
    """A tactile chunk written before the labels changed (no version: 1) is not reused."""
    from forcediff.pretrain.job import CHUNK_VERSIONS, _chunk_scenes, chunk_version, load_chunks

    c = _compose(TINY + [f"out_dir={tmp_path}"])
    (path,) = _chunk_scenes("tactile", "train", c, tmp_path, 100000, 1, False)
    assert chunk_version(path) == CHUNK_VERSIONS["tactile"] == 2
    x, labels = load_chunks([path])
    np.savez_compressed(path, x=x[:1], label_side=labels["side"][:1])   # an old-format chunk
    assert chunk_version(path) == 1
    _chunk_scenes("tactile", "train", c, tmp_path, 100000, 1, False)
    x2, labels2 = load_chunks([path])
    assert chunk_version(path) == 2 and len(x2) == len(x) and "peak" in labels2
    np.testing.assert_array_equal(x2, x)                                # the same draws again


def test_sim_pretrained_policy_starts_from_the_files_and_records_their_digests(encoders):
    out, infos = encoders
    p = _policy(camera_pretrained="sim", camera_pretrained_path=str(out / "camera.safetensors"),
                tactile_pretrained="sim", tactile_pretrained_path=str(out / "tactile.safetensors"))
    for kind, enc in (("camera", p.obs_encoder.camera), ("tactile", p.obs_encoder.tactile)):
        state, _ = load_encoder(out / f"{kind}.safetensors", kind)
        mine = enc.trunk.state_dict()
        for k, v in to_trunk_keys(state).items():
            assert torch.equal(mine[k], v), k
        assert getattr(p.config, f"{kind}_init") == {"kind": "sim", "path": str(out / f"{kind}.safetensors"),
                                            "digest": infos[kind]["digest"]}
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in p.modules())


def test_export_records_the_digest_and_rebuilds_without_the_weights_file(encoders, tmp_path):
    import shutil

    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.export import save_policy
    from forcediff.workspace.export import load_policy

    out, infos = encoders
    src = tmp_path / "camera.safetensors"
    shutil.copy(out / "camera.safetensors", src)
    shutil.copy(out / "camera.json", tmp_path / "camera.json")
    p = _policy(camera_pretrained="sim", camera_pretrained_path=str(src))
    p.set_normalizer(Normalizer().fit(synthetic_episode(50, seed=0)))
    save_policy(p, tmp_path / "export")
    block = json.loads((tmp_path / "export" / "config.json").read_text())["policy"]
    assert block["camera_init"]["digest"] == infos["camera"]["digest"] and block["tactile_init"] is None
    src.unlink()
    back = load_policy(tmp_path / "export")
    for k, v in p.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k


def test_missing_weights_file_is_one_line_naming_the_command(tmp_path):
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(EncoderWeightsError) as e:
        _policy(camera_pretrained="sim", camera_pretrained_path=str(missing))
    msg = str(e.value)
    assert "\n" not in msg and str(missing) in msg and "forcediff-pretrain" in msg


def test_damaged_or_mis_sized_weights_are_refused(encoders, tmp_path):
    out, _ = encoders
    raw = bytearray((out / "camera.safetensors").read_bytes())
    raw[-5] ^= 0xFF
    bad = tmp_path / "camera.safetensors"
    bad.write_bytes(bytes(raw))
    with pytest.raises(EncoderWeightsError, match="digest"):
        load_encoder(bad, "camera")
    with pytest.raises(EncoderWeightsError, match="pre-trained at"):
        _policy(camera_pretrained="sim", camera_pretrained_path=str(out / "camera.safetensors"),
                camera_resize=None, crop_size=[116, 116])
    with pytest.raises(EncoderWeightsError, match="not a forcediff tactile encoder"):
        load_encoder(out / "camera.safetensors", "tactile")


def test_imagenet_option_loads_a_torchvision_state_dict_made_here(tmp_path):
    torch.manual_seed(3)
    ref = resnet18()
    for m in ref.modules():                   # non-trivial BatchNorm statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    p = _policy(camera_pretrained="imagenet", camera_pretrained_path=str(path))
    trunk = p.obs_encoder.camera.trunk
    assert isinstance(trunk[1], torch.nn.BatchNorm2d)
    assert torch.equal(trunk[4][0].conv1.weight, ref.layer1[0].conv1.weight)
    assert torch.equal(trunk[7][1].bn2.running_var, ref.layer4[1].bn2.running_var)
    assert p.config.camera_init["kind"] == "imagenet" and p.config.camera_init["path"] == str(path)
    from forcediff.model.vision import pretrained_kind

    assert [pretrained_kind(v) for v in (True, "imagenet", False, None, "sim")] == \
        ["imagenet", "imagenet", "none", "none", "sim"]                    # true: the old spelling
    with pytest.raises(ValueError, match="'imagenet' or 'sim'"):
        pretrained_kind("simulated")


def test_pretraining_refuses_evaluation_seeds():
    from forcediff.pretrain.camera_frames import check_training_seed
    from forcediff.task import eval_seed, train_seed

    assert check_training_seed(train_seed(5)) == train_seed(5)
    with pytest.raises(ValueError, match="evaluation seed"):
        check_training_seed(eval_seed(0))


def test_recorded_poses_read_a_buffers_tcp_pose(tmp_path):
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.pretrain.camera_frames import recorded_poses
    from forcediff.schema import quat_to_yaw

    ep = synthetic_episode(7, seed=1)
    buf = ReplayBuffer.create(tmp_path / "b.zarr")
    buf.add_episode(ep, {"seed": 1})
    buf.close()
    got = recorded_poses(tmp_path / "b.zarr")
    np.testing.assert_allclose(got[:, :3], ep["tcp_pose"][:, :3], atol=1e-6)
    np.testing.assert_allclose(got[:, 3], quat_to_yaw(ep["tcp_pose"][:, 3:7].astype(np.float64)), atol=1e-6)


def test_frame_labels_agree_with_the_relative_target_and_segmentation(tmp_path):
    from forcediff.data.aux_target import relative_target
    from forcediff.pretrain.camera_frames import MIN_VISIBLE_PX, FrameRenderer

    recorded = np.array([[0.12, 0.03, 0.06, 0.2]])          # a demonstration's TCP pose
    r = FrameRenderer(n_obstacles=(16, 20))
    try:
        frames, lab = r.scene(7, 6, np.random.default_rng(0), recorded)
        target = r.env.data.xpos[r.env.obj_body[0], :2]
    finally:
        r.close()
    pose = lab["pose"]
    assert np.abs(pose[:3, :2] - recorded[0, :2]).max() < 0.05 and np.all(pose[:3, 2] == 0.06)
    assert np.abs(pose[:3, 3] - 0.2).max() <= np.radians(10) + 1e-9
    np.testing.assert_allclose(lab["target_xy"], relative_target(target, pose[:, :2], pose[:, 3]), atol=1e-9)
    assert frames.shape == (6, 128, 128, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(lab["visible"], lab["target_px"] >= MIN_VISIBLE_PX)
    red = (frames[..., 0] > 150) & (frames[..., 1] < 80) & (frames[..., 2] < 80)   # the only red object
    for i in range(6):
        if lab["target_px"][i] == 0:
            assert red[i].sum() == 0
        elif lab["target_px"][i] > 200:
            assert red[i].sum() > 0.3 * lab["target_px"][i]


def test_side_labels_from_taxel_forces():
    from forcediff.pretrain.tactile_episodes import side_labels
    from forcediff.schema import AXIS_X, AXIS_Y, AXIS_Z

    f = np.zeros((2, 49, 3))
    f[0, 8, AXIS_Z], f[0, 8, AXIS_X] = -2.0, 0.5        # left, row 1, column 1
    f[0, 10, AXIS_Z], f[0, 10, AXIS_Y] = -2.0, -0.25    # left, row 1, column 3
    f[1, 0, AXIS_Z] = -0.2                              # right: below the contact threshold
    lab = side_labels(f)
    assert lab["side"] == 1
    np.testing.assert_allclose(lab["peak"], [2.0, 0.2])
    np.testing.assert_allclose(lab["normal"], [4.0, 0.2])
    np.testing.assert_allclose(lab["shear"], [[0.5, -0.25], [0.0, 0.0]])
    np.testing.assert_allclose(lab["location"][0], [2.0, 1.0])
    assert np.isnan(lab["location"][1]).all()
    f[1, 48, AXIS_Z] = -1.0
    assert side_labels(f)["side"] == 3
    from forcediff.pretrain.tactile_episodes import plausible

    wedged = side_labels(f)
    wedged["normal"] = np.array([60.0, 1.0])
    both = {k: np.stack([side_labels(f)[k], wedged[k]]) for k in wedged}
    assert plausible(both).tolist() == [True, False]


def test_contact_side_label_is_readable_from_the_encoders_input():
    """Pushes in real scenes with the measurement noise on: a plain peak-pixel rule on the image
    the encoder is given agrees with the side label (the label is identifiable from the input,
    left and right blocks where the label has them); a label on a side's total normal force at
    0.3 N, which the noise of 49 summed taxels (σ ≈ 1.05 N) hides, does not."""
    from forcediff.pretrain.tactile_episodes import image_side_rule, plausible, tactile_scene
    from forcediff.pretrain.training import side_scores, tactile_inputs
    from forcediff.sim.env import CabinetEnv
    from forcediff.task import train_seed

    env = CabinetEnv(camera=False, n_obstacles=(16, 20), physics={"kp_lin": 1000.0, "damping_lin": 87.0})
    forces, sides, normals = [], [], []
    try:
        for i in range(3):
            x, lab = tactile_scene(env, train_seed(300000 + i), 12, np.random.default_rng(i))
            ok = plausible(lab)
            forces.append(x[ok])
            sides.append(lab["side"][ok])
            normals.append(lab["normal"][ok])
    finally:
        env.close()
    side, normal = np.concatenate(sides), np.concatenate(normals)
    assert len(side) > 200 and (side == 1).sum() >= 5 and (side == 2).sum() >= 5
    rule = image_side_rule(tactile_inputs(np.concatenate(forces)).numpy())
    scores = side_scores(rule, side)
    assert scores["accuracy"] >= 0.95 and scores["balanced_accuracy"] >= 0.8, scores
    total_03 = (normal[:, 0] > 0.3).astype(int) + 2 * (normal[:, 1] > 0.3)
    measured = -np.concatenate(forces)[..., 2].sum(-1)
    total_rule = (measured[:, 0] > 0.3).astype(int) + 2 * (measured[:, 1] > 0.3)
    assert side_scores(total_rule, total_03)["accuracy"] < 0.8
    assert side_scores(rule, total_03)["accuracy"] < 0.8


def test_training_from_sim_weights_frozen_reads_the_cache_and_its_checkpoint_needs_no_weight_file(
        encoders, tmp_path):
    """A test-scale run with the sim camera encoder, both encoders frozen: the feature cache is
    written beside the buffer, the checkpoint records the digest and loads after the weight file
    is gone (its stored config carries the record)."""
    import shutil

    from conftest import compose_train_config

    import forcediff
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.feature_cache import cache_dir
    from forcediff.workspace.checkpoint import load_checkpoint
    from forcediff.workspace.train import train

    out, infos = encoders
    weights = tmp_path / "enc" / "camera.safetensors"
    weights.parent.mkdir()
    shutil.copy(out / "camera.safetensors", weights)
    shutil.copy(out / "camera.json", weights.with_suffix(".json"))
    buf = tmp_path / "demos.zarr"
    b = ReplayBuffer.create(buf)
    for i in range(3):
        b.add_episode(synthetic_episode(20, seed=i), {"seed": i, "source": "sim", "outcome": "success"})
    b.close()
    run = tmp_path / "run"
    train(compose_train_config([
        "+ablation=wrench_tactile", "scale=test", f"task.dataset_path={buf}", "task.n_demos=2",
        "task.n_val_demos=1", "data.batch_size=4", "training.num_epochs=1", "training.max_steps_per_epoch=2",
        "training.val_max_batches=1", "training.num_threads=1", "logging.progress_bar=false",
        f"run_dir={run}",
        "policy.camera_resize=[64,64]", "policy.crop_size=[58,58]", "policy.camera_pretrained=sim",
        f"policy.camera_pretrained_path={weights}", "policy.freeze_camera=true", "policy.freeze_tactile=true",
        "policy.aux_target.enabled=false"]))
    assert (cache_dir(buf) / "camera.npz").is_file() and (cache_dir(buf) / "tactile.npz").is_file()
    ck = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert ck["progress"]["global_step"] == 2
    assert ck["encoder_init"]["camera_init"]["digest"] == infos["camera"]["digest"]
    state, _ = load_encoder(weights, "camera")
    weights.unlink()
    policy = forcediff.load_policy(run / "checkpoints" / "latest.pt")
    trunk = policy.obs_encoder.camera.trunk.state_dict()
    assert all(torch.equal(trunk[k], v) for k, v in to_trunk_keys(state).items())   # frozen: unchanged
