"""forcediff: force-informed diffusion policies for retrieval in dense, movable clutter."""

from forcediff.version import __version__  # noqa: F401  (forcediff.__version__)


def load_policy(path, device="cpu", expect=None):
    """Load a trained :class:`~forcediff.model.policy.DiffusionPolicy` (EMA weights): from an
    export folder (``config.json`` + ``model.safetensors``, see :func:`save_policy`) or a
    ``.pt`` checkpoint written by ``train.py``. Nothing in either is unpickled or imported by
    name; unreadable or changed files raise ``CheckpointError`` naming the path, and so does a
    stored policy that is not of the class ``expect`` (when given; checked before building).
    See :func:`forcediff.workspace.export.load_policy`."""
    from forcediff.workspace.export import load_policy as _load

    return _load(path, device=device, expect=expect)


def save_policy(policy, path, dtype="float32", env=None, source=None, weights="ema"):
    """Export ``policy`` pickle-free to the folder ``path``: ``config.json`` +
    ``model.safetensors`` (``dtype="bfloat16"`` halves it, ``"int8"`` quarters it); ``weights``
    (``"ema"`` or ``"model"``) is recorded in ``config.json``. The policy's own format: see
    :func:`forcediff.model.export.save_policy` (``policy.save_pretrained(path)`` writes the same)."""
    from forcediff.model.export import save_policy as _save

    return _save(policy, path, dtype=dtype, env=env, source=source, weights=weights)


def register_target(obj=None, *, name=None):
    """Allow configs read from checkpoints and exports to build ``obj`` (your own policy, env or
    agent class, or a factory function); usable as a decorator. Configs you type are not
    restricted. See :mod:`forcediff.stored.targets`."""
    from forcediff.stored.targets import register_target as _register

    return _register(obj, name=name)
