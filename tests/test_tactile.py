"""Tactile image (the layout of forcediff/tactile.py, exact) and the operator's excessive-force image."""

import numpy as np
import pytest
import torch

from forcediff.schema import LEFT, RIGHT
from forcediff.tactile import excessive_force_image, tactile_image, tactile_image_torch

X, Y, Z = 0, 1, 2


def _zeros(*lead):
    return np.zeros((*lead, 2, 49, 3), dtype=np.float32)


def test_zero_force_image_is_black_red_and_mid_grey_shear():
    img = tactile_image(_zeros())
    assert img.shape == (20, 5, 3) and img.dtype == np.uint8
    assert np.all(img[..., 0] == 0) and np.all(img[..., 1] == 127) and np.all(img[..., 2] == 127)


def test_hand_computed_pixel_values():
    f = _zeros()
    f[LEFT, 0, Z] = -2.5     # half of 5 N compression: floor(0.5 * 255) = 127
    f[LEFT, 0, Y] = 0.5      # (0.5 + 1) / 2 * 255 = 191.25 -> 191
    f[LEFT, 0, X] = -0.5     # 0.25 * 255 = 63.75 -> 63
    f[RIGHT, 0, Z] = -1.0    # 0.2 * 255 = 51
    f[RIGHT, 0, Y] = 0.5     # right flipped: -0.5 -> 63
    f[RIGHT, 0, X] = 1.0     # 255
    img = tactile_image(f)
    assert tuple(img[0, 0]) == (127, 191, 63)
    assert tuple(img[10, 0]) == (51, 63, 255)


def test_right_sensor_shear_y_is_flipped():
    f = _zeros()
    f[:, 7, Y] = -0.8
    img = tactile_image(f)
    r, c = 7 // 5, 7 % 5
    assert img[r, c, 1] == 25       # left: (-0.8 + 1) / 2 * 255 = 25.5 -> 25
    assert img[10 + r, c, 1] == 229  # right: +0.8 -> 229.5 -> 229


def test_clipping_out_of_range_forces():
    f = _zeros()
    f[LEFT, 0] = [-3.0, 7.0, 2.0]    # x below range, y above, z tension (positive)
    f[RIGHT, 0] = [3.0, 7.0, -12.0]  # x above, y above (flipped -> below), z beyond -5 N
    img = tactile_image(f)
    assert tuple(img[0, 0]) == (0, 255, 0)
    assert tuple(img[10, 0]) == (255, 0, 255)


def test_pad_taxel_is_zero_force_in_both_blocks():
    f = np.random.default_rng(0).normal(0, 3, (2, 49, 3)).astype(np.float32)
    img = tactile_image(f)
    assert tuple(img[9, 4]) == (0, 127, 127)
    assert tuple(img[19, 4]) == (0, 127, 127)


@pytest.mark.parametrize("sensor, i", [(LEFT, 0), (LEFT, 23), (LEFT, 48), (RIGHT, 4), (RIGHT, 31)])
def test_taxel_i_lands_at_row_i_div_5_col_i_mod_5_of_its_block(sensor, i):
    f = _zeros()
    f[sensor, i, Z] = -5.0
    red = tactile_image(f)[..., 0]
    want = np.zeros((20, 5), dtype=np.uint8)
    want[10 * sensor + i // 5, i % 5] = 255
    np.testing.assert_array_equal(red, want)


def test_batched_inputs_match_single():
    f = np.random.default_rng(1).normal(0, 2, (4, 3, 2, 49, 3)).astype(np.float32)
    img = tactile_image(f)
    assert img.shape == (4, 3, 20, 5, 3)
    for a in range(4):
        for b in range(3):
            np.testing.assert_array_equal(img[a, b], tactile_image(f[a, b]))


def test_wrong_shape_rejected():
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 49, 3\)"):
        tactile_image(np.zeros((2, 50, 3)))
    with pytest.raises(ValueError, match="2, 49, 3"):
        tactile_image_torch(torch.zeros(49, 3))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_twin_is_bit_equal_to_numpy(dtype):
    rng = np.random.default_rng(2)
    f = rng.normal(0, 4, (6, 2, 2, 49, 3))  # many values beyond the ranges
    f[0, 0, 0, :5] = [[-1, 1, 0], [1, -1, -5], [0, 0, -2.5], [0.5, 0.5, 0.0], [-0.999, 0.999, -4.99]]
    f = f.astype(np.float32 if dtype == torch.float32 else np.float64)
    t = tactile_image_torch(torch.as_tensor(f, dtype=dtype))
    assert t.dtype == torch.uint8 and tuple(t.shape) == (6, 2, 20, 5, 3)
    np.testing.assert_array_equal(t.numpy(), tactile_image(f))


def test_excessive_force_image_thirds_grey_then_red():
    # left 2.4 N of the 4.8 N warning level -> grey 127; centre 13 N of 20.8 -> 159; right red
    img = excessive_force_image(2.4, 13.0, 5.0, height=6, width=120)
    assert img.shape == (6, 120, 3) and img.dtype == np.uint8
    assert np.all(img[:, :40] == 127)
    assert np.all(img[:, 40:80] == 159)
    assert np.all(img[:, 80:] == [255, 0, 0])
    # net beyond 80 % of 26 N turns the centre red; peak 4.7 N stays grey (just below 4.8 N)
    img = excessive_force_image(0.0, 21.0, 4.7)
    w = img.shape[1]
    assert np.all(img[:, : w // 3] == 0)
    assert np.all(img[:, w // 3 + 1: 2 * w // 3 - 1] == [255, 0, 0])
    assert np.all(img[:, -1] == int(4.7 / 4.8 * 255))
    # another warning fraction: 1.5 N is half of 0.5 x 6 N -> 127; 3.5 N is beyond -> red
    img = excessive_force_image(1.5, 0, 3.5, warning_fraction=0.5)
    assert np.all(img[:, 0] == 127) and np.all(img[:, -1] == [255, 0, 0])
