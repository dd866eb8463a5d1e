"""Eye-in-hand camera: OpenCV ``VideoCapture`` on a background thread keeping the latest frame,
centre-cropped to a square (optionally a configured crop box) and resized to the schema's
128 x 128 RGB (:data:`forcediff.schema.CAMERA_SIZE`)."""

from __future__ import annotations

import threading
import time

import numpy as np

from forcediff.schema import CAMERA_SIZE


class CameraError(RuntimeError):
    """The camera could not be opened, or stopped delivering frames; names the source."""


def crop_resize(frame_bgr: np.ndarray, size: int = CAMERA_SIZE, crop: tuple | None = None) -> np.ndarray:
    """BGR frame (H, W, 3) -> RGB (size, size, 3) uint8.

    Args:
        crop: (x, y, w, h) pixel box to keep; default the largest centred square.
    """
    import cv2

    h, w = frame_bgr.shape[:2]
    if crop is None:
        s = min(h, w)
        x, y = (w - s) // 2, (h - s) // 2
        cw = ch = s
    else:
        x, y, cw, ch = (int(v) for v in crop)
        if x < 0 or y < 0 or cw <= 0 or ch <= 0 or x + cw > w or y + ch > h:
            raise ValueError(f"camera crop {crop} does not fit a {w}x{h} frame")
    roi = frame_bgr[y:y + ch, x:x + cw]
    interp = cv2.INTER_AREA if min(cw, ch) > size else cv2.INTER_LINEAR
    small = cv2.resize(roi, (size, size), interpolation=interp)
    return np.ascontiguousarray(small[:, :, ::-1])


class Camera:
    """Background capture. :meth:`read` returns the latest frame as (128, 128, 3) uint8 RGB.

    Args:
        source: device index (0) or a path / URL OpenCV can open (video files for tests).
        crop: (x, y, w, h) box before resizing (default: centred square).
        timeout_s: :meth:`read` raises :class:`CameraError` when no new frame arrived this long.
        loop: restart a video file at its end (files only).
        fps: pace file playback at this rate (files have no natural clock); None = as fast as read.
    """

    def __init__(self, source=0, crop: tuple | None = None, timeout_s: float = 1.0,
                 loop: bool = False, fps: float | None = None, size: int = CAMERA_SIZE):
        self.source = source
        self.crop = crop
        self.timeout_s = timeout_s
        self.loop = loop
        self.fps = fps
        self.size = size
        self._cap = None
        self._latest: np.ndarray | None = None
        self._t_latest = 0.0
        self.n_frames = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._t_start = 0.0

    def start(self) -> "Camera":
        import cv2

        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"cannot open camera source {self.source!r} with OpenCV "
                              "(device index / path / URL wrong, or in use?)")
        self._cap = cap
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"Camera({self.source})", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        import cv2

        cap = self._cap
        try:
            while not self._stop.is_set():
                ok, frame = cap.read()
                if not ok:
                    if self.loop:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    time.sleep(0.01)
                    continue
                img = crop_resize(frame, self.size, self.crop)
                with self._lock:
                    self._latest = img
                    self._t_latest = time.monotonic()
                    self.n_frames += 1
                if self.fps:
                    time.sleep(1.0 / self.fps)
        except BaseException as e:
            self._error = e

    def read(self) -> np.ndarray:
        if self._error is not None:
            raise CameraError(f"camera {self.source!r} failed: {self._error!r}") from self._error
        if self._thread is None:
            raise CameraError(f"camera {self.source!r} not started (call start())")
        with self._lock:
            img, t = self._latest, self._t_latest
        now = time.monotonic()
        if img is None or now - t > self.timeout_s:
            waited = now - (t if img is not None else self._t_start)
            if waited > self.timeout_s:
                raise CameraError(f"camera {self.source!r}: no frame for {waited:.2f} s")
            deadline = self._t_start + self.timeout_s if img is None else t + self.timeout_s
            while img is None and time.monotonic() < deadline:
                time.sleep(0.005)
                with self._lock:
                    img = self._latest
            if img is None:
                raise CameraError(f"camera {self.source!r}: no frame within {self.timeout_s:.2f} s")
        return img.copy()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> "Camera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


class SyntheticCamera:
    """Camera stand-in for dry runs: a grey 128 x 128 RGB frame with a moving bar."""

    def __init__(self, size: int = CAMERA_SIZE):
        self.size = size
        self.n = 0

    def read(self) -> np.ndarray:
        img = np.full((self.size, self.size, 3), 80, np.uint8)
        c = self.n % self.size
        img[:, c:c + 4] = (200, 40, 40)
        self.n += 1
        return img

    def close(self) -> None:
        pass
