"""Data: zarr replay buffer, sequence sampler, normaliser and datasets (raw schema tensors)."""

from forcediff.data.normalizer import Normalizer
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError

__all__ = ["Normalizer", "ReplayBuffer", "ReplayBufferError"]
