"""Argument types shared by the sub-commands."""
from __future__ import annotations

import argparse

from endostereo.matching.sttr import DEFAULT_REFINE_ITERATIONS

#: ``--sttr-refine``'s help, the same for ``reconstruct`` and ``evaluate``.
REFINE_HELP = ("refine STTR's disparity near its depth edges for N rounds: each pixel there may take a "
               "neighbour's or another size's disparity where the images match better with it "
               "(guided-filter matching cost), moving an edge by up to 3 px; 0: the median of the "
               "sizes as it is (with --sttr-scales 1, the network's answer, as the paper scores it) "
               f"(default {DEFAULT_REFINE_ITERATIONS}; docs/sttr.md, \"Refinement near depth edges\")")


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
