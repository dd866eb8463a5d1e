"""Write episode videos (mp4 through imageio-ffmpeg) and compose frames side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def side_by_side(*frames: np.ndarray, height: int | None = None) -> np.ndarray:
    """Concatenate (H, W, 3) uint8 frames horizontally, resizing each to ``height``
    (default: the first frame's height; nearest-neighbour for small images)."""
    import cv2

    h = height or frames[0].shape[0]
    out = []
    for f in frames:
        if f.shape[0] != h:
            w = int(round(f.shape[1] * h / f.shape[0]))
            interp = cv2.INTER_NEAREST if f.shape[0] < 64 else cv2.INTER_LINEAR
            f = cv2.resize(f, (w, h), interpolation=interp)
        out.append(f)
    return np.concatenate(out, axis=1)


def write_mp4(path: str | Path, frames, fps: float = 10.0) -> Path:
    """Write (H, W, 3) uint8 frames to an H.264 mp4 (sizes padded to even numbers)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7,
                            macro_block_size=1, ffmpeg_log_level="error") as w:
        for f in frames:
            f = np.asarray(f, dtype=np.uint8)
            h, wd = f.shape[0] - f.shape[0] % 2, f.shape[1] - f.shape[1] % 2
            w.append_data(np.ascontiguousarray(f[:h, :wd]))
    return path
