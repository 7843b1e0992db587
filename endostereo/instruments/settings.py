"""``InstrumentSettings``: which instrument masks a run uses (flags of the "instruments" group)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from endostereo.instruments.priors import DEFAULT_PRIOR, DEPTH_PRIORS, PRIORS
from endostereo.instruments.source import DEFAULT_INSTRUMENT_MARGIN_PX
from endostereo.options import flag_of, option, require


@dataclass(frozen=True)
class InstrumentSettings:
    """Where instrument masks come from and how far around them pixels are dropped."""

    instrument_masks: str = option(
        "auto", "--instrument-masks", metavar="auto|off|DIR",
        help="auto: the built-in segmenter finds instruments in each rectified left frame; DIR: your masks, one "
             "image per raw left frame named by frame number (000012.png, frame012.png), non-zero = instrument, "
             "as EndoVis ships them; off: fuse everything. Masked pixels never reach the mesh; the masks go to "
             "OUT/instrument/")
    instrument_segmenter: str = option(
        "default", "--instrument-segmenter", metavar="default|FILE",
        help="weights for --instrument-masks auto (endostereo train-instruments makes them, with --real-train "
             "from a few hand-labelled frames of your own rig)")
    instrument_prior: str = option(
        DEFAULT_PRIOR, "--instrument-prior", metavar="|".join(PRIORS),
        help="for --instrument-masks auto, what decides the pixels the segmenter is unsure of: none (its mask "
             "alone), saturation (unsure and unsaturated pixels are instrument), saturation+regions (also "
             "unsaturated regions from the border that the mask touches; the default), saturation+regions+colour "
             "(then a colour model of the frame's instruments and tissue decides, which also finds grey shafts from "
             "the border that the segmenter missed: more of a real robotic recording's instruments, and of pale "
             "tissue); all three drop masked regions, and large masked spots, of tissue's saturation; "
             "docs/instruments.md")
    instrument_margin_px: int = option(
        DEFAULT_INSTRUMENT_MARGIN_PX, "--instrument-margin", type=int, metavar="PX",
        help="also drop PX pixels around each instrument, where depth edges bleed")

    def __post_init__(self) -> None:
        # YAML reads a bare off / on in endostereo.yaml as a boolean.
        masks = self.instrument_masks
        if isinstance(masks, bool):
            masks = "auto" if masks else "off"
        object.__setattr__(self, "instrument_masks", str(masks))

    def relevant(self) -> dict:
        """The fields that decide results: none but the choice with masks off, the segmenter only
        with ``auto``."""
        values = dataclasses.asdict(self)
        # "none" was the only behaviour before the priors: leaving it out keeps such runs resumable.
        if self.instrument_masks != "auto" or self.instrument_prior == "none":
            values.pop("instrument_prior")
        if self.instrument_masks != "auto":
            values.pop("instrument_segmenter")
        if self.instrument_masks == "off":
            values.pop("instrument_margin_px")
        return values

    def validate(self) -> None:
        """Raise InputError, naming the flag, for a value no run can use."""
        require(bool(self.instrument_masks.strip()), f"{flag_of(self, 'instrument_masks')} must be auto, off or a "
                                                     "folder of masks")
        hint = (" (a depth prior: its disparity threshold holds for one rig and scene depth, and reconstruct "
                "makes masks before matching; docs/instruments.md, \"Priors\")"
                if self.instrument_prior in DEPTH_PRIORS else "")
        require(self.instrument_prior in PRIORS, f"{flag_of(self, 'instrument_prior')} must be one of "
                                                  f"{', '.join(PRIORS)}, got {self.instrument_prior!r}{hint}")
        require(self.instrument_margin_px >= 0,
                f"{flag_of(self, 'instrument_margin_px')} must be >= 0 px, got {self.instrument_margin_px}")
