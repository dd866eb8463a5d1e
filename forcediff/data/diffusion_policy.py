"""Import a Diffusion Policy replay buffer (``real-stanford/diffusion_policy`` layout) into a
forcediff replay buffer.

Source layout (zarr v2, as Diffusion Policy's ``ReplayBuffer`` writes it)::

    SRC.zarr/data/<key>           (n_steps_total, ...) per key, episodes concatenated
    SRC.zarr/meta/episode_ends    (n_episodes,) exclusive end step of each episode

A key mapping names, for each forcediff schema key (:data:`forcediff.schema.ALL_FIELDS`),
the source key it comes from; keys absent from the mapping are looked up under their own
name. A schema key the source lacks is refused, naming it, unless the mapping zero-fills it:
only the maskable modalities (:data:`forcediff.modalities.MASKABLE`: wrench,
tactile) can be zero-filled, and every imported episode records them in its
``zero_filled`` meta entry, so training refuses a policy that would see them
(:func:`forcediff.workspace.training_data.check_zero_filled`).

Values are converted at the boundary: floats are cast to the schema's float32, camera
frames of another size are resized to 128 x 128 (area interpolation); any other shape or
dtype difference is an error naming the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from forcediff.data.conversion import ConversionError, new_buffer
from forcediff.data.replay_buffer import ReplayBuffer
from forcediff.modalities import MASKABLE
from forcediff.schema import ALL_FIELDS, OBS_FIELDS

SOURCE_NAME = "diffusion_policy"
"""The ``source`` entry of imported episodes' meta."""
ZERO_FILLED = "zero_filled"
"""Episode meta entry listing the schema keys that were zero-filled on import."""


def parse_mapping(items: Iterable[str]) -> dict[str, str]:
    """``["camera=camera_0", "tcp_pose=robot_eef_pose"]`` -> ``{"camera": "camera_0", ...}``,
    schema key first; an unknown schema key is an error naming it."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConversionError(f"mapping {item!r} is not SCHEMA_KEY=SOURCE_KEY")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in ALL_FIELDS:
            raise ConversionError(f"mapping {item!r}: {k!r} is not a schema key ({list(ALL_FIELDS)})")
        out[k] = v
    return out


def _convert(key: str, a: np.ndarray, src_key: str) -> np.ndarray:
    """One source array (T, ...) -> the schema's shape and dtype for ``key``."""
    f = ALL_FIELDS[key]
    a = np.asarray(a)
    if f.dtype == np.uint8 and a.dtype != np.uint8:
        raise ConversionError(f"source key {src_key!r} (for {key!r}): dtype {a.dtype}, "
                              f"{key} needs uint8 images")
    if f.dtype.kind == "f" and a.dtype.kind not in "fiu":
        raise ConversionError(f"source key {src_key!r} (for {key!r}): dtype {a.dtype} is not numeric")
    if key == "camera" and a.ndim == 4 and a.shape[-1] == 3 and a.shape[1:] != f.shape:
        import cv2

        a = np.stack([cv2.resize(x, f.shape[1::-1], interpolation=cv2.INTER_AREA) for x in a])
    if a.shape[1:] != f.shape:
        raise ConversionError(f"source key {src_key!r} (for {key!r}): per-step shape {a.shape[1:]}, "
                           f"the schema wants {f.shape} ({f.doc}, {f.unit})")
    return a.astype(f.dtype, copy=False)


def import_diffusion_policy(src, dst, mapping: Mapping[str, str] | None = None,
                            zero_fill: Iterable[str] = (), overwrite: bool = False) -> ReplayBuffer:
    """Convert the Diffusion Policy buffer ``src`` into a new forcediff buffer at ``dst``.

    Args:
        src: zarr v2 directory with ``data/<key>`` and ``meta/episode_ends``.
        dst: new forcediff replay buffer directory (zarr v3).
        mapping: schema key -> source key (default: the schema key's own name).
        zero_fill: schema keys the source lacks, written as zeros (wrench / tactile only).
        overwrite: replace an existing ``dst``.

    Returns:
        The new buffer, open for appending (close it when done).
    """
    import zarr

    src = Path(src)
    mapping = dict(mapping or {})
    zero_fill = tuple(zero_fill)
    bad = [k for k in zero_fill if k not in MASKABLE]
    if bad:
        raise ConversionError(f"cannot zero-fill {bad}: only the maskable modalities {list(MASKABLE)} "
                           "can be zero-filled (a policy that masks them can still be trained)")
    try:
        root = zarr.open_group(str(src), mode="r", zarr_format=2)
        data, ends = root["data"], np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    except Exception as e:  # noqa: BLE001 - zarr raises several types
        raise ConversionError(f"{src} is not a Diffusion Policy replay buffer (zarr v2 group with data/ and "
                           f"meta/episode_ends): {e}") from e
    sources = {}
    for key in ALL_FIELDS:
        name = mapping.get(key, key)
        if key in zero_fill:
            if key in mapping:
                raise ConversionError(f"schema key {key!r} is both mapped (to {name!r}) and zero-filled")
            continue
        if name not in data:
            hint = f" or zero-fill it (--zero-fill {key})" if key in MASKABLE else ""
            raise ConversionError(f"{src}: source has no key {name!r} for schema key {key!r} "
                               f"({ALL_FIELDS[key].doc}); map it (--map {key}=SOURCE_KEY){hint}. "
                               f"Source keys: {sorted(data.keys())}")
        if data[name].shape[0] != (ends[-1] if len(ends) else 0):
            raise ConversionError(f"{src}: data/{name} has {data[name].shape[0]} steps, meta/episode_ends "
                               f"ends at {ends[-1] if len(ends) else 0}")
        sources[key] = name
    with new_buffer(dst, overwrite) as out:
        start = 0
        for i, end in enumerate(ends):
            arrays = {k: _convert(k, data[n][start:end], n) for k, n in sources.items()}
            T = int(end - start)
            for k in zero_fill:
                arrays[k] = np.zeros((T, *OBS_FIELDS[k].shape), OBS_FIELDS[k].dtype)
            out.add_episode(arrays, meta={"source": SOURCE_NAME, "source_path": str(src.resolve()),
                                          "source_episode": i, ZERO_FILLED: list(zero_fill),
                                          "mapping": {k: sources[k] for k in sources}})
            start = int(end)
    return out
