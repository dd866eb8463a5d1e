"""LeRobotDataset v3.0 export and import (the layout ``lerobot`` 0.4.x reads and writes).

Layout written by :func:`export_lerobot` (one file of each kind; LeRobot splits large
datasets into more ``chunk-XXX/file-YYY`` files, which :func:`import_lerobot` also reads)::

    DST/meta/info.json                         codebase_version v3.0, fps, features (names, units)
    DST/meta/stats.json                        per feature: min, max, mean, std, count, q01 .. q99
    DST/meta/tasks.parquet                     the one task string -> task_index 0
    DST/meta/episodes/chunk-000/file-000.parquet   per episode: length, data / video locations,
                                               forcediff's episode record (seed, outcome, ...)
    DST/data/chunk-000/file-000.parquet        one row per step: the non-video features
    DST/videos/observation.images.camera/chunk-000/file-000.mp4   every episode's frames, in order

The features and their schema keys are :data:`FEATURES`; units, frames and quaternion order
stay the paper's (docs/interop.md tabulates the mapping). Every non-video value survives a
round trip exactly; camera frames go through the video codec (H.264, yuv420p), so they come
back within the codec's error.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forcediff.data.conversion import ConversionError, new_buffer
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.schema import ALL_FIELDS, CONTROL_HZ

CODEBASE_VERSION = "v3.0"
TASK = "retrieve the target object from the densely cluttered shelf and place it in the goal region"
"""The single task string of exported episodes."""
EPISODE_META = "forcediff/episode"
"""Episodes-table column holding each episode's forcediff record as JSON (seed, outcome, ...)."""
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
VIDEO_CODEC = "libx264"
VIDEO_PIX_FMT = "yuv420p"
VIDEO_CRF = 10
"""H.264 constant rate factor of exported videos (lower = closer to the raw frames)."""
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
"""Quantiles LeRobot keeps in its stats (q01 ... q99)."""


@dataclass(frozen=True)
class Feature:
    """One LeRobot feature: its schema key and the per-component names."""

    key: str
    names: Any


FEATURES: dict[str, Feature] = {
    "observation.images.camera": Feature("camera", ["height", "width", "channels"]),
    "observation.state": Feature("tcp_pose", ["x", "y", "z", "qx", "qy", "qz", "qw"]),
    "observation.wrench": Feature("wrench", ["fx", "fy", "fz", "tx", "ty", "tz"]),
    "observation.tactile": Feature("tactile", ["sensor", "taxel", "axis"]),
    "observation.pressure": Feature("pressure", ["pressure"]),
    "action": Feature("action", ["x", "y", "z", "qx", "qy", "qz", "qw", "suction"]),
}
"""LeRobot feature name -> forcediff schema key and component names (same order as the schema)."""
VIDEO_FEATURE = "observation.images.camera"
INDEX_FEATURES: dict[str, str] = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                                  "index": "int64", "task_index": "int64"}
"""LeRobot's bookkeeping columns of every data row."""


def _require(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:  # pragma: no cover - both are dependencies of forcediff
        raise ConversionError(f"LeRobot conversion needs the '{module.split('.')[0]}' package "
                              "(pip install -e '.[sim,dev]')") from e


def feature_info(fps: float = CONTROL_HZ) -> dict[str, dict]:
    """``info.json``'s ``features``: dtype, shape, names, unit and description of each."""
    out: dict[str, dict] = {}
    for name, ft in FEATURES.items():
        f = ALL_FIELDS[ft.key]
        entry: dict[str, Any] = {"dtype": "video" if name == VIDEO_FEATURE else str(f.dtype),
                                 "shape": list(f.shape), "names": ft.names, "unit": f.unit,
                                 "description": f.doc}
        if name == VIDEO_FEATURE:
            entry["info"] = {"video.height": f.shape[0], "video.width": f.shape[1], "video.codec": "h264",
                             "video.pix_fmt": VIDEO_PIX_FMT, "video.is_depth_map": False,
                             "video.fps": int(fps), "video.channels": f.shape[2], "has_audio": False}
        out[name] = entry
    for name, dtype in INDEX_FEATURES.items():
        out[name] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def feature_stats(a: np.ndarray, video: bool = False) -> dict[str, list]:
    """LeRobot's stats of one feature over all steps: per component (per channel in [0, 1],
    shape (3, 1, 1), for a video) min, max, mean, std, count and the :data:`QUANTILES`."""
    a = np.asarray(a, dtype=np.float64)
    if video:
        a = a.reshape(-1, a.shape[-1]) / 255.0           # (steps * H * W, 3)
    axis = 0
    stats = {"min": a.min(axis), "max": a.max(axis), "mean": a.mean(axis), "std": a.std(axis)}
    stats.update({f"q{int(q * 100):02d}": np.quantile(a, q, axis=axis) for q in QUANTILES})
    if video:
        stats = {k: v.reshape(-1, 1, 1) for k, v in stats.items()}
    out = {k: np.asarray(v).tolist() for k, v in stats.items()}
    out["count"] = [int(a.shape[0])]
    return out


# ----------------------------------------------------------------------------- video
def write_video(path: Path, frames: np.ndarray, fps: float = CONTROL_HZ, crf: int = VIDEO_CRF) -> None:
    """(N, H, W, 3) uint8 frames -> an H.264 mp4 whose frame i is shown at i / fps s (PyAV)."""
    av = _require("av")
    from fractions import Fraction

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(VIDEO_CODEC, rate=Fraction(int(round(fps)), 1))
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = VIDEO_PIX_FMT
        stream.options = {"crf": str(crf), "g": "2"}     # short GOP: cheap seeks to any episode
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
        out.mux(stream.encode(None))


def read_video(path: Path, fps: float) -> dict[int, np.ndarray]:
    """Every frame of an mp4 by frame number (round(presentation time * fps)): (H, W, 3) uint8."""
    av = _require("av")
    frames = {}
    with av.open(str(path)) as src:
        stream = src.streams.video[0]
        for frame in src.decode(stream):
            frames[int(round(float(frame.pts * stream.time_base) * fps))] = frame.to_ndarray(format="rgb24")
    return frames


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two uint8 image stacks, dB (inf when identical)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


# ----------------------------------------------------------------------------- export
def _column(pa, a: np.ndarray):
    """A numpy (N, *shape) array as an Arrow column: scalars for shape (1,), (nested) fixed-size
    lists otherwise, as LeRobot's ``datasets`` features store them."""
    if a.ndim == 2 and a.shape[1] == 1:
        return pa.array(a[:, 0])
    arr = pa.array(np.ascontiguousarray(a).reshape(-1))
    for n in reversed(a.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, int(n))
    return arr


def export_lerobot(src, dst, overwrite: bool = False, crf: int = VIDEO_CRF) -> dict:
    """Write the forcediff buffer ``src`` as a LeRobotDataset v3.0 folder ``dst``.

    Returns:
        ``info.json``'s content.
    """
    pa, pq = _require("pyarrow"), _require("pyarrow.parquet")
    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        if not overwrite:
            raise ConversionError(f"{dst} already exists and is not empty (pass --overwrite)")
        shutil.rmtree(dst)
    buf = ReplayBuffer.open(src)
    try:
        missing = [ft.key for ft in FEATURES.values() if ft.key not in buf.keys]
        if missing:
            raise ConversionError(f"{src}: buffer has no key(s) {missing}; a LeRobot export needs "
                                  f"{[ft.key for ft in FEATURES.values()]}")
        fps = CONTROL_HZ
        n_ep, n = buf.n_episodes, buf.n_steps
        starts, lengths = buf.episode_starts, buf.episode_lengths()
        episode_index = np.repeat(np.arange(n_ep, dtype=np.int64), lengths)
        frame_index = np.arange(n, dtype=np.int64) - np.repeat(starts, lengths)
        data = {name: buf[ft.key] for name, ft in FEATURES.items()}
        columns = {name: _column(pa, a) for name, a in data.items() if name != VIDEO_FEATURE}
        columns.update({"timestamp": pa.array((frame_index / fps).astype(np.float32)),
                        "frame_index": pa.array(frame_index), "episode_index": pa.array(episode_index),
                        "index": pa.array(np.arange(n, dtype=np.int64)),
                        "task_index": pa.array(np.zeros(n, dtype=np.int64))})
        loc = {"chunk_index": 0, "file_index": 0}
        data_path = dst / DATA_PATH.format(**loc)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), data_path)
        write_video(dst / VIDEO_PATH.format(video_key=VIDEO_FEATURE, **loc), data[VIDEO_FEATURE], fps, crf)
        ends = starts + lengths
        episodes = {
            "episode_index": pa.array(np.arange(n_ep, dtype=np.int64)),
            "tasks": pa.array([[TASK]] * n_ep, type=pa.list_(pa.string())),
            "length": pa.array(lengths.astype(np.int64)),
            "data/chunk_index": pa.array(np.zeros(n_ep, np.int64)),
            "data/file_index": pa.array(np.zeros(n_ep, np.int64)),
            "dataset_from_index": pa.array(starts.astype(np.int64)),
            "dataset_to_index": pa.array(ends.astype(np.int64)),
            f"videos/{VIDEO_FEATURE}/chunk_index": pa.array(np.zeros(n_ep, np.int64)),
            f"videos/{VIDEO_FEATURE}/file_index": pa.array(np.zeros(n_ep, np.int64)),
            f"videos/{VIDEO_FEATURE}/from_timestamp": pa.array(starts / fps),
            f"videos/{VIDEO_FEATURE}/to_timestamp": pa.array(ends / fps),
            "meta/episodes/chunk_index": pa.array(np.zeros(n_ep, np.int64)),
            "meta/episodes/file_index": pa.array(np.zeros(n_ep, np.int64)),
            EPISODE_META: pa.array([json.dumps(buf.episode_meta(i)) for i in range(n_ep)]),
        }
        ep_path = dst / EPISODES_PATH.format(**loc)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(episodes), ep_path)
        pd = _require("pandas")     # LeRobot reads the task table with pandas: index = task string
        pd.DataFrame({"task_index": [0]}, index=[TASK]).to_parquet(dst / "meta" / "tasks.parquet")
        stats = {name: feature_stats(a, video=name == VIDEO_FEATURE) for name, a in data.items()}
        for name, a in (("timestamp", frame_index / fps), ("frame_index", frame_index),
                        ("episode_index", episode_index), ("index", np.arange(n)),
                        ("task_index", np.zeros(n))):
            stats[name] = feature_stats(np.asarray(a)[:, None])
        (dst / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": "forcediff_cabinet",
                "total_episodes": n_ep, "total_frames": n, "total_tasks": 1, "chunks_size": 1000,
                "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": int(fps), "splits": {"train": f"0:{n_ep}"},
                "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": feature_info(fps)}
        (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        return info
    finally:
        buf.close()


# ----------------------------------------------------------------------------- import
def _numpy(col, shape: tuple[int, ...], dtype) -> np.ndarray:
    """An Arrow column of (nested) lists or scalars -> (N, *shape) numpy."""
    col = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    n = len(col)
    while hasattr(col, "flatten") and (hasattr(col.type, "value_type")):
        col = col.flatten()
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype).reshape(n, *shape)


def import_lerobot(src, dst, overwrite: bool = False) -> ReplayBuffer:
    """Read a LeRobotDataset v3.0 folder ``src`` (with :data:`FEATURES`) into a new forcediff
    buffer ``dst``; episodes exported by forcediff get their records (seed, outcome) back.

    Returns:
        The new buffer, open for appending (close it when done).
    """
    pq = _require("pyarrow.parquet")
    src = Path(src)
    info_path = src / "meta" / "info.json"
    if not info_path.is_file():
        raise ConversionError(f"{src} is not a LeRobotDataset: {info_path} is missing")
    info = json.loads(info_path.read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ConversionError(f"{info_path}: codebase_version {info.get('codebase_version')!r}; "
                              "only LeRobotDataset v3.x is read (convert older ones with LeRobot first)")
    features, fps = info.get("features", {}), float(info["fps"])
    missing = [name for name in FEATURES if name not in features]
    if missing:
        raise ConversionError(f"{info_path}: no feature(s) {missing}; forcediff needs "
                              f"{ {n: ft.key for n, ft in FEATURES.items()} }")
    for name, ft in FEATURES.items():
        if tuple(features[name]["shape"]) != ALL_FIELDS[ft.key].shape:
            raise ConversionError(f"{info_path}: feature {name!r} has shape {features[name]['shape']}, "
                                  f"forcediff's {ft.key!r} needs {list(ALL_FIELDS[ft.key].shape)}")
    if features[VIDEO_FEATURE]["dtype"] != "video":
        raise ConversionError(f"{info_path}: {VIDEO_FEATURE!r} is stored as "
                              f"{features[VIDEO_FEATURE]['dtype']}, only video features are read")
    if abs(fps - CONTROL_HZ) > 1e-9:
        raise ConversionError(f"{info_path}: fps {fps:g}, forcediff's control rate is {CONTROL_HZ:g} Hz")
    episodes = pq.read_table(sorted((src / "meta" / "episodes").glob("*/*.parquet"))).to_pylist()
    episodes.sort(key=lambda e: e["episode_index"])
    tables = {}
    videos: dict[tuple[int, int], dict[int, np.ndarray]] = {}
    with new_buffer(dst, overwrite) as out:
        for ep in episodes:
            d = (int(ep["data/chunk_index"]), int(ep["data/file_index"]))
            if d not in tables:
                t = pq.read_table(src / info["data_path"].format(chunk_index=d[0], file_index=d[1]))
                idx = t.column("index").to_numpy()
                tables[d] = (t, {int(v): i for i, v in enumerate(idx)})
            t, row_of = tables[d]
            rows = [row_of[i] for i in range(int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))]
            part = t.take(rows)
            arrays = {ft.key: _numpy(part.column(name), ALL_FIELDS[ft.key].shape, ALL_FIELDS[ft.key].dtype)
                      for name, ft in FEATURES.items() if name != VIDEO_FEATURE}
            vid = f"videos/{VIDEO_FEATURE}/"
            v = (int(ep[vid + "chunk_index"]), int(ep[vid + "file_index"]))
            if v not in videos:
                path = info["video_path"].format(video_key=VIDEO_FEATURE, chunk_index=v[0], file_index=v[1])
                videos[v] = read_video(src / path, fps)
            first = int(round(float(ep[vid + "from_timestamp"]) * fps))
            ts = _numpy(part.column("timestamp"), (), np.float64)
            try:
                arrays["camera"] = np.stack([videos[v][first + int(round(s * fps))] for s in ts])
            except KeyError as e:
                raise ConversionError(f"{src}: episode {ep['episode_index']}: no video frame {e} in "
                                      f"{VIDEO_FEATURE} file {v}") from e
            meta = json.loads(ep[EPISODE_META]) if ep.get(EPISODE_META) else {
                "source": "lerobot", "source_path": str(src.resolve()),
                "source_episode": int(ep["episode_index"]),
                "tasks": list(ep.get("tasks") or [])}
            meta.pop("length", None)
            out.add_episode(arrays, meta=meta)
    return out
