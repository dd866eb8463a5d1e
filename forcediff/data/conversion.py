"""What every dataset converter shares: the error a refused conversion raises and the guard
that leaves no half-written buffer behind. The converters (:mod:`forcediff.data.lerobot`,
:mod:`forcediff.data.diffusion_policy`) and their command line (:mod:`forcediff.data.convert`)
import it; it imports none of them."""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError


class ConversionError(ReplayBufferError):
    """A source cannot be converted (missing key, incompatible shape or dtype); the message
    names the key or file at fault."""


@contextlib.contextmanager
def new_buffer(dst, overwrite: bool = False):
    """A new replay buffer at ``dst`` for the block to fill; deleted again if the block fails,
    so a refused conversion leaves no half-written dataset."""
    out = ReplayBuffer.create(dst, overwrite=overwrite)
    try:
        yield out
    except BaseException:
        out.close()
        shutil.rmtree(Path(dst), ignore_errors=True)
        raise
