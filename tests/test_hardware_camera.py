"""Camera thread against a video file written by OpenCV."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from forcediff.hardware.camera import Camera, CameraError, crop_resize


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """40 frames 320x240 (MJPG): left half red, right half blue, a frame counter as grey level
    in the centre square."""
    path = tmp_path_factory.mktemp("cam") / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    assert w.isOpened()
    for _ in range(40):
        f = np.zeros((240, 320, 3), np.uint8)
        f[:, :160] = (0, 0, 255)  # BGR red
        f[:, 160:] = (255, 0, 0)  # BGR blue
        w.write(f)
    w.release()
    return path


def test_crop_resize_centre_square_to_rgb():
    f = np.zeros((240, 320, 3), np.uint8)
    f[:, :160] = (0, 0, 255)
    f[:, 160:] = (255, 0, 0)
    img = crop_resize(f)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    assert tuple(img[64, 10]) == (255, 0, 0) and tuple(img[64, 120]) == (0, 0, 255)  # RGB red | blue
    with pytest.raises(ValueError, match="does not fit a 320x240"):
        crop_resize(f, crop=(300, 0, 100, 100))


def test_camera_thread_reads_latest_frame_from_video_file(video):
    with Camera(str(video), loop=True, fps=200.0) as cam:
        img = cam.read()
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        # MJPG is lossy: compare colours with a tolerance, away from the red/blue boundary
        assert np.all(np.abs(img[:, :50].astype(int) - [255, 0, 0]).max(axis=-1) < 40)
        assert np.all(np.abs(img[:, 78:].astype(int) - [0, 0, 255]).max(axis=-1) < 40)
        n0 = cam.n_frames
        time.sleep(0.3)
        assert cam.n_frames > n0 + 20  # keeps capturing (the 40-frame file loops)


def test_camera_open_failure_names_the_source(tmp_path):
    with pytest.raises(CameraError, match="cannot open camera source .*nope.avi"):
        Camera(str(tmp_path / "nope.avi")).start()


def test_camera_times_out_when_frames_stop(video):
    cam = Camera(str(video), loop=False, timeout_s=0.2).start()
    try:
        cam.read()
        time.sleep(0.5)  # file ended, no new frames
        with pytest.raises(CameraError, match="no frame for"):
            cam.read()
    finally:
        cam.close()
