"""Bounded parsing of stored configs: what a file's config may cost is checked before it is
parsed into objects, so a hostile or damaged file is one clear error in milliseconds, never a
minute of YAML alias expansion, a RecursionError or a ValueError from Python's int parser.

Applies to the ``config_yaml`` of a ``.pt`` checkpoint, an export's ``config.json`` and the
JSON header of its ``model.safetensors``. Limits (far above what forcediff writes: a training
config is about 5 KB, 6 levels deep, ~300 nodes; a paper-scale safetensors header ~60 KB):

* :data:`MAX_CONFIG_BYTES` bytes of text;
* :data:`MAX_DEPTH` levels of nesting;
* :data:`MAX_NODES` scalars and containers after YAML aliases are expanded (an alias costs what
  its anchor's node costs, so a "billion laughs" bomb of a few KB is counted, not built);
* :data:`MAX_NUMBER_CHARS` characters in a number.

Every violation raises :class:`StoredConfigError` (a ``ValueError``) naming the file and the
limit; callers turn it into their own error type (e.g. ``CheckpointError``).
"""

from __future__ import annotations

import json
import re

import numpy as np

MAX_CONFIG_BYTES: int = 4 * 1024 * 1024
"""Largest stored config text, bytes (a paper-scale safetensors header is ~60 KB)."""
MAX_DEPTH: int = 64
"""Deepest nesting of mappings and lists (forcediff writes at most ~6 levels)."""
MAX_NODES: int = 20_000
"""Most scalars + containers of a YAML document after alias expansion (a training config has
~300; building 20,000 config nodes takes OmegaConf about a second)."""
MAX_NUMBER_CHARS: int = 100
"""Longest number literal, characters (float64 needs < 30; Python refuses ints > 4300 digits)."""

_NUMBER = re.compile(r"[-+]?(\d[\d_]*)?(\.[\d_]*)?([eE][-+]?\d+)?")
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_YAML_SINGLE_QUOTED = re.compile(rb"'(?:[^']|'')*'")


class StoredConfigError(ValueError):
    """A stored config exceeds what forcediff will parse (size, depth, nodes, number length)."""


def _check_size(text: str | bytes, source: str) -> None:
    if len(text) > MAX_CONFIG_BYTES:
        raise StoredConfigError(f"{source}: {len(text)} bytes, more than the {MAX_CONFIG_BYTES} a stored "
                                "config may hold")


def json_depth(raw: bytes) -> int:
    """Deepest nesting of ``[`` / ``{`` in JSON text, brackets inside strings ignored (one
    vectorised pass; no parsing)."""
    stripped = _JSON_STRING.sub(b'""', raw)
    a = np.frombuffer(stripped, dtype=np.uint8)
    step = np.isin(a, (ord("["), ord("{"))).astype(np.int32) - np.isin(a, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def _bounded_number(source: str):
    def parse(kind):
        def f(s: str):
            if len(s) > MAX_NUMBER_CHARS:
                raise StoredConfigError(f"{source}: a number of {len(s)} characters (more than "
                                        f"{MAX_NUMBER_CHARS}: not a value forcediff writes)")
            return kind(s)
        return f
    return parse(int), parse(float)


def _refuse_constant(source: str):
    def f(name: str):
        raise StoredConfigError(f"{source}: holds {name}, which is not JSON (forcediff writes finite "
                                "numbers)")
    return f


def load_json_bounded(raw: bytes | str, source: str):
    """``json.loads`` of stored JSON after the size and depth checks, with number literals of
    at most :data:`MAX_NUMBER_CHARS` characters and no ``NaN`` / ``Infinity``.

    Raises:
        StoredConfigError: a limit is exceeded or a non-JSON constant appears (naming ``source``).
        json.JSONDecodeError, UnicodeDecodeError: the text is not JSON.
    """
    raw = raw.encode() if isinstance(raw, str) else bytes(raw)
    _check_size(raw, source)
    depth = json_depth(raw)
    if depth > MAX_DEPTH:
        raise StoredConfigError(f"{source}: nested {depth} levels deep, more than the {MAX_DEPTH} a stored "
                                "config may be")
    parse_int, parse_float = _bounded_number(source)
    return json.loads(raw.decode("utf-8"), parse_int=parse_int, parse_float=parse_float,
                      parse_constant=_refuse_constant(source))


def check_yaml_cost(text: str, source: str) -> None:
    """Refuse YAML whose size, nesting, node count after alias expansion or number length
    exceeds the limits, from the parser's event stream (nothing is composed or expanded).

    Raises:
        StoredConfigError: naming ``source`` and the limit.
        yaml.YAMLError: the text is not YAML.
    """
    import yaml

    _check_size(text, source)
    sizes: dict[str, int] = {}                      # anchor -> node count of its node, expanded
    opened: list[tuple[int, str | None]] = []       # open containers: (count at their start, anchor)
    count = 0                                       # nodes so far, every alias expanded

    def add(n: int) -> None:
        nonlocal count
        count += n
        if count > MAX_NODES:
            raise StoredConfigError(f"{source}: more than {MAX_NODES} values once its YAML aliases are "
                                    "expanded (an alias bomb?); refused before building it")

    # flow nesting ([[[...) is counted before any parser sees it: PyYAML's own scanner is
    # quadratic in it and libyaml stops at its own depth limit with a message of its own
    depth = json_depth(_YAML_SINGLE_QUOTED.sub(b"''", text.encode()))
    if depth > MAX_DEPTH:
        raise StoredConfigError(f"{source}: nested {depth} levels deep, more than the {MAX_DEPTH} a stored "
                                "config may be")
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml when present: faster
    for ev in yaml.parse(text, Loader=loader):
        if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            opened.append((count, ev.anchor))
            add(1)
            if len(opened) > MAX_DEPTH:
                raise StoredConfigError(f"{source}: nested more than {MAX_DEPTH} levels deep, more than a "
                                        "stored config may be")
        elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            start, anchor = opened.pop()
            if anchor is not None:
                sizes[anchor] = count - start
        elif isinstance(ev, yaml.ScalarEvent):
            if not ev.style and len(ev.value) > MAX_NUMBER_CHARS and _NUMBER.fullmatch(ev.value):  # plain
                raise StoredConfigError(f"{source}: a number of {len(ev.value)} characters (more than "
                                        f"{MAX_NUMBER_CHARS}: not a value forcediff writes)")
            if ev.anchor is not None:
                sizes[ev.anchor] = 1
            add(1)
        elif isinstance(ev, yaml.AliasEvent):
            add(sizes.get(ev.anchor, 1))
