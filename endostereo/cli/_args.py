"""Argument types shared by the sub-commands."""
from __future__ import annotations

import argparse


def size_wxh(text: str) -> tuple[int, int]:
    """``"640x512"`` -> (640, 512)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 640x512, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h


def scales(text: str) -> tuple[float, ...]:
    """``"1,0.75,0.5"`` -> (1.0, 0.75, 0.5): STTR's matching sizes, fractions of the working size."""
    from endostereo.matching.sttr import check_scales

    try:
        return check_scales(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def rounds(text: str) -> int:
    """``"3"`` -> 3: a whole number of rounds, 0 or more (``--sttr-refine``)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of rounds (0: none), got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"rounds must be >= 0 (0: none), got {value}")
    return value
