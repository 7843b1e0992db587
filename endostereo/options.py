"""Settings groups whose fields carry their own flag and help, so a package states an option once.

Each package that a run configures owns a frozen dataclass of its settings (``MatchingSettings``
in :mod:`endostereo.matching`, ``FilterSettings`` in :mod:`endostereo.depth`, ...). A field made
with :func:`option` names its command-line flag, help, parser and metavar; the CLI builds its
argument groups from those fields (``endostereo.cli._args.add_group``), the manifest
(``endostereo.yaml``) uses the field names, and an error names the flag (:func:`flag_of`). Adding
an option is then one field in its package's group, its docs and its tests.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

from endostereo.errors import InputError


def option(default: Any, flag: str, help: str, *, type: Callable[[str], Any] | None = None,
           metavar: str | tuple | None = None, choices: tuple | None = None, nargs: int | None = None,
           action: str | None = None, show_default: bool = True) -> Any:
    """A dataclass field with its flag.

    Args:
        default: the value when neither a flag nor the manifest sets it (immutable: a tuple,
            not a list).
        flag: the long flag, e.g. ``"--sttr-refine"``.
        help: one or two sentences for ``--help``; the default is appended unless
            ``show_default`` is False (e.g. when the help explains a None default itself).
        type: parses the flag's text (argparse's ``type``; raise ``argparse.ArgumentTypeError``
            or ``ValueError`` with a message for bad text).
        metavar, choices, nargs: as argparse takes them.
        action: ``"store_true"`` / ``"store_false"`` for a switch (no value).
    """
    return dataclasses.field(default=default, metadata={
        "flag": flag, "help": help, "type": type, "metavar": metavar, "choices": choices, "nargs": nargs,
        "action": action, "show_default": show_default})


def options_of(cls_or_instance) -> list[dataclasses.Field]:
    """The fields of a settings group that have a flag, in declaration order."""
    return [f for f in dataclasses.fields(cls_or_instance) if "flag" in f.metadata]


def flag_of(cls_or_instance, name: str) -> str:
    """The flag of field ``name`` (``"--" + name`` with dashes where the field has none)."""
    for f in dataclasses.fields(cls_or_instance):
        if f.name == name:
            return f.metadata.get("flag", "--" + name.replace("_", "-"))
    raise KeyError(name)


def require(ok: bool, message: str) -> None:
    """Raise :class:`InputError` with ``message`` unless ``ok`` (a settings group's checks)."""
    if not ok:
        raise InputError(message)


def format_default(value: Any) -> str:
    """A default as a flag would take it: ``(1.0, 0.75)`` -> ``"1,0.75"``, ``2.0`` -> ``"2"``."""
    if isinstance(value, (list, tuple)):
        return ",".join(format_default(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)
