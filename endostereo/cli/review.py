"""``endostereo review``: open a run's Rerun recording in the native or the web viewer."""
from __future__ import annotations

import argparse
import signal
import sys

from endostereo.cli import CliError
from endostereo.cli._args import size_wxh
from endostereo.review import (
    DEFAULT_WEB_PORT, WebViewer, find_recording, has_display, no_display_help, open_native, screenshot,
)

EPILOG = """\
examples:
  endostereo review sample/endostereo                 # native viewer on sample/endostereo/recording.rrd
  endostereo review run.rrd --web                     # web viewer on http://127.0.0.1:9090
  endostereo review runA/ runB/ --web --port 8080     # two runs, switch between them in the viewer
  endostereo review sample/endostereo --screenshot review.png   # headless picture (needs Chromium)
  python apps/compare_runs.py runA/ runB/ --out ab.rrd && endostereo review ab.rrd   # side by side

Scrub with the time panel at the bottom (timeline 'frame', or 'time' when the video has a frame
rate); the icon at a view's top right maximises it. See docs/review.md for what each view shows.
The servers listen on 127.0.0.1 only; from another machine forward both printed ports with ssh -L.
"""


def _window_size(text: str) -> tuple[int, int]:
    w, h = size_wxh(text)
    if w < 200 or h < 200:
        raise argparse.ArgumentTypeError(f"window size {text} is too small (at least 200x200)")
    return w, h


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "review",
        help="open a run's Rerun recording (native or web viewer)",
        description=(
            "Open the Rerun recording of one or more runs: the rectified video, disparity, "
            "occlusion, confidence, depth, what was dropped, the camera path, the fused mesh and "
            "per-frame timings, all on one timeline. TARGET is a run folder (holding "
            "recording.rrd), a VIDEO_DIR whose run went to its default endostereo/ folder, or an "
            ".rrd file."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("targets", nargs="+", metavar="TARGET", help="RUN_DIR, VIDEO_DIR or FILE.rrd")
    p.add_argument("--web", action="store_true",
                   help="serve the web viewer on 127.0.0.1 with the recording loaded (Ctrl-C stops it)")
    p.add_argument("--port", type=int, default=DEFAULT_WEB_PORT,
                   help=f"HTTP port of the web viewer (default {DEFAULT_WEB_PORT})")
    p.add_argument("--grpc-port", type=int, default=0,
                   help="port of the gRPC server the web page streams the recording from (default: a free one)")
    p.add_argument("--screenshot", metavar="PNG",
                   help="save a picture of the web viewer with the recording loaded, then exit (needs Chromium)")
    p.add_argument("--wait", type=float, default=20.0, metavar="S",
                   help="seconds the viewer gets to load and draw before --screenshot (default 20)")
    p.add_argument("--window-size", type=_window_size, default=(1600, 1000), metavar="WxH",
                   help="size of the --screenshot in px (default 1600x1000)")
    p.set_defaults(func=run)


def _stop_on_sigterm() -> None:
    # SIGTERM must unwind like Ctrl-C so the viewer child is stopped, not orphaned.
    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def run(args: argparse.Namespace) -> int:
    recordings = [find_recording(t) for t in args.targets]
    if args.screenshot:
        if args.web:
            raise CliError("--screenshot serves its own viewer; leave out --web")
        # A port of its own so a review already running on the default port is not disturbed.
        with WebViewer(recordings, web_port=0 if args.port == DEFAULT_WEB_PORT else args.port,
                       grpc_port=args.grpc_port) as viewer:
            png = screenshot(viewer.url, args.screenshot, wait_s=args.wait, window_size=args.window_size)
        print(f"wrote {png}")
        return 0
    if not args.web:
        if not has_display():
            print(no_display_help(recordings), file=sys.stderr)
            return 1
        try:
            return open_native(recordings)
        except KeyboardInterrupt:  # the viewer shares the terminal: Ctrl-C closes it too
            return 130
    _stop_on_sigterm()
    try:
        with WebViewer(recordings, web_port=args.port, grpc_port=args.grpc_port) as viewer:
            names = ", ".join(str(p) for p in recordings)
            print(f"Serving {names}\n  open {viewer.url}\n"
                  f"  (web port {viewer.web_port}, gRPC port {viewer.grpc_port}, 127.0.0.1 only; Ctrl-C stops)",
                  flush=True)
            viewer.wait()
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    return 0
