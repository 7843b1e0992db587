"""STTR configuration with the published argument names and defaults."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal


@dataclass(frozen=True)
class SttrConfig:
    """Hyper-parameters of STTR, named as in the published implementation.

    Attributes:
        channel_dim: feature channels C of the tokens and the transformer.
        position_encoding: "sine1d_rel" (relative sine encoding) or "none".
        num_attn_layers: number N of (self, cross) attention layer pairs.
        nheads: attention heads.
        regression_head: "ot" (optimal transport with dustbin) or "softmax".
        context_adjustment_layer: "cal" or "none".
        cal_num_blocks, cal_feat_dim, cal_expansion_ratio: context adjustment layer size.
        variant: "sttr" (full-resolution features, attention stride chosen at inference) or
            "light" (STTR-light: 1/4-resolution features, stride fixed at 4).
    """

    channel_dim: int = 128
    position_encoding: Literal["sine1d_rel", "none"] = "sine1d_rel"
    num_attn_layers: int = 6
    nheads: int = 8
    regression_head: Literal["ot", "softmax"] = "ot"
    context_adjustment_layer: Literal["cal", "none"] = "cal"
    cal_num_blocks: int = 8
    cal_feat_dim: int = 16
    cal_expansion_ratio: int = 4
    variant: Literal["sttr", "light"] = "sttr"

    def __post_init__(self) -> None:
        if self.position_encoding not in ("sine1d_rel", "none"):
            raise ValueError(f"position_encoding must be 'sine1d_rel' or 'none', got {self.position_encoding!r}")
        if self.regression_head not in ("ot", "softmax"):
            raise ValueError(f"regression_head must be 'ot' or 'softmax', got {self.regression_head!r}")
        if self.context_adjustment_layer not in ("cal", "none"):
            raise ValueError(f"context_adjustment_layer must be 'cal' or 'none', got {self.context_adjustment_layer!r}")
        if self.variant not in ("sttr", "light"):
            raise ValueError(f"variant must be 'sttr' or 'light', got {self.variant!r}")
        if self.channel_dim % self.nheads:
            raise ValueError(f"channel_dim ({self.channel_dim}) must be divisible by nheads ({self.nheads})")
        if self.channel_dim % 2:
            raise ValueError("channel_dim must be even (sine/cosine pairs of the position encoding)")

    @classmethod
    def from_dict(cls, config: dict[str, Any] | None) -> "SttrConfig":
        """Build from a dict of published argument names; missing keys take the published defaults.

        STTR-light's published defaults differ only in ``nheads`` (4), applied when
        ``variant="light"`` and ``nheads`` is not given.
        """
        config = dict(config or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"unknown STTR config keys: {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        if config.get("variant") == "light" and "nheads" not in config:
            config["nheads"] = 4
        return cls(**config)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
