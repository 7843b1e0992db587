"""``endostereo rectify VIDEO_DIR --out OUT``: rectified frames and rectification.yaml."""
from __future__ import annotations

import argparse

from endostereo.calibration.rectify import DEFAULT_ALPHA
from endostereo.io.frames import FrameRange
from endostereo.io.manifest import LAYOUTS
from endostereo.pipeline import rectify_recording
from endostereo.sinks.progress import log_above_progress_bars

EPILOG = f"""\
writes:
  OUT/left/NNNNNN.png, OUT/right/NNNNNN.png   rectified views (16-bit input stays 16-bit)
  OUT/rectification.yaml                      R1, R2, P1, P2, Q, image size, alpha

alpha (OpenCV's free scaling; default {DEFAULT_ALPHA:g}): 0 keeps only valid pixels (no black
borders), 1 keeps every raw pixel, -1 is OpenCV's own default (what the published STTR
preprocessing of SCARED used, before cropping 100 px on each side).

examples:
  endostereo rectify case/ --out case_rect/
  endostereo rectify scared_keyframe/ --out rect/ --alpha -1
  endostereo rectify case/ --out rect/ --start 0 --end 100 --every 10
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rectify",
        help="write rectified stereo frames and the rectification",
        description=(
            "Rectify a recording with its calibration (OpenCV stereoRectify, zero-disparity "
            "principal points; maps computed once) and write the rectified frames as PNG."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video_dir", metavar="VIDEO_DIR", help="folder with the recording and its calibration")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder")
    p.add_argument("--alpha", type=float, default=DEFAULT_ALPHA,
                   help=f"free scaling: 0 valid pixels only, 1 all pixels, -1 OpenCV's default (default {DEFAULT_ALPHA:g})")
    p.add_argument("--layout", choices=LAYOUTS, default=None, help="VIDEO_DIR layout (default: detected)")
    p.add_argument("--calibration", default=None, metavar="FILE", help="calibration file (default: found in VIDEO_DIR)")
    p.add_argument("--start", type=int, default=0, metavar="N", help="first frame (default 0)")
    p.add_argument("--end", type=int, default=None, metavar="N", help="stop before frame N (exclusive)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="every K-th frame (default 1)")
    p.add_argument("--strict", action="store_true", help="a corrupt frame is fatal (default: skipped)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    log_above_progress_bars()
    result = rectify_recording(
        args.video_dir, args.out, alpha=args.alpha, layout=args.layout, calibration=args.calibration,
        frame_range=FrameRange(args.start, args.end, args.every), strict=args.strict, progress=not args.quiet,
    )
    skipped = f", {len(result['skipped'])} skipped" if result["skipped"] else ""
    print(f"wrote {len(result['frames'])} rectified pairs{skipped} to {args.out} ({result['rectification'].name})")
    return 0
