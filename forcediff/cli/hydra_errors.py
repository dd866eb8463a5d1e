"""Hydra's own errors as one line: what a mistyped command line gets before forcediff runs.

Hydra reports a wrong override (``training.lr=abc``, ``seed=abc``, an unknown key such as
``training.lrr=1``, a group option that does not exist, an unparsable value) in 6–8 lines
with advice that does not apply here (``+key`` appends a key the typed schema then refuses
anyway; ``+scale`` for eval, which has no ``scale`` group). :func:`run_hydra_main` runs a
``@hydra.main`` function so that those errors end the command with one ``error: ...`` line
and :data:`~forcediff.cli.USER_ERROR_EXIT`, naming the override, the key and (for an unknown
key) the nearest known one. An output folder argument (``run_dir=``, ``out=``) that names an
existing file is refused the same way before Hydra tries to create it.

Errors raised inside the command itself are left to :func:`forcediff.cli.exit_on_user_error`
(user errors) or keep their traceback (bugs). ``HYDRA_FULL_ERROR=1`` still gives Hydra's full
traceback.
"""

from __future__ import annotations

import difflib
import os
import sys
from pathlib import Path
from typing import Callable

_DROP = ("To append to your", "full_key:", "reference_type=", "object_type=", "Config search path",
         "provider=", "See https://", "Set the environment variable HYDRA_FULL_ERROR")

def known_keys(config_name: str) -> list[str]:
    """Every dotted key of the command's composed config (no overrides), for suggestions."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from forcediff.cli import CONF_DIR

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = OmegaConf.to_container(compose(config_name=config_name), resolve=False)
    except Exception:  # noqa: BLE001 - a suggestion is optional
        return []
    finally:
        GlobalHydra.instance().clear()
    out: list[str] = []

    def walk(node, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                out.append(prefix + str(k))
                walk(v, f"{prefix}{k}.")

    walk(cfg, "")
    return out


def error_line(err: BaseException, config_name: str, program: str) -> str:
    """One line for a Hydra composition error ``err`` of ``program`` (``"train.py"``)."""
    cause = err.__cause__
    text = str(err) + ("\n" + str(cause) if cause is not None else "")
    lines = [s.strip() for s in text.splitlines() if s.strip() and not s.strip().startswith(_DROP)]
    full_key = getattr(cause, "full_key", None)
    first = lines[0] if lines else type(err).__name__
    if first.startswith("Could not override '") and "No match in the defaults list" in first:
        key = first.split("'")[1]
        return (f"{program} has no setting or config group '{key}'; its settings and groups: "
                f"{program} --help")
    if first.startswith("Could not override '") and full_key:
        near = difflib.get_close_matches(full_key, known_keys(config_name), n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        return f"{program} has no setting '{full_key}'{hint}; its settings: {program} --help"
    if first.startswith("Error merging override "):
        override = first.removeprefix("Error merging override ")
        return f"{override}: " + "; ".join(lines[1:]) if len(lines) > 1 else first
    if "Available options in" in text:
        options = [s for s in lines if not s.startswith(("In '", "Available options"))]
        missing = first.split("Could not find ", 1)[-1]
        return f"{program}: no config {missing}; available: {', '.join(options)}"
    override = getattr(err, "override", None)
    if override:                                  # OverrideParseException
        return f"{override}: not a valid override ({'; '.join(lines)})"
    return "; ".join(lines)


def check_output_folders(argv: list[str], keys: tuple[str, ...]) -> None:
    """Refuse ``KEY=PATH`` arguments (``keys``, e.g. ``("run_dir", "out")``) whose path, or a
    parent of it, is an existing file: the command writes a folder there. One line, exit 2."""
    from forcediff.cli import USER_ERROR_EXIT

    for a in argv:
        key, sep, value = a.partition("=")
        if not sep or key.lstrip("+~") not in keys or value in ("", "null", "None"):
            continue
        p = Path(os.path.expanduser(value))
        for q in (p, *p.parents):
            if q.exists() and not q.is_dir():
                what = "is a file" if q == p else f"is inside {q}, which is a file"
                print(f"error: {key}={value} {what}; give a folder (new or existing) for the output",
                      file=sys.stderr, flush=True)
                raise SystemExit(USER_ERROR_EXIT)
            if q.exists():
                break


def run_hydra_main(main: Callable[[], object], config_name: str, program: str,
                   output_keys: tuple[str, ...] = ()) -> None:
    """Run the ``@hydra.main`` function ``main`` with Hydra's errors as one line (see the
    module docstring); ``output_keys`` are the folder arguments checked first."""
    from forcediff.cli import USER_ERROR_EXIT, command_state

    command_state.started = False
    check_output_folders(sys.argv[1:], output_keys)
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"          # Hydra re-raises instead of printing its report
    try:
        main()
    except Exception as e:
        from hydra.errors import HydraException
        from omegaconf.errors import OmegaConfBaseException

        if command_state.started or not isinstance(e, (HydraException, OmegaConfBaseException)):
            raise
        print(f"error: {error_line(e, config_name, program)}", file=sys.stderr, flush=True)
        raise SystemExit(USER_ERROR_EXIT) from None
    finally:
        os.environ.pop("HYDRA_FULL_ERROR", None)
