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
import types
import typing
from collections.abc import Callable

# Errors a user can cause (a bad option, a missing or corrupt file, a full disk): one line.
# (A diverging training, FloatingPointError, says what to change; it is no bug either.)
USER_ERRORS = (ValueError, OSError, KeyError, FloatingPointError)


def field_help(cls) -> dict[str, str]:
    """The comment of each field of a dataclass: beside it (`x: int = 1  # what x is`) or,
    failing that, the comment lines just above it."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    out = {}
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            seg = "\n".join(lines[node.lineno - 1 : node.end_lineno])
            inline = [ln.split("#", 1)[1].strip() for ln in seg.splitlines() if "#" in ln]
            above = []
            k = node.lineno - 2
            while k >= 0 and lines[k].strip().startswith("#"):
                above.insert(0, lines[k].strip().lstrip("#").strip())
                k -= 1
            text = " ".join(inline) or " ".join(above)
            if text:
                out[node.target.id] = text
    return out


def _parser_type(tp):
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin in (typing.Union, types.UnionType) and len(args) == 1:
        return _parser_type(args[0])
    if tp in (int, float, str):
        return tp
    return None


def _shown(defaults, name: str) -> str:
    """The default(s) a help line shows: one value, or each preset's when they differ."""
    if isinstance(defaults, dict):
        vals = {k: getattr(v, name) for k, v in defaults.items()}
        if len(set(map(repr, vals.values()))) == 1:
            return f"default {next(iter(vals.values()))!r}"
        return "default " + ", ".join(f"{k} {v!r}" for k, v in vals.items())
    return f"default {getattr(defaults, name)!r}"


def add_config_args(
    p: argparse.ArgumentParser,
    cls,
    prefix: str = "",
    skip: tuple[str, ...] = (),
    defaults=None,
    names: dict[str, str] | None = None,
    choices: dict[str, tuple] | None = None,
    title: str | None = None,
) -> None:
    """One option per scalar field of `cls` (--prefix-field-name, or `names[field]`), help
    from the field's comment and the default(s) shown from `defaults` (one config, or a dict
    preset -> config), parsed default None (so the preset's value applies unless the option
    is given); bools become --flag / --no-flag; `choices[field]` restricts a value."""
    hints = typing.get_type_hints(cls)
    helps = field_help(cls)
    names, choices = names or {}, choices or {}
    group = p.add_argument_group(title or f"{cls.__name__} ({prefix.rstrip('-') or 'options'})")
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        name = "--" + names.get(f.name, prefix + f.name).replace("_", "-")
        dest = (prefix + f.name).replace("-", "_")
        shown = _shown(defaults, f.name) if defaults is not None else f"default {f.default!r}"
        h = helps.get(f.name, "")
        h = (f"{h} ({shown})" if h else shown).replace("%", "%%")
        if tp is bool:
            group.add_argument(name, dest=dest, action=argparse.BooleanOptionalAction, help=h)
        elif typing.get_origin(tp) is tuple and _parser_type(typing.get_args(tp)[0]):
            item = _parser_type(typing.get_args(tp)[0])  # tuple[int, ...]: --grids 128 256
            group.add_argument(
                name, dest=dest, type=item, nargs="+", default=None, help=h,
                metavar=item.__name__.upper(),
            )  # fmt: skip
        elif _parser_type(tp) is not None:
            group.add_argument(
                name,
                dest=dest,
                type=_parser_type(tp),
                default=None,
                choices=choices.get(f.name),
                help=h,
                metavar=None if f.name in choices else _parser_type(tp).__name__.upper(),
            )


def config_from_args(args: argparse.Namespace, base, prefix: str = ""):
    """`base` (a preset's config) with the options the user gave replacing its fields; a bad
    value fails here, in the config's own checks."""
    changes = {}
    for f in dataclasses.fields(base):
        v = getattr(args, (prefix + f.name).replace("-", "_"), None)
        if v is not None:
            changes[f.name] = tuple(v) if isinstance(v, list) else v
    return dataclasses.replace(base, **changes)


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage of a command with many options would bury
    the message)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """A command's parser: usage names the command (`vsm-jax train`), help is its docstring."""
    return Parser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def error_line(e: BaseException) -> str:
    """One line for a user's mistake: the message, with the file an OSError names."""
    if isinstance(e, KeyError):
        msg = f"missing {e}"
    elif isinstance(e, OSError) and e.strerror and type(e).__str__ is OSError.__str__:
        msg = f"{e.filename}: {e.strerror}" if e.filename else str(e.strerror)
    else:
        msg = str(e)
    if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
        msg = f"{e.filename}: {msg}"
    msg = msg.strip()
    return msg.splitlines()[0] if msg else type(e).__name__


def run(main: Callable[[list[str] | None], object], prog: str, argv=None) -> None:
    """Runs a command's main; a user's mistake prints `prog: error: ...` and exits 2 (set
    VSM_JAX_DEBUG=1 for the traceback)."""
    try:
        main(argv)
    except KeyboardInterrupt:
        sys.exit(130)
    except USER_ERRORS as e:
        if os.environ.get("VSM_JAX_DEBUG"):
            raise
        print(f"{prog}: error: {error_line(e)}", file=sys.stderr)
        sys.exit(2)
