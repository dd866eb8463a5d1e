"""Helpers for tests and the reliability cases (``tests/``, ``experiments/reliability/``), not
used by the library itself: forked second processes and a small tmpfs (:mod:`.processes`),
zarr file writes that fail on cue (:mod:`.faults`) and a process that appends to a replay buffer
until told to stop (:mod:`.buffers`). Nothing else in the package imports this room."""
