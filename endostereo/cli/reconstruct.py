"""``endostereo reconstruct VIDEO_DIR``: depth per frame and a fused mesh (a thin layer over
:func:`endostereo.pipeline.reconstruct`)."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from endostereo.calibration.rectify import DEFAULT_ALPHA
from endostereo.cli import _batch
from endostereo.cli._args import REFINE_HELP, rounds, scales
from endostereo.cli.adapt import add_adapt_arguments, config_from_args
from endostereo.depth import DEFAULT_DEPTH_RANGE_MM, DEFAULT_SPECKLE_PX_PER_MPX
from endostereo.fusion import DEFAULT_KEYFRAME_EVERY, DEFAULT_MEMORY_S, DEFAULT_TRUNCATION_MM, DEFAULT_VOXEL_SIZE_MM
from endostereo.instruments import DEFAULT_INSTRUMENT_MARGIN_PX
from endostereo.io.manifest import LAYOUTS
from endostereo.errors import InputError
from endostereo.matching.consensus import DEFAULT_AGREEMENT_PX, DEFAULT_MAX_ROUGHNESS_PX, DEFAULT_MAX_SPREAD_PX
from endostereo.matching.sttr import DEFAULT_SCALES
from endostereo.pipeline import DEFAULT_OUT_NAME, MATCHERS, ReconstructSettings, reconstruct
from endostereo.pipeline.settings import DEFAULT_STTR_MAX_WIDTH_PX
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


def _depth_range(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of mm, got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="depth maps and a fused mesh from a stereo recording",
        description=(
            "Rectify every frame, run the stereo matcher (by default STTR, with SGBM as a cross-check), drop pixels that "
            "are occluded, unconfident or outside the depth range, convert disparity to metric depth "
            "(mm), and fuse a TSDF mesh (Open3D VoxelBlockGrid). Decoding and fusion run on threads "
            "beside the matcher; every finished frame is journaled so --resume loses nothing."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    S = argparse.SUPPRESS  # unset flags fall back to endostereo.yaml, then the defaults
    p.add_argument("video_dir", metavar="VIDEO_DIR", nargs="+",
                   help="folder with the recording and its calibration; several, a glob or a list file run as a batch")
    p.add_argument("--out", default=None, metavar="OUT", help="output folder (default VIDEO_DIR/endostereo)")

    g = p.add_argument_group("input")
    g.add_argument("--layout", choices=LAYOUTS, default=S, help="VIDEO_DIR layout (default: detected)")
    g.add_argument("--calibration", default=S, metavar="FILE", help="calibration file (default: found in VIDEO_DIR)")
    g.add_argument("--fps", type=float, default=S, help="frame rate (default: manifest, then the video, then 30)")
    g.add_argument("--start", type=int, default=S, metavar="N", help="first frame (default 0)")
    g.add_argument("--end", type=int, default=S, metavar="N", help="stop before frame N (exclusive; default: the last)")
    g.add_argument("--every", type=int, default=S, metavar="K", help="process every K-th frame (default 1)")
    g.add_argument("--alpha", type=float, default=S,
                   help=f"rectification free scaling: 0 only valid pixels, 1 all pixels, -1 OpenCV's default (default {DEFAULT_ALPHA:g})")

    g = p.add_argument_group("matching")
    g.add_argument("--matcher", choices=MATCHERS, default=S, help="stereo matcher: sttr+sgbm (default: STTR cross-checked by SGBM, the most accurate "
                        "mesh), sttr (densest) or sgbm (fastest)")
    g.add_argument("--model", default=S, metavar="default|FILE", help="STTR weights (default: the shipped ones)")
    g.add_argument("--agreement", dest="agreement_px", type=float, default=S, metavar="PX",
                   help=f"sttr+sgbm: where both answer and agree within PX their mean is kept (weighted by "
                        f"inverse variance where STTR ran at a fraction of the size); where they "
                        f"disagree, SGBM's answer if STTR's disparity is rough there, else SGBM's "
                        f"untrusted (confidence 0) (default {DEFAULT_AGREEMENT_PX:g})")
    g.add_argument("--max-roughness", dest="max_roughness_px", type=float, default=S, metavar="PX",
                   help=f"sttr+sgbm: STTR's disparity is smooth around a pixel when the 5x5 around it lies "
                        f"within PX (RMS) of a plane; only smooth STTR pixels fill SGBM's holes, rough ones "
                        f"are untrusted (confidence 0) (default {DEFAULT_MAX_ROUGHNESS_PX:g})")
    g.add_argument("--max-spread", dest="max_spread_px", type=float, default=S, metavar="PX",
                   help=f"sttr+sgbm: STTR counts as smooth only where its answers at its sizes (--sttr-scales) lie "
                        f"within PX of each other; where they spread further the network guesses "
                        f"(default {DEFAULT_MAX_SPREAD_PX:g})")
    g.add_argument("--stride", type=int, default=S, help="STTR attention stride; larger is faster and coarser (default 3)")
    g.add_argument("--sttr-max-width", dest="sttr_max_width", type=int, default=S, metavar="PX",
                   help="match wider pairs with STTR at 1/k of their size (the smallest whole k that brings them "
                        f"within PX), its outputs resized back; 0: always at full size (default {DEFAULT_STTR_MAX_WIDTH_PX})")
    g.add_argument("--sttr-scales", dest="sttr_scales", type=scales, default=S, metavar="F,F,...",
                   help="match with STTR at these fractions of that size and keep the per-pixel median of the "
                        "answers, which drops most errors one size makes alone; 1: the working size alone, in "
                        "60 %% of the default's network time "
                        f"(default {','.join(f'{f:g}' for f in DEFAULT_SCALES)}; docs/sttr.md, \"Multi-scale matching\")")
    g.add_argument("--sttr-refine", dest="sttr_refine", type=rounds, default=S, metavar="N",
                   help=REFINE_HELP)
    g.add_argument("--mode", choices=("exact", "fast"), default=S,
                   help="exact: float32; fast: bfloat16 matrix products (STTR only; default exact)")
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default=S,
                   help="where STTR and the TSDF run (default auto: CUDA when present)")
    g.add_argument("--adapt", type=float, default=None, metavar="MINUTES",
                   help="first adapt STTR to this recording for MINUTES (self-supervised, see 'endostereo adapt "
                        "--help'); the weights go to OUT/adapted_sttr.pt, --resume reuses them")
    add_adapt_arguments(g)

    g = p.add_argument_group("filtering and depth")
    g.add_argument("--occlusion-threshold", type=float, default=S, metavar="P",
                   help="drop pixels whose occlusion probability exceeds P (default 0.5)")
    g.add_argument("--min-confidence", type=float, default=S, metavar="C",
                   help="drop pixels whose confidence is below C (default 0.2 for STTR and sttr+sgbm, 0 for SGBM; "
                        "sttr+sgbm at 0 keeps the pixels it does not trust too)")
    g.add_argument("--speckle-size", type=float, default=S, metavar="N",
                   help="drop speckles: connected regions of at most N px per megapixel of the image whose "
                        "disparity breaks off from their surroundings by more than 1 px (default "
                        f"{DEFAULT_SPECKLE_PX_PER_MPX:g}; 0 keeps them)")
    g.add_argument("--depth-range", type=_depth_range, nargs=2, default=S, metavar=("NEAR", "FAR"),
                   help="keep depths within NEAR..FAR mm (default %g %g)" % DEFAULT_DEPTH_RANGE_MM)

    g = p.add_argument_group("instruments")
    g.add_argument("--instrument-masks", default=S, metavar="auto|off|DIR",
                   help="auto (default): the built-in segmenter finds instruments in each rectified left frame; "
                        "DIR: your masks, one image per raw left frame named by frame number (000012.png, "
                        "frame012.png), non-zero = instrument, as EndoVis ships them; off: fuse everything. "
                        "Masked pixels never reach the mesh; the masks go to OUT/instrument/")
    g.add_argument("--instrument-segmenter", default=S, metavar="FILE",
                   help="weights for --instrument-masks auto (default: the shipped ones; endostereo train-instruments)")
    g.add_argument("--instrument-margin", dest="instrument_margin_px", type=int, default=S, metavar="PX",
                   help=f"also drop PX pixels around each instrument, where depth edges bleed (default "
                        f"{DEFAULT_INSTRUMENT_MARGIN_PX})")

    g = p.add_argument_group("fusion")
    g.add_argument("--voxel-size", type=float, default=S, metavar="MM", help=f"TSDF voxel size in mm (default {DEFAULT_VOXEL_SIZE_MM:g})")
    g.add_argument("--truncation", type=float, default=S, metavar="MM", help=f"TSDF truncation distance in mm (default {DEFAULT_TRUNCATION_MM:g})")
    g.add_argument("--mesh-min-weight", type=float, default=S, metavar="W",
                   help="keep surface seen by at least W frames (default min(3, frames fused))")
    g.add_argument("--poses", default=S, metavar="static|estimate|FILE",
                   help="camera poses: static (default), estimate (frame-to-model tracking) or a file "
                        "(4x4 per frame, 'frame [time] 4x4' lines, or TUM)")
    g.add_argument("--pose-unit", choices=("mm", "cm", "m"), default=S, help="translation unit of a poses file (default mm)")
    g.add_argument("--scene", default=S, metavar="static|dynamic",
                   help="static (default): a rigid scene, every observation counts alike; dynamic: breathing "
                        "tissue and moving instruments, old observations fade and a mesh is kept per keyframe")
    g.add_argument("--memory-s", type=float, default=S, metavar="S",
                   help=f"--scene dynamic: half-life of an observation, seconds of frame time; a surface unseen "
                        f"for S seconds leaves the mesh (default {DEFAULT_MEMORY_S:g})")
    g.add_argument("--keyframe-every", type=int, default=S, metavar="N",
                   help=f"--scene dynamic: write OUT/meshes/NNNNNN.ply every N processed frames (default {DEFAULT_KEYFRAME_EVERY})")

    g = p.add_argument_group("outputs")
    g.add_argument("--depth-frame", choices=("rectified", "raw"), default=S,
                   help="raw: also write depth_raw/ in the raw left image (SCARED's ground-truth view)")
    g.add_argument("--rerun", default=S, metavar="MODE",
                   help="save (OUT/recording.rrd, default), spawn (a viewer), connect[=URL], or off")
    g.add_argument("--mesh-every", dest="partial_mesh_every", type=int, default=S, metavar="N",
                   help="send the mesh so far to Rerun every N frames, 0 never (default 30)")

    g = p.add_argument_group("run control")
    g.add_argument("--resume", action="store_true", default=S, help="continue a previous run in OUT")
    g.add_argument("--overwrite", action="store_true", default=S, help="discard a previous run in OUT")
    g.add_argument("--strict", action="store_true", default=S, help="a corrupt frame is fatal (default: reported and skipped)")
    g.add_argument("--prefetch", type=int, default=S, metavar="N", help="frames decoded and rectified ahead (default 4)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    _batch.add_arguments(p)
    p.set_defaults(func=run)


def overrides_from_args(args: argparse.Namespace) -> dict:
    """The settings the user gave as flags (``ReconstructSettings`` field names); flags left out
    fall back to VIDEO_DIR's endostereo.yaml, then the defaults."""
    skip = {"video_dir", "out", "quiet", "func", "command", "adapt", "adapt_steps", "adapt_crop", "adapt_lr",
            "adapt_train", *_batch.DESTS}
    given = {k: v for k, v in vars(args).items() if k not in skip}
    if "depth_range" in given:
        given["depth_range_mm"] = tuple(given.pop("depth_range"))
    for flag, field_name in (("voxel_size", "voxel_size_mm"), ("truncation", "truncation_mm")):
        if flag in given:
            given[field_name] = given.pop(flag)
    if args.quiet:
        given["progress"] = False
    return given


def settings_from_args(args: argparse.Namespace) -> ReconstructSettings:
    """Settings of VIDEO_DIR's manifest overridden by the flags the user gave."""
    return ReconstructSettings.load(args.video_dir, **overrides_from_args(args))


def _adapted(args: argparse.Namespace, settings: ReconstructSettings) -> ReconstructSettings:
    """The settings with STTR adapted to the recording first (``--adapt``): its weights in
    OUT/adapted_sttr.pt, which ``--resume`` reuses instead of adapting again."""
    from endostereo.io.frames import FrameRange
    from endostereo.pipeline.journal import has_previous_run, read_report
    from endostereo.train.adapt import adapt_recording

    if not settings.uses_sttr:
        raise InputError("--adapt adapts STTR: it cannot go with --matcher sgbm")
    settings.validate()
    out = Path(args.out) if args.out else Path(args.video_dir) / DEFAULT_OUT_NAME
    weights = out / ADAPTED_WEIGHTS_NAME
    # Refuse before spending minutes on a run that cannot start: a resume must continue a run
    # made with these very weights, or frames of two networks would be fused together.
    if has_previous_run(out, settings) and settings.resume:
        before = (read_report(out) or {}).get("settings_fingerprint", {}).get("model")
        if before != str(weights) or not weights.is_file():
            raise InputError(f"cannot resume {out} with --adapt: the previous run used "
                             f"{before or 'other weights'}{'' if weights.is_file() else f' and {weights} is gone'}; "
                             "resume without --adapt, or --overwrite")
        return dataclasses.replace(settings, model=str(weights))
    out.mkdir(parents=True, exist_ok=True)
    result = adapt_recording(args.video_dir, weights, model=settings.model,
                             cfg=config_from_args(args, args.adapt, stride=settings.stride),
                             frames=FrameRange(settings.start, settings.end, settings.every), device=settings.device,
                             layout=settings.layout, calibration=settings.calibration, progress=settings.progress)
    print(f"adapted STTR in {result.steps} steps: held-out score {result.score_before:.2f} % -> "
          f"{result.score_after:.2f} %{'' if result.improved else ' (no gain: the starting weights are kept)'}")
    return dataclasses.replace(settings, model=str(weights))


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
