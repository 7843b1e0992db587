"""``endostereo reconstruct VIDEO_DIR``: depth per frame and a fused mesh (a thin layer over
:func:`endostereo.pipeline.reconstruct`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from endostereo.cli import _batch
from endostereo.cli._args import add_group, given_settings
from endostereo.cli.adapt import add_adapt_arguments, config_from_args
from endostereo.errors import InputError
from endostereo.pipeline import DEFAULT_OUT_NAME, GROUPS, ReconstructSettings, reconstruct
from endostereo.sinks.progress import log_above_progress_bars

#: Where ``--adapt`` writes its weights, in OUT.
ADAPTED_WEIGHTS_NAME = "adapted_sttr.pt"

EPILOG = """\
VIDEO_DIR holds one recording and its calibration:
  left.mp4 + right.mp4 | rgb.mp4 (top-bottom, SCARED) | stereo.mp4 (side-by-side)
  | left/ + right/ (PNG, 8/16-bit) | left.png + right.png (one pair),
  plus endoscope_calibration.yaml | calibration.json | calibration.yaml, and optionally
  endostereo.yaml (layout, files, calibration, fps, start/end/every, poses, reconstruct: {...}).

examples:
  endostereo reconstruct case/                          # STTR checked by SGBM, static camera, outputs in case/endostereo/
  endostereo reconstruct case/ --matcher sttr           # STTR alone: the densest depth, less accurate
  endostereo reconstruct case/ --matcher sgbm           # classical matcher alone, no weights needed
  endostereo reconstruct case/ --poses estimate         # moving scope: frame-to-model tracking
  endostereo reconstruct case/ --poses poses.txt        # known poses (4x4 per frame or TUM)
  endostereo reconstruct case/ --start 100 --end 400 --every 2 --depth-frame raw
  endostereo reconstruct case/ --scene dynamic          # breathing tissue, moving instruments
  endostereo reconstruct case/ --instrument-masks masks/  # your instrument masks instead of the segmenter
  endostereo reconstruct case/ --resume                 # continue an interrupted run
  endostereo reconstruct case/ --rerun spawn            # watch it live in the Rerun viewer

outputs (OUT = --out, default VIDEO_DIR/endostereo):
  depth/NNNNNN.exr       float32 depth in mm of the rectified left view, NaN where dropped
  depth_raw/NNNNNN.exr   (--depth-frame raw) depth resampled to the raw left image
  confidence/NNNNNN.exr  float32 confidence in [0, 1]
  occlusion/NNNNNN.png   occlusion probability x 255
  instrument/NNNNNN.png  255 where an instrument was found and masked out (--instrument-masks)
  mesh.ply               fused mesh, mm, in the first frame's raw left camera (calibration camera 1)
  meshes/NNNNNN.ply      (--scene dynamic) the surface at each keyframe, same frame and units
  trajectory.txt         TUM poses (time_s tx ty tz qx qy qz qw) of the raw left camera, mm
  rectification.yaml     R1 R2 P1 P2 Q, image size, alpha
  recording.rrd          Rerun recording (endostereo review OUT)
  report.json            settings, versions, frames done/skipped, seconds per stage; "status"
  frames.jsonl           journal of finished frames (what --resume continues from)

See docs/reconstruct.md for every option and decision.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="depth maps and a fused mesh from a stereo recording",
        description=(
            "Rectify every frame, run the stereo matcher (by default STTR, with SGBM as a cross-check), drop pixels that "
            "are occluded, unconfident or outside the depth range, convert disparity to metric depth "
            "(mm), and fuse a TSDF mesh (Open3D VoxelBlockGrid). Decoding and fusion run on threads "
            "beside the matcher; every finished frame is journaled so --resume loses nothing. Flags left out "
            "fall back to VIDEO_DIR/endostereo.yaml, then the defaults shown."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video_dir", metavar="VIDEO_DIR", nargs="+",
                   help="folder with the recording and its calibration; several, a glob or a list file run as a batch")
    p.add_argument("--out", default=None, metavar="OUT", help="output folder (default VIDEO_DIR/endostereo)")
    titles = {"ingest": "input", "matching": "matching", "filtering": "filtering and depth",
              "instruments": "instruments", "fusion": "fusion", "outputs": "outputs", "run": "run control"}
    for name, cls in GROUPS.items():
        g = add_group(p, cls, titles[name])
        if name == "matching":
            g.add_argument("--adapt", type=float, default=None, metavar="MINUTES",
                           help="first adapt STTR to this recording for MINUTES (self-supervised, see 'endostereo "
                                "adapt --help'); the weights go to OUT/adapted_sttr.pt, --resume reuses them")
            add_adapt_arguments(g)
    _batch.add_arguments(p)
    p.set_defaults(func=run)


def overrides_from_args(args: argparse.Namespace) -> dict:
    """The settings the user gave as flags (field names of the settings groups); flags left out
    fall back to VIDEO_DIR's endostereo.yaml, then the defaults."""
    return given_settings(args, *GROUPS.values())


def settings_from_args(args: argparse.Namespace) -> ReconstructSettings:
    """Settings of VIDEO_DIR's manifest overridden by the flags the user gave."""
    return ReconstructSettings.load(args.video_dir, **overrides_from_args(args))


def _adapted(args: argparse.Namespace, settings: ReconstructSettings) -> ReconstructSettings:
    """The settings with STTR adapted to the recording first (``--adapt``): its weights in
    OUT/adapted_sttr.pt, which ``--resume`` reuses instead of adapting again."""
    from endostereo.pipeline.journal import check_format, has_previous_run, read_report
    from endostereo.train.adapt import adapt_recording

    if not settings.matching.uses_sttr:
        raise InputError("--adapt adapts STTR: it cannot go with --matcher sgbm")
    settings.validate()
    out = Path(args.out) if args.out else Path(args.video_dir) / DEFAULT_OUT_NAME
    weights = out / ADAPTED_WEIGHTS_NAME
    # Refuse before spending minutes on a run that cannot start: a resume must continue a run
    # made with these very weights, or frames of two networks would be fused together.
    if has_previous_run(out, settings) and settings.run.resume:
        report = read_report(out) or {}
        if report:
            check_format(out, report)
        before = report.get("settings_fingerprint", {}).get("matching", {}).get("model")
        if before != str(weights) or not weights.is_file():
            raise InputError(f"cannot resume {out} with --adapt: the previous run used "
                             f"{before or 'other weights'}{'' if weights.is_file() else f' and {weights} is gone'}; "
                             "resume without --adapt, or --overwrite")
        return settings.replace(model=str(weights))
    out.mkdir(parents=True, exist_ok=True)
    result = adapt_recording(args.video_dir, weights, model=settings.matching.model,
                             cfg=config_from_args(args, args.adapt, stride=settings.matching.stride),
                             frames=settings.ingest.frames, device=settings.run.device,
                             layout=settings.ingest.layout, calibration=settings.ingest.calibration,
                             progress=settings.run.progress)
    print(f"adapted STTR in {result.steps} steps: held-out score {result.score_before:.2f} % -> "
          f"{result.score_after:.2f} %{'' if result.improved else ' (no gain: the starting weights are kept)'}")
    return settings.replace(model=str(weights))


def run(args: argparse.Namespace) -> int:
    log_above_progress_bars()
    if _batch.wanted(args):
        if args.adapt is not None:
            raise InputError("--adapt works on one recording at a time: run 'endostereo adapt' per case, then "
                             "the batch with --model")
        return _batch.run(args, overrides_from_args(args))
    args.video_dir = args.video_dir[0]
    settings = settings_from_args(args)
    if args.adapt is not None:
        settings = _adapted(args, settings)
    summary = reconstruct(args.video_dir, args.out, settings)
    report = summary.report
    timing = report.get("timing", {})
    frames = report["frames"]
    mesh = report.get("mesh", {})
    print(f"{frames['done']}/{frames['selected']} frames done, {len(frames['skipped'])} skipped -> {summary.out_dir}")
    if timing.get("frames_per_s"):
        print(f"  {timing['frames_per_s']:.2f} frames/s (matcher alone {timing['matcher_frames_per_s']:.2f}); "
              f"bottleneck: {timing['bottleneck']}")
    print(f"  mesh: {mesh.get('vertices', 0)} vertices, {mesh.get('triangles', 0)} triangles in {summary.out_dir / 'mesh.ply'}")
    if "keyframes" in mesh:
        print(f"  keyframe meshes: {mesh['keyframes']['count']} in {summary.out_dir / 'meshes'}")
    return 0
