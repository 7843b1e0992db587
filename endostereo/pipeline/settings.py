"""``ReconstructSettings``: every option of ``endostereo reconstruct``, in groups owned by the
packages they configure.

=================  ==========================================  ==============================
group              class                                       package
=================  ==========================================  ==============================
ingest             :class:`IngestSettings`                     pipeline (opens VIDEO_DIR)
matching           :class:`~endostereo.matching.MatchingSettings`  matching
filtering          :class:`~endostereo.depth.FilterSettings`   depth
instruments        :class:`~endostereo.instruments.settings.InstrumentSettings`  instruments
fusion             :class:`~endostereo.fusion.FusionSettings`  fusion
outputs            :class:`~endostereo.sinks.settings.OutputSettings`  sinks
run                :class:`RunSettings`                        pipeline (run control)
=================  ==========================================  ==============================

Field names are unique across the groups: they are the keys of ``endostereo.yaml``'s
``reconstruct:`` section and of :meth:`ReconstructSettings.from_values`. A run's fingerprint is
every group but run control, each keeping the fields that decide its results; resume compares it
and the report format version (:data:`REPORT_FORMAT_VERSION`).
"""
from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from endostereo.calibration.rectify import DEFAULT_ALPHA
from endostereo.depth import FilterSettings
from endostereo.errors import InputError
from endostereo.fusion import FusionSettings
from endostereo.instruments.settings import InstrumentSettings
from endostereo.io.frames import FrameRange
from endostereo.io.manifest import LAYOUTS, Manifest
from endostereo.matching import DEFAULT_STTR_MAX_WIDTH_PX, MATCHERS, MatchingSettings
from endostereo.options import flag_of, option, options_of, require
from endostereo.sinks.settings import OutputSettings

log = logging.getLogger("endostereo.pipeline")

#: The layout of report.json and of what a run leaves to resume from. A run of another version is
#: never resumed: finish it with the endostereo that made it, or start over (--overwrite).
REPORT_FORMAT_VERSION = 2
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class IngestSettings:
    """Which recording, which frames, how it is rectified (None: from ``endostereo.yaml``, else
    detected / the default)."""

    layout: str | None = option(None, "--layout", choices=LAYOUTS, show_default=False,
                                help="VIDEO_DIR layout (default: detected)")
    calibration: str | None = option(None, "--calibration", metavar="FILE", show_default=False,
                                     help="calibration file (default: found in VIDEO_DIR)")
    fps: float | None = option(None, "--fps", type=float, show_default=False,
                               help="frame rate (default: manifest, then the video, then 30)")
    start: int = option(0, "--start", type=int, metavar="N", help="first frame")
    end: int | None = option(None, "--end", type=int, metavar="N", show_default=False,
                             help="stop before frame N (exclusive; default: the last)")
    every: int = option(1, "--every", type=int, metavar="K", help="process every K-th frame")
    alpha: float = option(DEFAULT_ALPHA, "--alpha", type=float,
                          help="rectification free scaling: 0 only valid pixels, 1 all pixels, -1 OpenCV's default")

    @property
    def frames(self) -> FrameRange:
        return FrameRange(self.start, self.end, self.every)

    def relevant(self) -> dict:
        """The fields that decide results. The layout and the calibration's path do not (the
        input's identity is checked through the rectification), nor does the last frame: a
        resumed run may go further."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ("layout", "calibration", "end")}

    def validate(self) -> None:
        """Raise InputError for a frame range no run can use."""
        self.frames


@dataclass(frozen=True)
class RunSettings:
    """Run control: what changes how a run goes, never its results."""

    resume: bool = option(False, "--resume", action="store_true", show_default=False,
                          help="continue a previous run in OUT")
    overwrite: bool = option(False, "--overwrite", action="store_true", show_default=False,
                             help="discard a previous run in OUT")
    strict: bool = option(False, "--strict", action="store_true", show_default=False,
                          help="a corrupt frame is fatal (default: reported and skipped)")
    prefetch: int = option(4, "--prefetch", type=int, metavar="N", help="frames decoded and rectified ahead")
    progress: bool = option(True, "--quiet", action="store_false", show_default=False, help="no progress bar")
    device: str = option("auto", "--device", choices=DEVICES,
                         help="where STTR, the segmenter and the TSDF run (auto: CUDA when present)")

    def validate(self) -> None:
        require(self.prefetch >= 1, f"{flag_of(self, 'prefetch')} must be >= 1, got {self.prefetch}")
        require(not (self.resume and self.overwrite), "--resume and --overwrite exclude each other")


#: Group name -> class, in the order of ``--help``.
GROUPS: dict[str, type] = {"ingest": IngestSettings, "matching": MatchingSettings, "filtering": FilterSettings,
                           "instruments": InstrumentSettings, "fusion": FusionSettings, "outputs": OutputSettings,
                           "run": RunSettings}
#: Field name -> its group's name.
GROUP_OF: dict[str, str] = {f.name: name for name, cls in GROUPS.items() for f in dataclasses.fields(cls)}
assert len(GROUP_OF) == sum(len(dataclasses.fields(cls)) for cls in GROUPS.values()), "field names must be unique"
#: Settings that name files, relative to VIDEO_DIR when the manifest gives them.
PATH_SETTINGS = ("calibration", "poses", "instrument_masks", "instrument_segmenter")
_NOT_PATHS = ("static", "estimate", "auto", "dataset", "off", "default")


@dataclass(frozen=True)
class ReconstructSettings:
    """Every option of ``endostereo reconstruct``, one frozen group per package.

    Build it with :meth:`load` (defaults, then VIDEO_DIR's manifest, then overrides) or
    :meth:`from_values` (field names, any group); change it with :meth:`replace`.
    """

    ingest: IngestSettings = field(default_factory=IngestSettings)
    matching: MatchingSettings = field(default_factory=MatchingSettings)
    filtering: FilterSettings = field(default_factory=FilterSettings)
    instruments: InstrumentSettings = field(default_factory=InstrumentSettings)
    fusion: FusionSettings = field(default_factory=FusionSettings)
    outputs: OutputSettings = field(default_factory=OutputSettings)
    run: RunSettings = field(default_factory=RunSettings)

    @classmethod
    def from_values(cls, **values: Any) -> "ReconstructSettings":
        """Settings from field names of any group (``matcher="sgbm", voxel_size_mm=1.0``).

        Raises:
            TypeError: a name no group has.
        """
        unknown = sorted(set(values) - set(GROUP_OF))
        if unknown:
            raise TypeError(f"unknown settings {', '.join(unknown)}")
        by_group: dict[str, dict] = {name: {} for name in GROUPS}
        for key, value in values.items():
            by_group[GROUP_OF[key]][key] = value
        return cls(**{name: GROUPS[name](**kw) for name, kw in by_group.items()})

    def replace(self, **values: Any) -> "ReconstructSettings":
        """A copy with the named fields (of any group) changed."""
        unknown = sorted(set(values) - set(GROUP_OF))
        if unknown:
            raise TypeError(f"unknown settings {', '.join(unknown)}")
        groups = {}
        for name in GROUPS:
            mine = {k: v for k, v in values.items() if GROUP_OF[k] == name}
            groups[name] = dataclasses.replace(getattr(self, name), **mine) if mine else getattr(self, name)
        return ReconstructSettings(**groups)

    @classmethod
    def load(cls, video_dir: str | Path, **overrides: Any) -> "ReconstructSettings":
        """Defaults, then ``video_dir/endostereo.yaml`` (its ingest keys and ``reconstruct:``
        section), then ``overrides`` (what the user passed, field names).

        Raises:
            InputError: the manifest names a setting no group has.
            TypeError: an override no group has.
        """
        manifest = Manifest.load(video_dir)
        values: dict[str, Any] = {key: getattr(manifest, key) for key in
                                  ("layout", "calibration", "fps", "start", "end", "every", "poses")
                                  if getattr(manifest, key) is not None}
        unknown = sorted(set(manifest.reconstruct) - set(GROUP_OF))
        if unknown:
            raise InputError(f"{manifest.path}: unknown reconstruct settings {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(GROUP_OF))})")
        values.update(manifest.reconstruct)
        # Paths in the manifest are relative to its folder.
        for key in PATH_SETTINGS:
            value = values.get(key)
            if isinstance(value, str) and value not in _NOT_PATHS:
                values[key] = str(Path(video_dir) / value)
        bad = sorted(set(overrides) - set(GROUP_OF))
        if bad:
            raise TypeError(f"unknown settings {', '.join(bad)}")
        values.update(overrides)
        try:
            return cls.from_values(**values)
        except (TypeError, InputError) as exc:  # a manifest value of the wrong kind for a group's field
            raise InputError(f"{manifest.path or video_dir}: {exc}") from None

    def validate(self) -> None:
        """Raise InputError, naming the flag, for a value no run can use; warn about settings this
        run ignores."""
        for name in GROUPS:
            getattr(self, name).validate()
        m = self.matching
        unused = m.unused()
        if unused:
            log.warning("--matcher %s ignores %s", m.matcher, ", ".join(unused))
        elif m.matcher == "sttr+sgbm":
            for field, why in m.inert().items():
                if getattr(m, field) != getattr(MatchingSettings, field):
                    log.warning(why)
        unused = self.fusion.unused()
        if unused:
            # Not an error (a manifest may keep them for other runs), but say they do nothing here.
            log.warning("%s: for --scene dynamic only; this static run ignores %s (add --scene dynamic to use %s)",
                        " and ".join(unused), *(("them",) * 2 if len(unused) > 1 else ("it",) * 2))

    @property
    def confidence_threshold(self) -> float:
        """The minimum confidence in force: the one given, else the matcher's default."""
        return self.filtering.confidence_threshold(self.matching.matcher)

    def to_dict(self) -> dict:
        """Every setting, by group (what report.json records), plus the confidence threshold, the
        refinement rounds and SGBM's width in force."""
        data = {name: dataclasses.asdict(getattr(self, name)) for name in GROUPS}
        data["matching"]["sttr_scales"] = list(self.matching.sttr_scales)
        if self.filtering.depth_range_mm is not None:
            data["filtering"]["depth_range_mm"] = list(self.filtering.depth_range_mm)
        data["filtering"]["confidence_threshold"] = self.confidence_threshold  # what ran, whoever chose it
        data["matching"]["refine_rounds"] = self.matching.refine_rounds
        data["matching"]["sgbm_width_px"] = self.matching.sgbm_width_px
        return data

    def fingerprint(self) -> dict:
        """The settings that determine results (compared on resume): every group but run
        control, each with the fields that decide its results for this run; as report.json holds
        it (builtin JSON types: tuples are lists), so the two compare directly."""
        return json.loads(json.dumps({"ingest": self.ingest.relevant(), "matching": self.matching.relevant(),
                "filtering": self.filtering.relevant(self.matching.matcher),
                "instruments": self.instruments.relevant(), "fusion": self.fusion.relevant(),
                "outputs": self.outputs.relevant()}))


#: Fingerprint fields left out where they hold this value (``MatchingSettings.relevant``): SGBM's
#: width where it is 0, full size, as every run made before the setting existed ran SGBM.
_LEFT_OUT = {"sgbm_max_width": 0}


def changed_settings(before: dict, now: dict) -> list[str]:
    """``"--flag: old -> new"`` for every setting that differs between two fingerprints (a
    setting one side leaves out did not matter there and is shown as "-", or holds the value
    :data:`_LEFT_OUT` gives it)."""
    changed = []
    for group in sorted(set(before) | set(now)):
        old, new = before.get(group, {}), now.get(group, {})
        cls = GROUPS.get(group)
        for key in sorted(set(old) | set(new)):
            was, now_value = old.get(key, _LEFT_OUT.get(key, "-")), new.get(key, _LEFT_OUT.get(key, "-"))
            if was != now_value:
                name = flag_of(cls, key) if cls is not None and key in GROUP_OF else \
                    "--min-confidence (in force)" if key == "confidence_threshold" else key
                changed.append(f"{name}: {was!r} -> {now_value!r}")
    return changed


__all__ = ["DEFAULT_STTR_MAX_WIDTH_PX", "GROUPS", "GROUP_OF", "MATCHERS", "REPORT_FORMAT_VERSION", "IngestSettings",
           "ReconstructSettings", "RunSettings", "changed_settings", "options_of"]
