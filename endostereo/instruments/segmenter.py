"""``InstrumentSegmenter``: instrument masks of rectified left frames from the shipped network.

The frame is resized to :data:`NETWORK_WIDTH_PX` wide (area averaging), segmented by
:class:`~endostereo.instruments.network.InstrumentNet` and the logits are resized back
(bilinear) before the threshold, so mask edges land between network pixels.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from endostereo.errors import InputError
from endostereo.instruments.network import CHANNELS, InstrumentNet
from endostereo.instruments.priors import (ALL_PRIORS, DEFAULT_PRIOR, DEPTH_PRIORS, PriorParameters, apply_prior,
                                           border_regions, default_parameters)
from endostereo.instruments.view import field_stop

log = logging.getLogger(__name__)

#: The shipped weights (docs/instruments.md).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "instruments.pt"
#: The network sees every frame resized to this width (aspect kept): 640 x 512 and 1280 x 1024
#: frames both enter as 320 x 256, so an instrument covers as many network pixels at any
#: resolution, as many as in training.
NETWORK_WIDTH_PX = 320
CHECKPOINT_FORMAT = "endostereo-instrument-segmenter"


def network_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """(width, height) the network sees for a frame of ``image_size`` (width, height) px."""
    w, h = image_size
    return NETWORK_WIDTH_PX, max(1, int(round(h * NETWORK_WIDTH_PX / w)))


def _as_uint8(image_rgb: np.ndarray) -> np.ndarray:
    """The frame as uint8 (values clipped to 0 - 255), itself when it already is."""
    return image_rgb if image_rgb.dtype == np.uint8 else np.clip(image_rgb, 0, 255).astype(np.uint8)


def save_segmenter(net: InstrumentNet, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``net`` as a segmenter checkpoint (weights, channels, how it was trained)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "version": 1, "channels": list(net.channels),
                "network_width_px": NETWORK_WIDTH_PX, "state_dict": net.state_dict(), "meta": meta or {}}, tmp)
    tmp.replace(path)
    return path


class InstrumentSegmenter:
    """Segments instruments in RGB frames.

    Args:
        net: the network (eval mode is set here).
        threshold: probability above which a pixel is an instrument.
        device: torch device.
        border_only: keep only regions that reach the border of the view (see :meth:`segment`).
        prior: one of :data:`~endostereo.instruments.priors.ALL_PRIORS`, applied where the network is
            unsure, before the border rule; a depth prior (``DEPTH_PRIORS``) needs each frame's
            disparity (:meth:`segment`).
        prior_parameters: its thresholds (None: the prior's defaults,
            :func:`~endostereo.instruments.priors.default_parameters`).
        field_stop: where two or more of the frame's corners are black (a laparoscope's circular
            field stop, :func:`~endostereo.instruments.view.field_stop`), that
            black is the view's outside: never masked, its edge the border of the border rule
            (:mod:`~endostereo.instruments.view`); False: the frame's border alone.
    """

    def __init__(self, net: InstrumentNet, threshold: float = 0.5, device: str = "cpu", meta: dict | None = None,
                 border_only: bool = True, prior: str = DEFAULT_PRIOR,
                 prior_parameters: PriorParameters | None = None, field_stop: bool = True) -> None:
        if prior not in ALL_PRIORS:
            raise InputError(f"unknown instrument prior {prior!r}; choose one of {', '.join(ALL_PRIORS)}")
        self.prior = prior
        self.prior_parameters = default_parameters(prior) if prior_parameters is None else prior_parameters
        self.device = torch.device(device)
        self.net = net.eval().to(self.device, memory_format=torch.channels_last)
        self.threshold = float(threshold)
        self.border_only = bool(border_only)
        self.field_stop = bool(field_stop)
        self.meta = meta or {}

    @classmethod
    def load(cls, weights: str | Path = "default", device: str = "cpu", prior: str = DEFAULT_PRIOR,
             field_stop: bool = True) -> "InstrumentSegmenter":
        """The segmenter of ``weights`` ("default": the shipped weights, or a checkpoint file)
        with ``prior``."""
        path = DEFAULT_WEIGHTS if str(weights) == "default" else Path(weights)
        if not path.is_file():
            raise InputError(f"{path}: no instrument segmenter weights there"
                             + (" (the package is incomplete: reinstall endostereo)" if str(weights) == "default" else ""))
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's to fix
            raise InputError(f"{path}: not a readable instrument segmenter checkpoint ({exc})") from exc
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise InputError(f"{path}: not an instrument segmenter checkpoint (written by "
                             "`endostereo train-instruments`); STTR weights go to --model")
        net = InstrumentNet(tuple(ckpt.get("channels", CHANNELS)))
        net.load_state_dict(ckpt["state_dict"])
        return cls(net, device=device, meta={"weights": str(path), **ckpt.get("meta", {})}, prior=prior,
                   field_stop=field_stop)

    @property
    def needs_disparity(self) -> bool:
        """Whether :meth:`segment` must be given each frame's disparity (a depth prior)."""
        return self.prior in DEPTH_PRIORS

    def describe(self) -> dict:
        return {"weights": self.meta.get("weights"), "threshold": self.threshold, "border_only": self.border_only,
                "prior": self.prior, "field_stop": self.field_stop,
                **{k: self.meta[k] for k in ("trained", "validation") if k in self.meta}}

    @torch.inference_mode()
    def probability(self, image_rgb: np.ndarray) -> np.ndarray:
        """H x W float32 instrument probability of an H x W x 3 uint8 RGB frame."""
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an H x W x 3 RGB image, got shape {image_rgb.shape}")
        h, w = image_rgb.shape[:2]
        small = _as_uint8(image_rgb)
        size = network_size((w, h))
        if size != (w, h):
            small = cv2.resize(small, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
        x = torch.from_numpy(np.ascontiguousarray(small)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        logits = self.net(x.contiguous(memory_format=torch.channels_last))[0, 0].float().cpu().numpy()
        if size != (w, h):
            logits = cv2.resize(logits, (w, h), interpolation=cv2.INTER_LINEAR)
        return (1.0 / (1.0 + np.exp(-logits))).astype(np.float32)

    def segment(self, image_rgb: np.ndarray, disparity_px: np.ndarray | None = None) -> np.ndarray:
        """H x W bool instrument mask of an H x W x 3 uint8 RGB frame.

        With ``border_only`` only regions that reach the border of the view (the frame's, and the
        edge of a field stop's black, ``field_stop``) are kept: a laparoscopic
        instrument enters through a trocar outside the view, so its shaft crosses the border,
        while a pale or glossy patch of tissue the network mistakes for metal lies anywhere.
        The prior (if any) decides the unsure pixels first.

        Args:
            disparity_px: H x W float disparity of the frame against its right view, px (NaN where
                there is none). A depth prior needs it; the other priors ignore it.
        Raises:
            ValueError: a depth prior without ``disparity_px``, or one of another size than the
                frame (a silent fallback would give masks other than the ones measured).
        """
        if self.needs_disparity and disparity_px is None:
            raise ValueError(f"the segmenter's prior {self.prior!r} needs the frame's disparity: "
                             "call segment(rgb, disparity_px=...)")
        rgb = _as_uint8(image_rgb)
        stop = field_stop(rgb) if self.field_stop else None
        mask = apply_prior(self.prior, self.probability(rgb), rgb, self.threshold, self.prior_parameters,
                           disparity_px=disparity_px, stop=stop)
        return border_regions(mask, stop=stop) if self.border_only else mask
