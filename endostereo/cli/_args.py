"""Argument types shared by the sub-commands, and argument groups made from settings groups."""
from __future__ import annotations

import argparse
from typing import Any

from endostereo.options import format_default, options_of


def add_group(parser: argparse.ArgumentParser, settings_cls: type, title: str, *, defaults: dict | None = None,
              only: tuple[str, ...] | None = None, suppress: bool = True) -> argparse._ArgumentGroup:
    """An argument group with one flag per field of ``settings_cls`` made by
    :func:`endostereo.options.option` (its flag, help, parser, metavar, choices).

    Args:
        defaults: field name -> the default this command shows (and, without ``suppress``, uses).
        only: the fields to offer (default: all with a flag).
        suppress: leave flags that were not given out of the namespace, so they fall back to the
            manifest, then the field's default (reconstruct); else every field gets its default.
    """
    group = parser.add_argument_group(title)
    for f in options_of(settings_cls):
        if only is not None and f.name not in only:
            continue
        meta = f.metadata
        default = (defaults or {}).get(f.name, f.default)
        shown = " ".join(format_default(v) for v in default) if meta["nargs"] and default is not None \
            else format_default(default)
        text = meta["help"] + (f" (default {shown})" if meta["show_default"] else "")
        kwargs: dict[str, Any] = {"dest": f.name, "help": text.replace("%", "%%"),
                                  "default": argparse.SUPPRESS if suppress else default}
        if meta["action"]:
            kwargs["action"] = meta["action"]
        else:
            kwargs.update({k: meta[k] for k in ("type", "metavar", "choices", "nargs") if meta[k] is not None})
        group.add_argument(meta["flag"], **kwargs)
    return group


def given_settings(args: argparse.Namespace, *settings_classes: type) -> dict:
    """The fields of ``settings_classes`` the user gave as flags (with ``suppress``), by field name."""
    names = {f.name for cls in settings_classes for f in options_of(cls)}
    given = {k: v for k, v in vars(args).items() if k in names}
    for key, value in given.items():
        if isinstance(value, list):  # nargs: the settings hold tuples
            given[key] = tuple(value)
    return given


def size_wxh(text: str) -> tuple[int, int]:
    """``"640x512"`` -> (640, 512)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 640x512, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h

