"""Loading and saving STTR weights.

Two file formats load:

* **Published** (``mli0603/stereo-transformer``): a dict whose ``state_dict`` entry has the
  published key layout. The configuration is not stored, so it is inferred from the tensor
  shapes; ``nheads`` cannot be and takes the published value (8 for STTR, 4 for STTR-light)
  unless given. BatchNorm ``running_mean`` / ``running_var`` entries written by older torch
  versions are ignored (the network never uses running statistics); any other missing or
  unexpected key is an error that names the keys.
* **endostereo**: ``{"format": "endostereo-sttr", "version": 1, "config": {...},
  "state_dict": {...}, "meta": {...}}``, which records its configuration.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from endostereo.errors import InputError
from endostereo.sttr.config import SttrConfig
from endostereo.sttr.model import STTR

FORMAT = "endostereo-sttr"
FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "sttr_default.pt"
_IGNORED = re.compile(r".*\.(running_mean|running_var)$")


def infer_config(state_dict: dict[str, torch.Tensor], nheads: int | None = None) -> SttrConfig:
    """Configuration of a published state dict, read from its tensor shapes."""
    light = "tokenizer.up.2.convTrans.0.weight" not in state_dict
    try:
        channel_dim = state_dict["transformer.self_attn_layers.0.self_attn.in_proj_weight"].shape[1]
    except KeyError as exc:
        raise InputError("not an STTR state dict: no transformer.self_attn_layers.0.self_attn.in_proj_weight") from exc
    layers = len({k.split(".")[2] for k in state_dict if k.startswith("transformer.self_attn_layers.")})
    has_cal = "regression_head.cal.in_conv.weight" in state_dict
    cfg: dict[str, Any] = {
        "channel_dim": int(channel_dim),
        "num_attn_layers": layers,
        "variant": "light" if light else "sttr",
        "context_adjustment_layer": "cal" if has_cal else "none",
        "nheads": nheads if nheads is not None else (4 if light else 8),
    }
    if has_cal:
        feat = state_dict["regression_head.cal.in_conv.weight"].shape[0]
        cfg["cal_feat_dim"] = int(feat)
        cfg["cal_num_blocks"] = len({k.split(".")[3] for k in state_dict if k.startswith("regression_head.cal.layers.")})
        cfg["cal_expansion_ratio"] = int(state_dict["regression_head.cal.layers.0.module.0.weight_v"].shape[0] // feat)
    return SttrConfig.from_dict(cfg)


def load_state_dict(model: STTR, state_dict: dict[str, torch.Tensor], source: str = "state dict") -> None:
    """Strictly load published-layout weights, ignoring only BatchNorm running statistics."""
    state_dict = {k: v for k, v in state_dict.items() if not _IGNORED.match(k)}
    expected = set(model.state_dict())
    missing = sorted(expected - set(state_dict))
    unexpected = sorted(set(state_dict) - expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys: {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {', '.join(unexpected)}")
        raise InputError(f"{source} does not fit STTR {model.config.to_dict()}: " + "; ".join(parts))
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise InputError(f"{source}: {exc}") from exc


def load(source: str | Path = "default", config: dict[str, Any] | None = None,
         device: str | torch.device = "cpu") -> STTR:
    """A ready model (eval mode) from ``"default"`` (the weights shipped with the package), a
    published checkpoint or an endostereo checkpoint.

    Args:
        source: "default" or a file path.
        config: published checkpoints only: configuration overrides (e.g. ``{"nheads": 8}``).
        device: where to put the model.
    """
    if str(source) == "default":
        path = DEFAULT_WEIGHTS
        if not path.exists():
            raise InputError(
                f"no default STTR weights are shipped in {path}; train them with 'endostereo train' "
                "or pass a checkpoint file (--model FILE)"
            )
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError(f"STTR checkpoint {path} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or foreign files
        raise InputError(f"cannot read STTR checkpoint {path}: {exc}") from exc
    if not isinstance(blob, dict) or "state_dict" not in blob:
        raise InputError(f"{path} is not an STTR checkpoint (no 'state_dict' entry)")
    if blob.get("format") == FORMAT:
        cfg = SttrConfig.from_dict({**blob["config"], **(config or {})})
    else:
        cfg = infer_config(blob["state_dict"], (config or {}).get("nheads"))
        if config:
            cfg = SttrConfig.from_dict({**cfg.to_dict(), **config})
    model = STTR(cfg)
    load_state_dict(model, blob["state_dict"], str(path))
    return model.to(device).eval()


def save(model: STTR, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write an endostereo checkpoint (configuration, weights, free-form ``meta``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path
