"""Data: zarr replay buffer, sequence sampler, normaliser and datasets (raw schema tensors)."""

from forcediff.data.normalizer import Normalizer

__all__ = ["Normalizer"]
