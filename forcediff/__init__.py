"""forcediff: force-informed diffusion policies for retrieval in dense, movable clutter."""

__version__ = "0.1.0"


def load_policy(path, device="cpu"):
    """Load a trained :class:`~forcediff.model.policy.DiffusionPolicy` (EMA weights) from a
    checkpoint written by ``train.py``. See :mod:`forcediff.workspace.checkpoint`."""
    from forcediff.workspace.checkpoint import load_policy as _load

    return _load(path, device=device)
