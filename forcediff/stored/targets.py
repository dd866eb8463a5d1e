"""What a config read from a checkpoint or an exported policy may build: an explicit registry.

A checkpoint or export is untrusted input: it may come from a colleague, a download or an
attacker. Its stored config (the policy block, the training task's ``env`` and ``agent``) can
therefore only name ``_target_``\\ s that are *registered* here, looked up by their exact string.
Nothing is imported from the string and no module attribute is walked (Hydra's ``_locate``
would resolve ``forcediff.schema.np.savetxt`` to ``numpy.savetxt``), and the config is built
by :func:`build_stored`, not by Hydra: no ``_partial_``, ``_args_``, ``_recursive_`` or
``_convert_`` keys, no ``${...}`` interpolations, only plain values (str, int, float, bool,
None, lists, str-keyed dicts) and nested registered ``_target_`` blocks.

Registered by the library (what ``train.py`` and ``eval.py`` themselves write):
:data:`BUILTIN_TARGETS`. A researcher's own class or factory is added with one call::

    import forcediff

    @forcediff.register_target
    class MyEnv: ...

    # or: forcediff.register_target(MyEnv)                  -> "mylab.envs.MyEnv"
    #     forcediff.register_target(make_env, name="lab.env") -> under an explicit name

Configs a user types (the command line, ``conf/``) stay free: Hydra builds them as usual.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping

BUILTIN_TARGETS: tuple[str, ...] = (
    "forcediff.model.policy.DiffusionPolicy",
    "forcediff.sim.env.CabinetEnv",
    "forcediff.sim.expert.ScriptedExpert",
    "forcediff.workspace.evaluate.policy_agent",
)
"""Every ``_target_`` the library writes into a checkpoint, export or evaluation spec."""

TARGET_KEY = "_target_"
_PLAIN_SCALARS = (str, int, float, bool, type(None))
_REGISTRY: dict[str, Callable[..., Any]] = {}


class TargetError(ValueError):
    """A stored config names an unregistered ``_target_`` or holds something that is not plain
    data. ``key`` is the offending key path (it starts with the caller's ``source``, e.g. the
    file), ``reason`` what is wrong with it."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}")
        self.key, self.reason = key, reason


def register_target(obj: Callable[..., Any] | None = None, *, name: str | None = None):
    """Allow configs read from checkpoints and exports to build ``obj`` (a class or function).

    Args:
        obj: the callable; ``name`` defaults to ``f"{obj.__module__}.{obj.__qualname__}"``,
            the string Hydra configs name it by.
        name: register under this ``_target_`` string instead.

    Returns:
        ``obj`` itself, so this works as a decorator (``@register_target`` or
        ``@register_target(name="lab.MyEnv")``).

    Raises:
        TargetError: ``obj`` is not callable, or ``name`` is already registered for another object.
    """
    if obj is None:
        return lambda o: register_target(o, name=name)
    if not callable(obj):
        raise TargetError("register_target", f"{obj!r} is not a class or function")
    key = name or f"{obj.__module__}.{obj.__qualname__}"
    if not isinstance(key, str) or not key:
        raise TargetError("register_target", f"name must be a non-empty string, got {key!r}")
    have = _REGISTRY.get(key)
    if have is not None and have is not obj:
        raise TargetError("register_target", f"{key!r} is already registered for {have!r}")
    _REGISTRY[key] = obj
    return obj


def registered_targets() -> list[str]:
    """Every ``_target_`` string a stored config may name (built-in and registered)."""
    return sorted(set(BUILTIN_TARGETS) | set(_REGISTRY))


def resolve_target(name: Any, key: str = TARGET_KEY) -> Callable[..., Any]:
    """The registered object for the ``_target_`` string ``name``.

    A built-in is imported from its own fixed module path (one dictionary lookup in that
    module's namespace, never an attribute walk driven by the string).

    Raises:
        TargetError: ``name`` is not registered, naming ``key``.
    """
    if isinstance(name, str) and name in _REGISTRY:
        return _REGISTRY[name]
    if isinstance(name, str) and name in BUILTIN_TARGETS:
        module, attr = name.rsplit(".", 1)
        obj = vars(importlib.import_module(module))[attr]
        _REGISTRY[name] = obj
        return obj
    raise TargetError(key, f"{name!r} is not a registered target; a config read from a checkpoint or "
                           f"export may only build {registered_targets()} (add your own with "
                           "forcediff.register_target(cls))")


@dataclass(frozen=True)
class _Call:
    """A resolved ``_target_`` node: the object and its (already checked) arguments."""

    fn: Callable[..., Any]
    kwargs: dict[str, Any]


def check_stored(node: Any, key: str = "config") -> Any:
    """Check a stored config tree and resolve its targets, without building anything.

    Returns:
        A tree of plain values in which every ``_target_`` dict is replaced by a resolved node
        (picklable: worker processes receive the objects by reference, not strings to import).

    Raises:
        TargetError: naming the first offending key — an unregistered or non-string
        ``_target_``, any other ``_``-prefixed Hydra key, an interpolation, a non-str dict key
        or a value that is not plain data.
    """
    if isinstance(node, Mapping):
        out: dict[str, Any] = {}
        for k, v in node.items():
            if not isinstance(k, str):
                raise TargetError(key, f"dict key {k!r} is not a string")
            if k.startswith("_") and k.endswith("_") and k != TARGET_KEY:
                raise TargetError(f"{key}.{k}", "Hydra's special keys are not accepted in a stored config "
                                                 f"(only {TARGET_KEY})")
            if k != TARGET_KEY:
                out[k] = check_stored(v, f"{key}.{k}")
        if TARGET_KEY in node:
            return _Call(resolve_target(node[TARGET_KEY], f"{key}.{TARGET_KEY}"), out)
        return out
    if isinstance(node, (list, tuple)):
        return [check_stored(v, f"{key}[{i}]") for i, v in enumerate(node)]
    if type(node) not in _PLAIN_SCALARS:
        raise TargetError(key, f"{type(node).__name__} is not a plain value")
    if isinstance(node, str) and "${" in node:
        raise TargetError(key, f"{node[:80]!r} is an interpolation; stored configs hold resolved values only")
    return node


def _build(node: Any, extra: Mapping[str, Any] | None = None) -> Any:
    if isinstance(node, _Call):
        return node.fn(**{k: _build(v) for k, v in node.kwargs.items()}, **(extra or {}))
    if isinstance(node, dict):
        return {k: _build(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_build(v) for v in node]
    return node


@dataclass(frozen=True)
class StoredSpec:
    """A checked ``_target_`` block from a checkpoint or export, callable like a factory:
    ``StoredSpec(block, "file.pt: task.env")(**kwargs)`` builds it (kwargs go to the top call).

    It is checked when made (so a bad block fails in the parent process, naming ``source``)
    and picklable, so evaluation workers receive it ready to call.
    """

    block: Mapping[str, Any]
    source: str

    def __post_init__(self):
        if not isinstance(self.block, Mapping) or TARGET_KEY not in self.block:
            raise TargetError(self.source, f"expected a {TARGET_KEY} block, got {str(self.block)[:200]}")
        object.__setattr__(self, "_tree", check_stored(self.block, self.source))

    def __call__(self, **kwargs):
        return _build(self._tree, kwargs)


def build_stored(block: Mapping[str, Any], source: str = "config", **kwargs) -> Any:
    """Check ``block`` (see :func:`check_stored`) and build it; ``kwargs`` go to the top call.

    ``source`` names the block in errors, e.g. ``"runs/a/latest.pt: policy"``.
    """
    return StoredSpec(block, source)(**kwargs)
