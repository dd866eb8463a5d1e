"""Data: zarr replay buffer, sequence sampler, normaliser and datasets (raw schema tensors)."""

from forcediff.data.dataset import BatchLoader, SequenceDataset, StreamingLoader
from forcediff.data.normalizer import Normalizer
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError
from forcediff.data.sampler import BatchSampler, SequenceSampler, split_episodes

__all__ = ["BatchLoader", "BatchSampler", "Normalizer", "ReplayBuffer", "ReplayBufferError",
           "SequenceDataset", "SequenceSampler", "StreamingLoader", "split_episodes"]
