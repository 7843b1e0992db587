"""Does a run without poses tell a moving camera from a still one? (``endostereo.fusion.motion``)

    python3 benchmarks/motion_watch.py [--seeds 0,1,2,3,4,5] [--size 320x256] [--frames 8] [--out DIR]

For every seed, ``endostereo synth`` writes recordings of five kinds: a still camera, a handheld
one, an orbit (the camera swings around the point it looks at), a still camera over breathing
tissue (``--deform 5``) and a still camera reconstructed with instrument masks off (the
instruments' corners then take part). Each is reconstructed with SGBM and no poses given
(``--poses auto`` falls back to static, which turns the watch on). Rows: how many recordings of a
kind were reported moving, and at which frames.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from endostereo.benchmarking import write_result
from endostereo.cli._args import size_wxh
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording

KINDS = (("still camera", "static", 0.0, "auto"), ("handheld camera", "handheld", 0.0, "auto"),
         ("orbiting camera", "orbit", 0.0, "auto"), ("still camera, breathing 5 mm", "static", 5.0, "auto"),
         ("still camera, instrument masks off", "static", 0.0, "off"))



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2,3,4,5", metavar="S,S,...")
    parser.add_argument("--size", type=size_wxh, default=(320, 256))
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--out", default=None, help="keep the recordings and runs here (default: a temporary folder)")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        for label, motion, deform_mm, masks in KINDS:
            flagged = []
            for seed in seeds:
                case = root / f"{motion}_{deform_mm:g}_{seed}"
                if not (case / "ground_truth").is_dir():
                    write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, motion=motion,
                                                      deform_mm=deform_mm, layout="images"), progress=False)
                settings = ReconstructSettings.from_values(matcher="sgbm", instrument_masks=masks, rerun="off",
                                                           progress=False, overwrite=True)
                moved = reconstruct(case, root / f"run_{motion}_{deform_mm:g}_{seed}_{masks}",
                                    settings).report["fusion"].get("camera_moved")
                if moved is not None:
                    flagged.append(f"seed {seed}: frame {moved['frame']}")
            rows.append({"recordings": label, "reported moving": f"{len(flagged)} of {len(seeds)}",
                         "where": ", ".join(flagged) or "-"})
            print(rows[-1], flush=True)
    w, h = args.size
    write_result("motion_watch", {"rows": rows},
                 about=f"endostereo synth recordings, seeds {args.seeds}, {w}x{h}, {args.frames} frames, SGBM, no "
                       "poses given (the watch is on): which kinds of recording were reported as a moving camera.",
                 title="A moving camera without poses")


if __name__ == "__main__":
    main()
