"""What every command shares: options generated from a frozen config dataclass (an option is
defined once, by the field and its comment), named presets, and one-line errors for a user's
mistakes (a traceback only for a bug)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import os
import sys
import textwrap
import typing
from collections.abc import Callable

# Errors a user can cause (a bad option, a missing or corrupt file, a full disk): one line.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, PermissionError, OSError, KeyError)


def quiet_optional_imports() -> None:
    """mujoco-mjx tries to import MuJoCo Warp and prints when it is absent; it is optional
    here, so the message is noise to a user."""
    import logging

    logging.getLogger("mujoco").setLevel(logging.ERROR)
    logging.getLogger("mujoco.mjx").setLevel(logging.ERROR)


def field_help(cls) -> dict[str, str]:
    """The comment beside each field of a dataclass (`x: int = 1  # what x is`)."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    out = {}
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            line = lines[node.lineno - 1]
            if "#" in line:
                out[node.target.id] = line.split("#", 1)[1].strip()
    return out


def _parser_type(tp):
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and len(args) == 1:
        return _parser_type(args[0])
    if tp in (int, float, str):
        return tp
    if origin in (tuple, list):
        return None
    return None


def add_config_args(
    p: argparse.ArgumentParser,
    cls,
    prefix: str = "",
    skip: tuple[str, ...] = (),
    defaults=None,
) -> None:
    """One option per scalar field of `cls` (--prefix-field-name), help from the field's
    comment, default None (so the preset's value applies unless the option is given); bools
    become --flag / --no-flag."""
    hints = typing.get_type_hints(cls)
    helps = field_help(cls)
    group = p.add_argument_group(f"{cls.__name__} ({prefix.rstrip('-') or 'options'})")
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        name = "--" + prefix + f.name.replace("_", "-")
        dest = (prefix + f.name).replace("-", "_")
        shown = getattr(defaults, f.name) if defaults is not None else f.default
        h = helps.get(f.name, "")
        h = f"{h} (default {shown!r})" if h else f"default {shown!r}"
        h = h.replace("%", "%%")  # argparse formats help with %
        if tp is bool:
            group.add_argument(name, dest=dest, action=argparse.BooleanOptionalAction, help=h)
        elif _parser_type(tp) is not None:
            group.add_argument(name, dest=dest, type=_parser_type(tp), default=None, help=h)


def config_from_args(args: argparse.Namespace, base, prefix: str = ""):
    """`base` (a preset's config) with the options the user gave replacing its fields."""
    changes = {}
    for f in dataclasses.fields(base):
        v = getattr(args, (prefix + f.name).replace("-", "_"), None)
        if v is not None:
            changes[f.name] = v
    return dataclasses.replace(base, **changes)


def run(main: Callable[[list[str] | None], object], prog: str, argv=None) -> None:
    """Runs a command's main; a user's mistake prints `prog: error: ...` and exits 2."""
    quiet_optional_imports()
    try:
        main(argv)
    except KeyboardInterrupt:
        sys.exit(130)
    except USER_ERRORS as e:
        if os.environ.get("VSM_JAX_DEBUG"):
            raise
        msg = str(e) if not isinstance(e, KeyError) else f"missing {e}"
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {msg}"
        print(f"{prog}: error: {msg.splitlines()[0] if msg else type(e).__name__}", file=sys.stderr)
        sys.exit(2)
