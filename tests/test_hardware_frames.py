"""Frames between the Flexiv RDK (base frame, RDK TCP, w-first) and the schema (cabinet, TCP, xyzw)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from forcediff.hardware.frames import (
    DEFAULT_R_RDKTCP_TCP,
    RdkFrames,
    cabinet_from_three_points,
    invert,
    make_transform,
    matrix_to_quat,
    quat_to_matrix,
    rdk_pose_to_matrix,
)
from forcediff.schema import yaw_to_quat


def _random_T(rng, tilt=True):
    r = Rotation.random(random_state=int(rng.integers(1 << 30))) if tilt else \
        Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))
    return make_transform(r.as_matrix(), rng.uniform(-1, 1, 3))


def _installation(rng) -> RdkFrames:
    # cabinet: yawed and shifted in the base frame; tool: default axes + a 12 cm offset
    T_bc = make_transform(Rotation.from_euler("z", 0.7).as_matrix(), [0.55, -0.2, 0.1])
    T_tool = make_transform(DEFAULT_R_RDKTCP_TCP, [0.01, -0.02, 0.12])
    return RdkFrames(T_base_cabinet=T_bc, T_rdktcp_tcp=T_tool)


def test_quaternion_matrix_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
        back = matrix_to_quat(Rotation.from_quat(q).as_matrix())
        np.testing.assert_allclose(back, q if q[3] >= 0 else -q, atol=1e-9)


def test_default_tool_rotation_is_proper_and_maps_tip_axis():
    R = DEFAULT_R_RDKTCP_TCP
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_array_equal(R[:, 0], [0, 0, 1])  # x_tcp (out of the tip) = z_rdk (approach)


def test_rdk_pose_is_w_first_and_schema_is_w_last():
    f = RdkFrames(T_base_cabinet=np.eye(4), T_rdktcp_tcp=np.eye(4))
    c, s = np.cos(0.3), np.sin(0.3)
    pose = f.rdk_to_schema_pose([1.0, 2.0, 3.0, c, 0.0, 0.0, s])
    np.testing.assert_allclose(pose, [1, 2, 3, 0, 0, s, c], atol=1e-6)
    np.testing.assert_allclose(f.schema_to_rdk_pose([1, 2, 3, 0, 0, s, c]), [1, 2, 3, c, 0, 0, s], atol=1e-9)


def test_pose_roundtrip_both_ways():
    rng = np.random.default_rng(1)
    f = RdkFrames(T_base_cabinet=_random_T(rng), T_rdktcp_tcp=_random_T(rng))
    for _ in range(20):
        T = _random_T(rng)
        schema = np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])
        rdk = f.schema_to_rdk_pose(schema)
        np.testing.assert_allclose(f.rdk_to_schema_pose(rdk), schema, atol=1e-5)
        rdk2 = np.asarray(f.schema_to_rdk_pose(f.rdk_to_schema_pose(rdk)))
        np.testing.assert_allclose(rdk_pose_to_matrix(rdk2), rdk_pose_to_matrix(rdk), atol=1e-5)


def test_home_pose_in_cabinet_maps_to_expected_base_pose():
    rng = np.random.default_rng(2)
    f = _installation(rng)
    pose = np.array([-0.12, 0.0, 0.06, *yaw_to_quat(0.0)])
    T_base_rdk = rdk_pose_to_matrix(f.schema_to_rdk_pose(pose))
    T_base_tcp = T_base_rdk @ f.T_rdktcp_tcp
    # the TCP sits at the cabinet point (-0.12, 0, 0.06) and its x axis is the cabinet's +x
    np.testing.assert_allclose(T_base_tcp[:3, 3], f.T_base_cabinet[:3, :3] @ [-0.12, 0, 0.06]
                               + f.T_base_cabinet[:3, 3], atol=1e-9)
    np.testing.assert_allclose(T_base_tcp[:3, 0], f.T_base_cabinet[:3, 0], atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, -0.4])
def test_pushing_the_tip_into_a_wall_ahead_reads_negative_fx(yaw):
    """The schema's sign convention (environment on the end-effector, TCP frame) from what the
    RDK reports: the external force applied on the RDK TCP, in RDK TCP axes."""
    f = _installation(np.random.default_rng(3))
    pose = np.array([0.2, 0.05, 0.06, *yaw_to_quat(yaw)])
    T_base_rdk = rdk_pose_to_matrix(f.schema_to_rdk_pose(pose))
    tip_dir_base = (T_base_rdk @ f.T_rdktcp_tcp)[:3, 0]
    f_env_base = -12.0 * tip_dir_base  # wall ahead pushes back on the tip
    f_rdk = T_base_rdk[:3, :3].T @ f_env_base
    # a force through the cup produces a moment about the RDK TCP origin: m = r × f,
    # r = cup position relative to the RDK TCP origin (RDK TCP axes)
    m_rdk = np.cross(f.T_rdktcp_tcp[:3, 3], f_rdk)
    w = f.rdk_to_schema_wrench(np.concatenate([f_rdk, m_rdk]))
    np.testing.assert_allclose(w, [-12.0, 0, 0, 0, 0, 0], atol=1e-5)


def test_wrench_roundtrip_and_sign_flag():
    rng = np.random.default_rng(4)
    f = _installation(rng)
    w = rng.normal(size=6)
    np.testing.assert_allclose(f.rdk_to_schema_wrench(f.schema_to_rdk_wrench(w)), w, atol=1e-5)
    g = RdkFrames(f.T_base_cabinet, f.T_rdktcp_tcp, rdk_wrench_sign=-1)
    np.testing.assert_allclose(g.rdk_to_schema_wrench(f.schema_to_rdk_wrench(w)), -w, atol=1e-5)


def test_three_point_calibration_recovers_the_cabinet_frame(tmp_path):
    T_true = make_transform(Rotation.from_euler("zyx", [0.9, 0.01, -0.02]).as_matrix(), [0.6, 0.3, -0.05])

    def touch(p_cab):
        return T_true[:3, :3] @ np.asarray(p_cab) + T_true[:3, 3]

    T = cabinet_from_three_points(touch([0, 0.19, 0]), touch([0, -0.19, 0]), touch([0.5, 0.19, 0]),
                                  expected_width_m=0.38)
    np.testing.assert_allclose(T, T_true, atol=1e-9)
    f = RdkFrames(T_base_cabinet=T)
    f.save(tmp_path / "frames.json")
    np.testing.assert_allclose(RdkFrames.load(tmp_path / "frames.json").T_base_cabinet, T_true, atol=1e-12)
    with pytest.raises(ValueError, match="order of P_left and P_right"):
        cabinet_from_three_points(touch([0, -0.19, 0]), touch([0, 0.19, 0]), touch([0.5, -0.19, 0]))
    with pytest.raises(ValueError, match="differs from the expected"):
        cabinet_from_three_points(touch([0, 0.1, 0]), touch([0, -0.19, 0]), touch([0.5, 0.1, 0]),
                                  expected_width_m=0.38)


def test_bad_transform_is_rejected_with_its_name():
    with pytest.raises(ValueError, match="T_rdktcp_tcp has a rotation part"):
        RdkFrames(T_rdktcp_tcp=np.diag([1.0, 1.0, -1.0, 1.0]))
    T = _random_T(np.random.default_rng(5))
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_simulator_reads_negative_fx_when_the_tip_pushes_ahead(yaw):
    """The simulator's wrench follows the same convention the RDK adapter is tested against
    above (test_pushing_the_tip_into_a_wall_ahead_reads_negative_fx): drive the tip straight
    ahead into the first row of objects and read F_x < 0 in the TCP frame."""
    from forcediff.schema import make_action
    from forcediff.sim.env import CabinetEnv

    env = CabinetEnv(sensor_noise=False, render_size=(32, 32), camera=False)
    try:
        obs, _ = env.reset(seed=0)
        start = obs["tcp_pose"][:3].astype(np.float64)
        d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        for k in range(1, 60):
            obs, _, term, trunc, _ = env.step(make_action(start + 0.01 * k * d, yaw, False))
            w = obs["wrench"]
            if np.linalg.norm(w[:3]) > 3.0 or term or trunc:
                break
        assert np.linalg.norm(w[:3]) > 3.0, "no contact"
        assert w[0] < -3.0 and abs(w[0]) > abs(w[1])
    finally:
        env.close()
