"""Run configurations as the single source of their command-line options (a leaf: imports nothing of vitreo).

A configuration dataclass declares each field that the command line sets with :func:`option` (its
default, help text and, where needed, choices or a lower bound); :func:`add_options` turns those fields
into ``argparse`` flags (``episodes`` -> ``--episodes``, with the field's default and type) and
:func:`from_args` builds the dataclass from the parsed arguments. A default is therefore written once,
in the dataclass, whether the run is started from Python or from ``vitreo``."""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any


def option(default: Any = dataclasses.MISSING, help: str = "", *, default_factory=dataclasses.MISSING,  # noqa: A002
           choices: tuple | None = None, minimum: float | None = None, flag: str | None = None,
           repeat: bool = False):
    """A dataclass field that is also a command-line option (see the module docstring). ``minimum``: the
    smallest allowed value (checked by :func:`check`); ``flag``: the option's name when it is not the
    field's; ``repeat``: a list field given by repeating the flag."""
    meta = {"help": help, "choices": choices, "minimum": minimum, "flag": flag, "repeat": repeat}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def check(cfg) -> None:
    """``ValueError`` naming the first field that is a float but not finite, below its ``minimum`` or outside its
    ``choices`` (by its option's name: its ``flag`` where it has one, e.g. ``steps`` for ``control_steps``)."""
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        lo, choices = f.metadata.get("minimum"), f.metadata.get("choices")
        name = (f.metadata.get("flag") or f.name).replace("_", "-")
        if isinstance(v, float) and not math.isfinite(v):  # NaN passes every comparison, inf every minimum
            raise ValueError(f"{name} must be a finite number, got {v}")
        if lo is not None and v is not None and v < lo:
            raise ValueError(f"{name} must be at least {lo}, got {v}")
        if choices and v is not None and v not in choices:
            raise ValueError(f"{name} must be one of {', '.join(map(str, choices))}, got {v!r}")


def _annotated_type(f: dataclasses.Field, default):
    """The scalar type of a field: its default's, or for a ``None`` default the annotation's
    (``int | None`` -> int)."""
    if default is not None and not isinstance(default, (list, dict)):
        return type(default)
    ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    for kind in (int, float):
        if kind.__name__ in ann.replace(" ", "").split("|"):
            return kind
    return str


def _number(kind):
    def parse(text: str):
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
    parse.__name__ = kind.__name__
    return parse


def add_options(parser: argparse.ArgumentParser, cls, names: list[str] | tuple[str, ...], **override) -> None:
    """Add the flags of ``cls``'s fields ``names`` to ``parser``; ``override[name]`` replaces argparse
    keywords of one flag (e.g. ``required=True``, another ``default`` for this command)."""
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    for name in names:
        f = by_name[name]
        meta, default = f.metadata, _default(f)
        kw: dict[str, Any] = {"dest": name, "default": default}
        help_text = meta.get("help", "")
        if isinstance(default, bool):
            kw["action"] = "store_false" if default else "store_true"
        elif meta.get("repeat"):
            kw["action"] = "append"
            kw["default"] = None
        else:
            kind = _annotated_type(f, default)
            kw["type"] = _number(kind) if kind in (int, float) else kind
            if meta.get("choices"):
                kw["choices"] = list(meta["choices"])
        extra = override.get(name, {})
        if default not in (None, "", [], {}) and not isinstance(default, bool) and not extra.get("required"):
            help_text = f"{help_text} (default: {default})".strip()
        kw["help"] = help_text or None
        flag = "--" + (meta.get("flag") or name).replace("_", "-")
        if ("action" not in kw or kw["action"] == "append") and "choices" not in kw:
            kw["metavar"] = (meta.get("flag") or name).upper()
        kw.update(extra)
        if kw.get("required"):
            kw.pop("default", None)
        parser.add_argument(flag, **kw)


def from_args(cls, args: argparse.Namespace, **fixed):
    """``cls`` from the parsed arguments that name its fields (``None`` leaves a field at its default),
    with ``fixed`` on top; checked with :func:`check`."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
             if getattr(args, f.name, None) is not None}
    given.update(fixed)
    cfg = cls(**given)
    check(cfg)
    return cfg


def float_pair(text: str, what: str) -> tuple[float, float]:
    """``"A,B"`` as two floats, or a ``ValueError`` naming ``what`` (e.g. ``--assembly-errors PHI_DEG,OFFSET_MM``)."""
    parts = str(text).split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"{what}: expected two numbers separated by a comma, got {text!r}") from None

