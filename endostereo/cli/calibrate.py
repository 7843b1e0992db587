"""``endostereo calibrate solve|board|check|export``: the calibration workflow on the command line."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from endostereo.cli._args import size_wxh
from endostereo.errors import InputError

_FORMATTER = argparse.RawDescriptionHelpFormatter


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="calibrate a stereo endoscope from a board; check, print and convert calibrations",
        description=(
            "Calibrate a stereo rig from views of a chessboard or ChArUco board, check a calibration "
            "on ordinary footage, print a board, convert calibration files. See docs/calibration.md."
        ),
        epilog=(
            "Typical session:\n"
            "  endostereo calibrate board --board charuco --cols 11 --rows 8 --square-size 3 \\\n"
            "      --marker-size 2.25 --out target.pdf           # print at 100 %, measure the scale bar\n"
            "  endostereo calibrate solve recording/ --spec target.yaml --out rig/calibration.yaml\n"
            "  endostereo calibrate check rig/calibration.yaml surgery_video/\n"
            "  endostereo calibrate export rig/calibration.yaml --format scared --out endoscope_calibration.yaml"
        ),
        formatter_class=_FORMATTER,
    )
    sub = parser.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")
    parser.set_defaults(func=lambda args: (parser.print_help(), 0)[1])
    _register_solve(sub)
    _register_board(sub)
    _register_check(sub)
    _register_export(sub)


# -- board flags --------------------------------------------------------------------------
def _add_board_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("board (or --spec FILE)")
    g.add_argument("--spec", type=Path, help="board spec YAML (written by 'calibrate board', or in calib/)")
    g.add_argument("--board", choices=("chessboard", "charuco"), help="board kind")
    g.add_argument("--cols", type=int, help="chessboard: inner corners across; ChArUco: squares across")
    g.add_argument("--rows", type=int, help="chessboard: inner corners down; ChArUco: squares down")
    g.add_argument("--square-size", type=float, help="side of a square, in --units (sets the unit of T)")
    g.add_argument("--marker-size", type=float, help="ChArUco: side of a marker, in --units")
    g.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco: ArUco dictionary (default %(default)s)")
    g.add_argument("--legacy-pattern", action="store_true",
                   help="ChArUco board made by OpenCV < 4.6 (even row count starts with a white square)")
    g.add_argument("--units", default="mm", help="unit of the square size (default %(default)s)")


def _board_from(args: argparse.Namespace):
    from endostereo.calibration.boards import BoardSpec

    if args.spec is not None:
        return BoardSpec.load(args.spec)
    missing = [f"--{n.replace('_', '-')}" for n in ("board", "cols", "rows", "square_size") if getattr(args, n) is None]
    if missing:
        raise InputError(f"describe the board with {', '.join(missing)} (or pass --spec FILE)")
    return BoardSpec(kind=args.board, cols=args.cols, rows=args.rows, square_size=args.square_size,
                     marker_size=args.marker_size, dictionary=args.dictionary,
                     legacy_pattern=args.legacy_pattern, units=args.units)


# -- solve --------------------------------------------------------------------------------
def _register_solve(sub) -> None:
    p = sub.add_parser(
        "solve",
        help="calibrate from a folder of stereo pairs or a calibration video",
        description=(
            "Find the board in every pair (or choose sharp, well-spread views of a video), solve each "
            "camera, then the pair; reject outlier views and solve again. Writes the calibration, a "
            "JSON report and a PNG picture; prints a summary. Nothing is written when it fails."
        ),
        epilog=(
            "SOURCE: a folder of pairs (leftNN.png + rightNN.png, or left/ + right/ subfolders) or a\n"
            "recording in any layout 'endostereo reconstruct' reads (left.mp4 + right.mp4, one stacked\n"
            "video, ...).\n\n"
            "Examples:\n"
            "  endostereo calibrate solve pairs/ --board chessboard --cols 9 --rows 6 --square-size 2.5 \\\n"
            "      --out calibration.yaml\n"
            "  endostereo calibrate solve calib_video/ --board charuco --cols 11 --rows 8 --square-size 3 \\\n"
            "      --marker-size 2.25 --model rational --out rig/calibration.yaml --report rig/report.json\n"
            "  endostereo calibrate solve pairs/ --spec calib/boards/charuco_11x8_3mm.yaml --out rig/ --format scared"
        ),
        formatter_class=_FORMATTER,
    )
    p.add_argument("source", type=Path, metavar="SOURCE")
    _add_board_flags(p)
    p.add_argument("--out", type=Path, required=True,
                   help="calibration file to write, or a folder (the format's usual file name inside)")
    p.add_argument("--format", default="endostereo", choices=("endostereo", "scared", "opencv", "json"),
                   help="format of --out (default %(default)s)")
    p.add_argument("--report", type=Path, help="report JSON (default: beside the calibration, "
                   "<name>.report.json); the picture goes beside it with .png")
    p.add_argument("--model", default="opencv", choices=("opencv", "rational", "fisheye"),
                   help="distortion model: opencv = k1 k2 p1 p2 k3 (default), rational = 8, fisheye = 4")
    p.add_argument("--no-reject", action="store_true", help="keep every view (no outlier rejection)")
    p.add_argument("--outlier-factor", type=float, default=3.0,
                   help="reject views above this x the median view error (default %(default)s) ...")
    p.add_argument("--outlier-floor", type=float, default=0.5, help="... and above this many px (default %(default)s)")
    p.add_argument("--max-views", type=int, default=40, help="at most this many views (default %(default)s)")
    p.add_argument("--every", type=int, help="recording: examine every N-th frame (default: ~300 frames in all)")
    p.add_argument("--layout", help="recording layout (separate, top-bottom, side-by-side, images, pair)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_solve)


def _report_paths(report: Path | None, written: Path, fmt: str) -> tuple[Path, Path]:
    """(report JSON, picture PNG): ``--report``, else beside the calibration file just written."""
    if report is None:
        stem = "calibration" if fmt == "opencv" else written.stem
        report = written.with_name(stem + ".report.json")
    return report, report.with_suffix(".png")


def _solve(args) -> int:
    from endostereo.calibration import writing
    from endostereo.calibration.report import summary, write_json, write_picture
    from endostereo.calibration.solve import SolveOptions
    from endostereo.pipeline.calibrate import WorkflowOptions, calibrate

    board = _board_from(args)
    if args.max_views < 4:
        raise InputError(f"--max-views must be at least 4, got {args.max_views}")
    options = WorkflowOptions(
        max_views=args.max_views, every=args.every, layout=args.layout, progress=not args.quiet,
        solve=SolveOptions(distortion_model=args.model, reject_outliers=not args.no_reject,
                           outlier_factor=args.outlier_factor, outlier_floor_px=args.outlier_floor),
    )
    run = calibrate(args.source, board, options)
    calib = dataclasses.replace(run.solution.calibration, metadata={
        "rms_px": run.report["rms_px"], "board": board.describe(), "source": str(args.source),
        "views_used": run.report["views_used"],
        "vertical_error_px_mean": run.report["rectification"]["vertical_error_px"]["mean"]})
    written = writing.save(calib, args.out, format=args.format)
    report_path, picture_path = _report_paths(args.report, written, args.format)
    write_json(run.report, report_path)
    write_picture(run.report, run.solution, picture_path)
    print(summary(run.report))
    print(f"wrote {written}, {report_path}, {picture_path}")
    return 0


# -- board --------------------------------------------------------------------------------
def _register_board(sub) -> None:
    p = sub.add_parser(
        "board",
        help="write a printable board (PNG/PDF at true scale) and its spec",
        description=(
            "Render a chessboard or ChArUco target at true scale with its spec and a scale bar printed "
            "below it, and write the spec as <name>.yaml beside it (give it to 'solve --spec')."
        ),
        epilog=(
            "Print at 100 % (no 'fit to page') and measure the scale bar: if it is not exactly as long\n"
            "as it says, measure a square and pass that as --square-size to 'solve'.\n\n"
            "Examples:\n"
            "  endostereo calibrate board --board charuco --cols 11 --rows 8 --square-size 3 --marker-size 2.25 \\\n"
            "      --out target.pdf\n"
            "  endostereo calibrate board --board chessboard --cols 9 --rows 6 --square-size 5 --out cb.png --dpi 600"
        ),
        formatter_class=_FORMATTER,
    )
    _add_board_flags(p)
    p.add_argument("--out", type=Path, required=True, help="target.png or target.pdf")
    p.add_argument("--dpi", type=float, default=300.0, help="printer resolution (default %(default)s)")
    p.set_defaults(func=_board)


def _board(args) -> int:
    from endostereo.calibration.target import write_target

    board = _board_from(args)
    target, spec = write_target(board, args.out, dpi=args.dpi)
    print(board.describe())
    print(f"wrote {target} and {spec}")
    return 0


# -- check --------------------------------------------------------------------------------
def _register_check(sub) -> None:
    p = sub.add_parser(
        "check",
        help="has a calibration drifted? vertical offset of feature matches on ordinary footage",
        description=(
            "Rectify frames of ordinary footage (no board needed) with CALIB, match SIFT features left to "
            "right and report how far matches lie off the same row. A good calibration gives a median "
            "of a few tenths of a pixel. Exit code 1 when the median exceeds --threshold."
        ),
        epilog=(
            "Examples:\n"
            "  endostereo calibrate check rig/calibration.yaml case_07/\n"
            "  endostereo calibrate check case_07/endoscope_calibration.yaml case_07/ --frames 20 --report check.json"
        ),
        formatter_class=_FORMATTER,
    )
    p.add_argument("calibration", type=Path, metavar="CALIB", help="calibration file (any format) or its folder")
    p.add_argument("source", type=Path, metavar="SOURCE", help="recording (VIDEO_DIR) or folder of pairs")
    p.add_argument("--frames", type=int, default=10, help="frames to sample, evenly spread (default %(default)s)")
    p.add_argument("--threshold", type=float, default=1.0, help="drift threshold on the median, px (default %(default)s)")
    p.add_argument("--layout", help="recording layout (separate, top-bottom, side-by-side, images, pair)")
    p.add_argument("--report", type=Path, help="also write the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_check)


def _check_frames(source: Path, layout: str | None, count: int):
    """(frames iterator, total, (width, height)) of ``count`` frames spread over ``source``."""
    from endostereo.io import pairs
    from endostereo.io.images import read_rgb

    if pairs.is_pair_folder(source):
        found = pairs.list_pairs(source)
        step = max(1, len(found) // count)
        chosen = found[::step][:count]
        first = read_rgb(chosen[0].left)
        return pairs.iter_pair_images(chosen), len(chosen), (first.shape[1], first.shape[0])
    recording = pairs.open_source(source, layout)
    every = max(1, recording.frame_count // count)
    frames = pairs.iter_recording(recording, every)
    total = min(count, len(range(0, recording.frame_count, every)))
    return (f for _, f in zip(range(count), frames)), total, recording.image_size


def _check(args) -> int:
    from endostereo.calibration import formats
    from endostereo.calibration.check import check_calibration, check_summary

    if args.frames < 1:
        raise InputError(f"--frames must be at least 1, got {args.frames}")
    if not args.source.exists():
        raise InputError(f"{args.source}: no such file or folder")
    frames, total, size = _check_frames(args.source, args.layout, args.frames)
    calib = formats.load(args.calibration, image_size=size)
    result = check_calibration(calib, frames, total=total, progress=not args.quiet, threshold_px=args.threshold)
    print(check_summary(result))
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(result, indent=2) + "\n")
    return 1 if result["drifted"] else 0


# -- export -------------------------------------------------------------------------------
def _register_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="convert a calibration file between formats",
        description=(
            "Read a calibration in any supported format and write it in another: scared "
            "(endoscope_calibration.yaml), json (OpenCV JSON, SCARED toolkit), opencv (intrinsics.yml + "
            "extrinsics.yml) or endostereo (our YAML). Values round-trip exactly."
        ),
        epilog=(
            "Examples:\n"
            "  endostereo calibrate export rig/calibration.yaml --format scared --out endoscope_calibration.yaml\n"
            "  endostereo calibrate export endoscope_calibration.yaml --image-size 1280x1024 \\\n"
            "      --format endostereo --out calibration.yaml     # SCARED files carry no image size"
        ),
        formatter_class=_FORMATTER,
    )
    p.add_argument("calibration", type=Path, metavar="CALIB")
    p.add_argument("--format", required=True, choices=("endostereo", "scared", "opencv", "json"))
    p.add_argument("--out", type=Path, required=True,
                   help="file to write, or a folder (the format's usual file name inside)")
    p.add_argument("--image-size", type=size_wxh, metavar="WxH", help="WIDTHxHEIGHT px, for input files that carry none (SCARED)")
    p.add_argument("--distortion-model", choices=("opencv", "rational", "fisheye"),
                   help="model of a foreign input file (they do not name one)")
    p.set_defaults(func=_export)


def _export(args) -> int:
    from endostereo.calibration import formats, writing

    calib = formats.load(args.calibration, image_size=args.image_size,
                         distortion_model=args.distortion_model)
    written = writing.save(calib, args.out, format=args.format)
    print(f"wrote {written} ({args.format})", file=sys.stdout)
    return 0
