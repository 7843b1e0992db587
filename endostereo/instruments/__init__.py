"""Instruments in the view: masks from a folder or from the built-in segmenter (docs/instruments.md).

The network (``network``) and the segmenter (``segmenter``) need torch and are imported from their
modules; what is here does not.
"""
from endostereo.instruments.masks import MaskFolder
from endostereo.instruments.source import DEFAULT_INSTRUMENT_MARGIN_PX, MASK_MODES, InstrumentMasks, grow

__all__ = ["DEFAULT_INSTRUMENT_MARGIN_PX", "MASK_MODES", "InstrumentMasks", "MaskFolder", "grow"]
