"""Schema fields, constants, validation and quaternion helpers."""

import numpy as np
import pytest
import torch

from forcediff import schema
from forcediff.schema import (
    ALL_FIELDS,
    SchemaError,
    binary_pressure,
    canonicalize_quat,
    make_action,
    quat_to_yaw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    validate_step_arrays,
    yaw_to_quat,
)


def test_fields_and_constants_match_the_spec():
    want = {"camera": ((128, 128, 3), np.uint8), "tactile": ((2, 49, 3), np.float32),
            "wrench": ((6,), np.float32), "tcp_pose": ((7,), np.float32),
            "pressure": ((1,), np.float32), "action": ((8,), np.float32)}
    assert {k: (f.shape, f.dtype.type) for k, f in ALL_FIELDS.items()} == want
    assert set(schema.OBS_FIELDS) == set(want) - {"action"}
    assert schema.CONTROL_HZ == 10.0 and schema.MAX_EPISODE_STEPS == 1200
    assert (schema.N_OBS_STEPS, schema.N_ACTION_STEPS, schema.HORIZON) == (2, 8, 16)
    assert schema.GRASP_PRESSURE_KPA == -6.9
    assert schema.FLOAT_KEYS == ("tactile", "wrench", "tcp_pose", "pressure", "action")


def test_taxel_row_col_of_the_7x7_array():
    r, c = schema.taxel_row_col(np.array([0, 6, 7, 48]))
    assert r.tolist() == [0, 0, 1, 6] and c.tolist() == [0, 6, 0, 6]


def _step(T=3, lead=()):
    return {k: np.zeros((*lead, T, *f.shape), f.dtype) for k, f in ALL_FIELDS.items()}


def test_validate_step_arrays_accepts_and_reports_length():
    assert validate_step_arrays(_step(5)) == 5
    assert validate_step_arrays({k: v for k, v in _step(4, (2,)).items()}, leading=2) == 2
    assert validate_step_arrays({"wrench": np.zeros((3, 6), np.float32)}, keys=["wrench"]) == 3


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.pop("camera"), r"missing key\(s\) \['camera'\]"),
    (lambda d: d.__setitem__("camera", d["camera"].astype(np.float32)), "'camera': dtype float32"),
    (lambda d: d.__setitem__("wrench", np.zeros((3, 7), np.float32)), "'wrench': shape"),
    (lambda d: d.__setitem__("action", np.zeros((4, 8), np.float32)), "'action': leading shape"),
    (lambda d: d["tactile"].__setitem__((0, 0, 0, 0), np.inf), "'tactile': contains NaN or inf"),
])
def test_validate_step_arrays_names_the_key_at_fault(mutate, match):
    d = _step()
    mutate(d)
    with pytest.raises(SchemaError, match=match):
        validate_step_arrays(d)
    assert issubclass(SchemaError, ValueError)


def test_wxyz_xyzw_round_trip():
    assert quat_wxyz_to_xyzw([1.0, 0.0, 0.0, 0.0]).tolist() == [0.0, 0.0, 0.0, 1.0]
    assert quat_xyzw_to_wxyz([0.1, 0.2, 0.3, 0.9]).tolist() == [0.9, 0.1, 0.2, 0.3]
    q = np.random.default_rng(0).normal(size=(5, 3, 4))
    np.testing.assert_array_equal(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)
    np.testing.assert_array_equal(quat_wxyz_to_xyzw(quat_xyzw_to_wxyz(q)), q)


def test_canonical_hemisphere_numpy_and_torch():
    q = np.random.default_rng(1).normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    c = canonicalize_quat(q)
    assert np.all(c[:, 3] >= 0)  # q · q_home = w for the identity home
    np.testing.assert_array_equal(np.abs(c), np.abs(q))  # same rotation (±q)
    np.testing.assert_array_equal(canonicalize_quat(c), c)  # idempotent
    np.testing.assert_array_equal(canonicalize_quat(-q), c)
    t = canonicalize_quat(torch.as_tensor(q))
    np.testing.assert_array_equal(t.numpy(), c)


def test_yaw_quat_round_trip_and_make_action():
    yaw = np.linspace(-3.0, 3.0, 13)
    q = yaw_to_quat(yaw)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    np.testing.assert_array_equal(q[:, :2], 0.0)  # level: qx = qy = 0
    np.testing.assert_allclose(quat_to_yaw(q), yaw, atol=1e-12)
    a = make_action([0.1, -0.2, 0.3], 4.0, True)  # yaw beyond pi: w < 0 before canonicalising
    assert a.dtype == np.float32 and a.shape == (8,)
    assert a[6] > 0 and a[7] == 1.0
    np.testing.assert_allclose(a[:3], [0.1, -0.2, 0.3], rtol=1e-6)
    assert quat_to_yaw(a[3:7]) == pytest.approx(4.0 - 2 * np.pi, abs=1e-6)
    assert make_action([0, 0, 0], 0.0, False)[3:].tolist() == [0, 0, 0, 1, 0]


def test_binary_pressure_strictly_below_threshold():
    p = np.array([[0.0], [-6.9], [-6.91], [-40.0]], np.float32)
    np.testing.assert_array_equal(binary_pressure(p).ravel(), [0, 0, 1, 1])
    t = binary_pressure(torch.as_tensor(p))
    assert t.dtype == torch.float32 and t.ravel().tolist() == [0, 0, 1, 1]
