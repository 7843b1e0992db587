"""STTR, the Stereo Transformer: network, checkpoints and inference.

    model = endostereo.sttr.build({"channel_dim": 128, "variant": "sttr"})
    model = endostereo.sttr.load("default")            # or a checkpoint path
    pred = endostereo.sttr.predict(model, left_rgb, right_rgb, stride=3, mode="exact")
"""
from __future__ import annotations

from typing import Any

from endostereo.sttr.checkpoint import load, save
from endostereo.sttr.config import SttrConfig
from endostereo.sttr.model import STTR
from endostereo.sttr.predict import Prediction, predict


def build(config: dict[str, Any] | SttrConfig | None = None) -> STTR:
    """Build STTR from a dict of the published argument names (missing keys: published defaults)
    plus ``variant`` ("sttr" or "light")."""
    cfg = config if isinstance(config, SttrConfig) else SttrConfig.from_dict(config)
    return STTR(cfg)


__all__ = ["STTR", "Prediction", "SttrConfig", "build", "load", "predict", "save"]
