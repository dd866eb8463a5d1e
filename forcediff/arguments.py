"""Checks of scalar arguments that users type (Hydra overrides such as ``n_scenes=abc`` arrive
as strings, ``max_steps=1.5`` as floats): a wrong value fails at once with an error naming the
key, never as a ``TypeError`` from deep inside a loop."""

from __future__ import annotations

import numbers


def checked_int(key: str, value, minimum: int | None = None, *, optional: bool = False,
                error: type[Exception] = ValueError, hint: str = "") -> int | None:
    """``value`` as an int, or raise ``error`` naming ``key``.

    Args:
        key: the argument's name as the user writes it (``n_scenes``, ``task.n_demos``).
        value: an int (bools and non-integral floats are refused), or None when ``optional``.
        minimum: smallest allowed value.
        optional: None is allowed (and returned).
        error: the exception class to raise (the calling module's own error type).
        hint: appended to the message (what the key means, e.g. ``"null = 120 s"``).
    """
    if value is None and optional:
        return None
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not ok and isinstance(value, float) and value.is_integer():
        value, ok = int(value), True
    what = "an integer" + (" or null" if optional else "")
    if not ok:
        raise error(f"{key} must be {what}, got {value!r}" + (f" ({hint})" if hint else ""))
    if minimum is not None and value < minimum:
        raise error(f"{key} must be >= {minimum}, got {value}" + (f" ({hint})" if hint else ""))
    return int(value)
