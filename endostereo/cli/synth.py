"""``endostereo synth``: write a synthetic laparoscopic stereo recording with exact ground truth."""
from __future__ import annotations

import argparse
import time

from endostereo.cli._args import size_wxh
from endostereo.synth.motion import MOTIONS
from endostereo.synth.deformation import PERIOD_RANGE_S
from endostereo.synth.endowrist import INSTRUMENT_STYLES
from endostereo.synth.recording import LAYOUTS, MAX_DEFORM_MM, SynthConfig, write_recording
from endostereo.synth.sensor import Effects
from endostereo.synth.world import FAMILIES

EPILOG = """\
examples:
  endostereo synth sample/ --frames 8 --size 320x256 --seed 0       # the built-in sample
  endostereo synth scared_like/ --layout top-bottom --frames 50      # SCARED-style rgb.mp4
  endostereo synth still/ --motion static --layout images            # PNG frames, fixed camera
  endostereo synth smoky/ --smoke 0.5 --blur 1.0 --instruments 2     # harder conditions
  endostereo synth clean/ --ideal                                    # no highlights, noise, vignetting
  endostereo synth moving/ --deform 5 --instrument-motion --frames 40 # breathing tissue, working tools
  endostereo synth report/ --family heldout --size 640x512           # held-out family (reporting only)
  endostereo synth keyframe_1/ --layout scared --size 640x512        # a SCARED keyframe as downloaded

OUT_DIR then works like a real recording:
  endostereo rectify OUT_DIR --out rect/   # its rectified views are the ones ground_truth/ describes
  endostereo reconstruct OUT_DIR           # compare with ground_truth/depth, ground_truth/mesh.ply

OUT_DIR gets the videos (or left/ and right/ PNG folders), endoscope_calibration.yaml (SCARED
layout), endostereo.yaml (layout, fps) and ground_truth/: disparity/ and depth/ (EXR, px and mm)
and occlusion/ (PNG) of the rectified left view for the default rectification, depth_raw/,
disparity_right/, occlusion_right/, instrument/, poses.txt, mesh.ply, rectification.yaml,
instruments/NNNNNN.ply (the instruments' surface per frame) and, when the tissue moves
(--deform, --instrument-motion), mesh/NNNNNN.ply (the tissue surface per frame).
See docs/synthetic.md for the scene and rig models and every file's units and frame.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="write a synthetic stereo endoscope recording with exact ground truth",
        description=(
            "Render a synthetic laparoscopic scene (deformed tissue with vessels, fat and wet "
            "highlights, organs, instruments entering the view, the scope's own light) seen by a "
            "random stereo endoscope (4-6 mm baseline, lens distortion, vergence, per-camera gain, "
            "sensor noise, video compression), and write it as a VIDEO_DIR with calibration and "
            "exact ground truth (disparity, depth, occlusion, poses, mesh). The same seed gives the "
            "same recording."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="folder to create (must be new or empty unless --overwrite)")
    p.add_argument("--frames", type=int, default=8, help="number of stereo frames (default 8)")
    p.add_argument("--size", type=size_wxh, default=(320, 256), metavar="WxH",
                   help="size of each view in px, even (default 320x256)")
    p.add_argument("--seed", type=int, default=0, help="random seed: the scene, rig and motion (default 0)")
    p.add_argument("--layout", choices=LAYOUTS, default="separate",
                   help="separate: left.mp4 + right.mp4; top-bottom: rgb.mp4, left on top (SCARED); "
                        "side-by-side: stereo.mp4, left on the left; images: left/ + right/ PNGs; scared, hamlyn, "
                        "stereomis, servct: that dataset's own tree as it is downloaded (docs/datasets.md) "
                        "(default separate)")
    p.add_argument("--motion", choices=MOTIONS, default="handheld",
                   help="camera motion: static, orbit (swing around the tissue) or handheld (default handheld)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    p.add_argument("--instruments", type=int, default=None, metavar="N",
                   help="number of instruments (default: 1-2 from the seed)")
    p.add_argument("--organs", type=int, default=None, metavar="N",
                   help="organs in front of the tissue wall (default: 1-2 from the seed)")
    p.add_argument("--deform", type=float, default=0.0, metavar="MM",
                   help=f"breathing amplitude in mm: the tissue (wall and organs) recedes from the scope "
                        f"and returns, periodically (period {PERIOD_RANGE_S[0]:g}-{PERIOD_RANGE_S[1]:g} s from "
                        f"the seed, zero at frame 0); each point moves 0.5-1 x MM, mostly along the view. "
                        f"0 = no breathing (default), at most {MAX_DEFORM_MM:g}")
    p.add_argument("--instrument-motion", action="store_true",
                   help="instruments work in cycles of a few seconds: enter along the shaft, sweep over the "
                        "tissue, grasp it (denting it 2-4 mm), retract out of view (default: they hover)")
    p.add_argument("--family", choices=FAMILIES, default="default",
                   help="scene family: default (the renderer the training data comes from) or heldout "
                        "(analytic shapes, solid noise textures, Cook-Torrance highlights, its own rig ranges: "
                        "a report set, never for training or tuning); default: default")
    p.add_argument("--instrument-style", choices=INSTRUMENT_STYLES, default="grasper",
                   help="grasper: grey clevis and jaws on a black shaft; endowrist: robotic tools with a bending "
                        "wrist, printed shafts from black plastic to metal, cream sleeves, polished jaws, blood; "
                        "mixed: each tool either (default grasper)")
    p.add_argument("--smoke", type=float, default=0.0, metavar="D", help="surgical smoke density 0..1 (default 0)")
    p.add_argument("--blur", type=float, default=0.0, metavar="PX", help="defocus blur sigma in px (default 0)")
    p.add_argument("--noise", type=float, default=None, metavar="S",
                   help="sensor noise scale, 0 = none (default 1; 0 with --ideal)")
    p.add_argument("--ideal", action="store_true",
                   help="no effect that differs between the views: matte tissue, no vignetting, equal gains, no noise")
    p.add_argument("--codec", default="mp4v", help="FourCC of the videos for OpenCV's VideoWriter (default mp4v)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what an earlier synth run wrote in OUT_DIR (other files are kept)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    effects = Effects.ideal() if args.ideal else Effects()
    if args.noise is not None:
        effects = effects.with_(noise=args.noise)
    effects = effects.with_(smoke=args.smoke, blur_px=args.blur)
    config = SynthConfig(size=args.size, frames=args.frames, seed=args.seed, fps=args.fps, layout=args.layout,
                         motion=args.motion, instruments=args.instruments, organs=args.organs, effects=effects,
                         codec=args.codec, deform_mm=args.deform, instrument_motion=args.instrument_motion,
                         family=args.family, instrument_style=args.instrument_style)
    start = time.perf_counter()
    summary = write_recording(args.out_dir, config, progress=not args.quiet, overwrite=args.overwrite)
    w, h = config.size
    print(f"wrote {config.frames} frames of {w}x{h} px ({config.layout}) to {summary.out_dir} "
          f"in {time.perf_counter() - start:.1f} s")
    print(f"  rig: baseline {summary.baseline_mm:.2f} mm, rectified focal length {summary.focal_px:.1f} px; "
          f"disparity {summary.disparity_px[0]:.1f}-{summary.disparity_px[1]:.1f} px, "
          f"depth {summary.depth_mm[0]:.0f}-{summary.depth_mm[1]:.0f} mm")
    print(f"  ground truth: {summary.out_dir / 'ground_truth'} (docs/synthetic.md)")
    return 0
