"""``ReconstructSettings``: every option of ``endostereo reconstruct``, typed, from flags or the
manifest."""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from endostereo.calibration.rectify import DEFAULT_ALPHA
from endostereo.depth import DEFAULT_DEPTH_RANGE_MM, DEFAULT_SPECKLE_PX_PER_MPX
from endostereo.errors import InputError
from endostereo.fusion import DEFAULT_KEYFRAME_EVERY, DEFAULT_MEMORY_S, DEFAULT_TRUNCATION_MM, DEFAULT_VOXEL_SIZE_MM
from endostereo.matching.consensus import DEFAULT_AGREEMENT_PX, DEFAULT_MAX_ROUGHNESS_PX, DEFAULT_MAX_SPREAD_PX
from endostereo.matching.sttr import DEFAULT_REFINE_ITERATIONS, DEFAULT_SCALES, check_scales
from endostereo.io.frames import FrameRange
from endostereo.instruments import DEFAULT_INSTRUMENT_MARGIN_PX
from endostereo.io.manifest import Manifest

log = logging.getLogger("endostereo.pipeline")

#: STTR matches pairs wider than this at 1/k of their size (SttrMatcher.max_width_px): the shipped
#: weights, trained on crops up to 512 px wide, lose most of a 1280 x 1024 recording at full size
#: (docs/reconstruct.md, "Decisions").
DEFAULT_STTR_MAX_WIDTH_PX = 1024
#: The default first: STTR cross-checked by SGBM (endostereo.matching.consensus), then each alone.
MATCHERS = ("sttr+sgbm", "sttr", "sgbm")
RERUN_MODES = ("save", "spawn", "connect", "off")
SCENES = ("static", "dynamic")
#: Settings of the dynamic scene only: a static run's fingerprint leaves them (and ``scene``)
#: out, so runs made before scenes existed can still be resumed.
_DYNAMIC_ONLY = ("scene", "memory_s", "keyframe_every")
#: Settings that only matter while instruments are masked (``_SEGMENTER_ONLY``: by the segmenter).
_MASKING_ONLY = ("instrument_margin_px",)
_SEGMENTER_ONLY = ("instrument_segmenter",)
#: Settings of the STTR + SGBM consensus only (runs of the other matchers leave them out).
_CONSENSUS_ONLY = ("agreement_px", "max_roughness_px", "max_spread_px")
#: Settings that only matter while STTR matches at several sizes.
_SEVERAL_SIZES_ONLY = ("max_spread_px",)
#: Settings of the runs that use STTR (SGBM runs leave them out).
_STTR_ONLY = ("sttr_max_width", "sttr_scales", "sttr_refine")
#: What runs made before a setting existed did, for comparing their fingerprints on --resume.
#: (Runs before --max-spread matched at one size, where the spread rule never applies: any value
#: reproduces them, so they count as made with the default.)
FINGERPRINT_BEFORE_SETTING = {"instrument_masks": "off", "sttr_max_width": 0, "sttr_scales": [1.0],
                              "max_spread_px": DEFAULT_MAX_SPREAD_PX, "sttr_refine": 0}
#: Settings whose default changed since earlier versions, and their flags: a resume refused for
#: one of them says which flag continues the previous run.
CHANGED_DEFAULT_FLAGS = {"matcher": "--matcher", "instrument_masks": "--instrument-masks",
                         "sttr_max_width": "--sttr-max-width", "sttr_scales": "--sttr-scales",
                         "sttr_refine": "--sttr-refine"}
#: Settings that do not change results: a run may be resumed with other values.
#: (The input's identity is checked through the rectification, so the layout and the
#: calibration's path may differ too.)
_RUN_CONTROL = ("resume", "overwrite", "strict", "end", "prefetch", "progress", "rerun",
                "partial_mesh_every", "device", "layout", "calibration")
#: The settings that decide which others enter the fingerprint (see ``fingerprint``).
FINGERPRINT_DECIDED_BY = ("matcher", "scene", "instrument_masks")


#: The confidence below which a matcher's pixels are dropped unless --min-confidence says otherwise.
#: STTR's (its matching mass) at 0.2 drops wrong matches that survive the occlusion and speckle
#: tests at almost no cost in completeness; SGBM's (a ZNCC) at any threshold dropped far more
#: right pixels than wrong ones (docs/reconstruct.md, "Decisions"). The consensus's confidence is
#: STTR's, so it shares STTR's threshold; its untrusted pixels have confidence 0, so any positive
#: threshold drops them.
DEFAULT_MIN_CONFIDENCE = {"sttr+sgbm": 0.2, "sttr": 0.2, "sgbm": 0.0}


@dataclass
class ReconstructSettings:
    """Every option of ``endostereo reconstruct`` (CLI flag ``--a-b`` is field ``a_b``).

    Ingest (None: from ``endostereo.yaml``, else detected / the default):
        layout, calibration (file), fps; start, end (exclusive), every; alpha (rectification).
    Matching:
        matcher ("sttr+sgbm" | "sttr" | "sgbm"), model ("default" | checkpoint file), stride, mode
        ("exact" | "fast"; SGBM ignores stride and mode), device ("auto" | "cpu" | "cuda"),
        sttr_max_width (STTR matches wider pairs at 1/k of their size; 0: always full size),
        sttr_scales (fractions of that working size STTR matches at, the per-pixel median kept),
        sttr_refine (rounds of photometric refinement near STTR's depth edges; 0: none);
        for "sttr+sgbm": agreement_px (largest difference of agreeing disparities) and
        max_roughness_px (where only STTR answers, its largest plane-fit residual kept) and
        max_spread_px (the largest spread of STTR's sizes' answers at which it counts as smooth).
    Filtering and depth:
        occlusion_threshold (drop above), min_confidence (drop below; None: the matcher's
        :data:`DEFAULT_MIN_CONFIDENCE`), depth_range_mm (near, far),
        speckle_size (drop regions of at most this many px per megapixel; 0 keeps them).
    Instruments:
        instrument_masks ("auto": the built-in segmenter | "off" | a folder of one mask per raw
        left frame), instrument_segmenter ("default" | a weights file for "auto"),
        instrument_margin_px (masks grow by this much before pixels are dropped).
    Fusion:
        voxel_size_mm, truncation_mm, mesh_min_weight (None: min(3, frames fused)),
        poses ("static" | "estimate" | a file; None: the manifest's file, else static),
        pose_unit (translation unit of a poses file: mm, cm or m),
        scene ("static": a rigid scene, every observation counts alike; "dynamic": observations
        fade with half-life memory_s seconds, and a mesh is kept every keyframe_every frames).
    Outputs:
        depth_frame ("rectified" | "raw": also depth_raw/), rerun ("save" | "spawn" |
        "connect[=URL]" | "off"), partial_mesh_every (frames between meshes sent to live sinks).
    Run control:
        resume, overwrite, strict (a corrupt frame is fatal), prefetch (frames decoded ahead),
        progress (show a progress bar).
    """

    layout: str | None = None
    calibration: str | None = None
    fps: float | None = None
    start: int = 0
    end: int | None = None
    every: int = 1
    alpha: float = DEFAULT_ALPHA

    matcher: str = "sttr+sgbm"
    model: str = "default"
    stride: int = 3
    mode: str = "exact"
    device: str = "auto"
    sttr_max_width: int = DEFAULT_STTR_MAX_WIDTH_PX
    sttr_scales: tuple[float, ...] = DEFAULT_SCALES
    sttr_refine: int = DEFAULT_REFINE_ITERATIONS
    agreement_px: float = DEFAULT_AGREEMENT_PX
    max_roughness_px: float = DEFAULT_MAX_ROUGHNESS_PX
    max_spread_px: float = DEFAULT_MAX_SPREAD_PX

    occlusion_threshold: float = 0.5
    min_confidence: float | None = None
    depth_range_mm: tuple[float, float] = DEFAULT_DEPTH_RANGE_MM
    speckle_size: float = DEFAULT_SPECKLE_PX_PER_MPX

    instrument_masks: str = "auto"
    instrument_segmenter: str = "default"
    instrument_margin_px: int = DEFAULT_INSTRUMENT_MARGIN_PX

    voxel_size_mm: float = DEFAULT_VOXEL_SIZE_MM
    truncation_mm: float = DEFAULT_TRUNCATION_MM
    mesh_min_weight: float | None = None
    poses: str | None = None
    pose_unit: str = "mm"
    scene: str = "static"
    memory_s: float = DEFAULT_MEMORY_S
    keyframe_every: int = DEFAULT_KEYFRAME_EVERY

    depth_frame: str = "rectified"
    rerun: str = "save"
    partial_mesh_every: int = 30

    resume: bool = False
    overwrite: bool = False
    strict: bool = False
    prefetch: int = 4
    progress: bool = True

    def __post_init__(self) -> None:
        self.depth_range_mm = tuple(float(v) for v in self.depth_range_mm)  # type: ignore[assignment]
        # Text or numbers (endostereo.yaml), put in one order so equal sets fingerprint alike; what
        # check_scales refuses stays as given, for validate() to name.
        try:
            self.sttr_scales = check_scales(self.sttr_scales)
        except ValueError:
            pass
        # YAML reads a bare off / on in endostereo.yaml as a boolean.
        if isinstance(self.instrument_masks, bool):
            self.instrument_masks = "auto" if self.instrument_masks else "off"
        self.instrument_masks = str(self.instrument_masks)

    @classmethod
    def load(cls, video_dir: str | Path, **overrides: Any) -> "ReconstructSettings":
        """Defaults, then ``video_dir/endostereo.yaml`` (its ingest keys and ``reconstruct:``
        section), then ``overrides`` (what the user passed)."""
        manifest = Manifest.load(video_dir)
        values: dict[str, Any] = {}
        for key in ("layout", "calibration", "fps", "start", "end", "every", "poses"):
            if getattr(manifest, key) is not None:
                values[key] = getattr(manifest, key)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(manifest.reconstruct) - known)
        if unknown:
            raise InputError(f"{manifest.path}: unknown reconstruct settings {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        values.update(manifest.reconstruct)
        bad = sorted(set(overrides) - known)
        if bad:
            raise TypeError(f"unknown settings {', '.join(bad)}")
        values.update(overrides)
        settings = cls(**values)
        # Paths in the manifest are relative to its folder.
        for key in ("calibration", "poses", "instrument_masks", "instrument_segmenter"):
            value = getattr(settings, key)
            if key not in overrides and key in values and value not in (None, "static", "estimate", "auto", "off",
                                                                        "default"):
                setattr(settings, key, str(Path(video_dir) / value))
        return settings

    def validate(self) -> None:
        """Raise InputError for a value no run can use."""
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise InputError(message)

        need(self.matcher in MATCHERS, f"--matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        need(self.mode in ("exact", "fast"), f"--mode must be exact or fast, got {self.mode!r}")
        need(self.stride >= 1, f"--stride must be >= 1, got {self.stride}")
        need(self.sttr_max_width >= 0, f"--sttr-max-width must be >= 0 px, got {self.sttr_max_width}")
        try:
            self.sttr_scales = check_scales(self.sttr_scales)
        except ValueError as e:
            raise InputError(f"--sttr-scales: {e}") from None
        need(isinstance(self.sttr_refine, int) and not isinstance(self.sttr_refine, bool) and self.sttr_refine >= 0,
             f"--sttr-refine must be a whole number of rounds >= 0 (0: no refinement), got {self.sttr_refine!r}")
        need(self.agreement_px > 0, f"--agreement must be a positive number of px, got {self.agreement_px}")
        need(self.max_roughness_px >= 0, f"--max-roughness must be >= 0 px, got {self.max_roughness_px}")
        need(self.max_spread_px >= 0, f"--max-spread must be >= 0 px, got {self.max_spread_px}")
        need(0.0 <= self.occlusion_threshold <= 1.0, f"--occlusion-threshold must lie in [0, 1], got {self.occlusion_threshold}")
        need(self.min_confidence is None or 0.0 <= self.min_confidence <= 1.0,
             f"--min-confidence must lie in [0, 1], got {self.min_confidence}")
        need(self.speckle_size >= 0, f"--speckle-size must be >= 0 px per megapixel, got {self.speckle_size}")
        need(bool(str(self.instrument_masks).strip()), "--instrument-masks must be auto, off or a folder of masks")
        need(self.instrument_margin_px >= 0, f"--instrument-margin must be >= 0 px, got {self.instrument_margin_px}")
        near, far = self.depth_range_mm
        need(0 < near < far, f"--depth-range needs 0 < NEAR < FAR, got {near} {far}")
        need(self.voxel_size_mm > 0, f"--voxel-size must be positive, got {self.voxel_size_mm}")
        need(self.truncation_mm >= self.voxel_size_mm,
             f"--truncation ({self.truncation_mm} mm) must be at least the voxel size ({self.voxel_size_mm} mm)")
        need(self.scene in SCENES, f"--scene must be static or dynamic, got {self.scene!r}")
        need(self.memory_s > 0, f"--memory-s must be a positive number of seconds, got {self.memory_s}")
        need(self.keyframe_every >= 1, f"--keyframe-every must be >= 1 frame, got {self.keyframe_every}")
        need(self.depth_frame in ("rectified", "raw"), f"--depth-frame must be rectified or raw, got {self.depth_frame!r}")
        need(self.rerun.split("=", 1)[0] in RERUN_MODES, f"--rerun must be save, spawn, connect[=URL] or off, got {self.rerun!r}")
        need(self.prefetch >= 1, f"--prefetch must be >= 1, got {self.prefetch}")
        need(self.partial_mesh_every >= 0, f"--mesh-every must be >= 0, got {self.partial_mesh_every}")
        need(not (self.resume and self.overwrite), "--resume and --overwrite exclude each other")
        FrameRange(self.start, self.end, self.every)
        if self.matcher != "sttr+sgbm" and (self.agreement_px, self.max_roughness_px, self.max_spread_px) != (
                DEFAULT_AGREEMENT_PX, DEFAULT_MAX_ROUGHNESS_PX, DEFAULT_MAX_SPREAD_PX):
            log.warning("--agreement, --max-roughness and --max-spread are for --matcher sttr+sgbm; --matcher %s "
                        "ignores them", self.matcher)
        elif len(self.sttr_scales) == 1 and self.max_spread_px != DEFAULT_MAX_SPREAD_PX:
            log.warning("--max-spread compares STTR's sizes; with --sttr-scales %g there is one, so it does nothing",
                        self.sttr_scales[0])
        if self.scene == "static":
            # Not an error (a manifest may keep them for other runs), but say they do nothing here.
            unused = [f"{flag} {value:g}" for flag, value, default in (
                ("--memory-s", self.memory_s, DEFAULT_MEMORY_S),
                ("--keyframe-every", self.keyframe_every, DEFAULT_KEYFRAME_EVERY)) if value != default]
            if unused:
                log.warning("%s: for --scene dynamic only; this static run ignores %s (add --scene dynamic "
                            "to use %s)", " and ".join(unused), *(("them",) * 2 if len(unused) > 1 else ("it",) * 2))

    @property
    def uses_sttr(self) -> bool:
        """Whether the matcher runs the STTR network (weights, stride, mode, adaptation)."""
        return "sttr" in self.matcher.split("+")

    @property
    def confidence_threshold(self) -> float:
        """The minimum confidence in force: the one given, else the matcher's default."""
        return DEFAULT_MIN_CONFIDENCE[self.matcher] if self.min_confidence is None else float(self.min_confidence)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["depth_range_mm"] = list(self.depth_range_mm)
        data["sttr_scales"] = list(self.sttr_scales) if isinstance(self.sttr_scales, tuple) else self.sttr_scales
        data["confidence_threshold"] = self.confidence_threshold  # what ran, whoever chose it
        return data

    def fingerprint(self) -> dict:
        """The settings that determine results (compared on resume); which ones depends on the
        :data:`FINGERPRINT_DECIDED_BY` settings."""
        skip = _RUN_CONTROL + (_DYNAMIC_ONLY if self.scene == "static" else ()) \
            + (_MASKING_ONLY if self.instrument_masks == "off" else ()) \
            + (_SEGMENTER_ONLY if self.instrument_masks != "auto" else ()) \
            + (_CONSENSUS_ONLY if self.matcher != "sttr+sgbm" else ()) \
            + (_STTR_ONLY if not self.uses_sttr else ()) \
            + (_SEVERAL_SIZES_ONLY if self._one_size() else ())
        return {k: v for k, v in self.to_dict().items() if k not in skip}

    def _one_size(self) -> bool:
        return isinstance(self.sttr_scales, tuple) and len(self.sttr_scales) == 1
