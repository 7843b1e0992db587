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
