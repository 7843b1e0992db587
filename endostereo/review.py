"""Opening and serving Rerun recordings for review: native viewer, web viewer, screenshots.

Nothing here imports rerun: the viewer is the ``rerun`` binary that ships with rerun-sdk, run
as a child process. The web viewer and its gRPC server listen on 127.0.0.1 only.
"""
from __future__ import annotations

import http.server
import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from endostereo.errors import EndostereoError, InputError

HOST = "127.0.0.1"
DEFAULT_WEB_PORT = 9090
RECORDING_NAME = "recording.rrd"
#: The first bytes of every .rrd file.
RRD_MAGIC = b"RRF2"
#: Flags that keep headless Chromium from touching the network or a profile of the user.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # The viewer draws with WebGL; without a GPU, Chromium needs SwiftShader for it.
    "--enable-unsafe-swiftshader",
)


def has_display() -> bool:
    """Whether a native window can open (always on macOS and Windows; X11 or Wayland on Linux)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def find_recording(target: str | Path) -> Path:
    """The .rrd file named by ``target``: the file itself, ``RUN_DIR/recording.rrd`` or
    ``VIDEO_DIR/endostereo/recording.rrd`` (the default output folder of a run)."""
    target = Path(target)
    candidates = [target] if target.suffix == ".rrd" else [
        target / RECORDING_NAME, target / "endostereo" / RECORDING_NAME,
    ]
    for path in candidates:
        if path.is_file():
            with open(path, "rb") as f:
                if f.read(len(RRD_MAGIC)) != RRD_MAGIC:
                    raise InputError(f"{path} is not a Rerun recording (.rrd)")
            return path
    if not target.exists():
        raise InputError(f"{target} does not exist")
    looked = ", ".join(str(p) for p in candidates)
    raise InputError(f"no Rerun recording found for {target} (looked for {looked}); "
                     "runs write one unless started with --rerun off")


def rerun_executable() -> Path:
    """The viewer binary shipped with the installed rerun-sdk (falls back to ``rerun`` on PATH)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        for folder in spec.submodule_search_locations:
            for name in ("rerun", "rerun.exe"):
                if (Path(folder) / name).is_file():
                    return Path(folder) / name
    found = shutil.which("rerun")
    if found is None:
        raise EndostereoError("the Rerun viewer is missing: install rerun-sdk (pip install rerun-sdk)")
    return Path(found)


def find_chromium() -> Path | None:
    """Chromium or Chrome on PATH, if any."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return Path(found)
    return None


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def viewer_url(web_port: int, grpc_port: int) -> str:
    """The web viewer page that loads the recording from the gRPC server."""
    source = urllib.parse.quote(f"rerun+http://{HOST}:{grpc_port}/proxy", safe="")
    return f"http://{HOST}:{web_port}/?url={source}"


def open_native(recordings: list[Path]) -> int:
    """Open the native viewer on the recordings; blocks until it is closed. Returns its exit code."""
    return subprocess.call([str(rerun_executable()), *map(str, recordings)])


def no_display_help(recordings: list[Path]) -> str:
    """What to do when no window can open."""
    names = " ".join(str(p) for p in recordings)
    return (
        "No display found (DISPLAY and WAYLAND_DISPLAY are unset), so the native viewer cannot open.\n"
        "View the recording in a browser instead:\n"
        f"  endostereo review {names} --web            # then open the printed http://127.0.0.1:9090/... URL\n"
        "From another machine, forward both ports the command prints, e.g.\n"
        "  ssh -L 9090:127.0.0.1:9090 -L GRPC:127.0.0.1:GRPC HOST\n"
        "Or copy the .rrd file to a machine with a display and run 'rerun FILE.rrd' there.\n"
        f"  endostereo review {names} --screenshot review.png   # a picture without any viewer"
    )


def _server_memory_limit(recordings: list[Path]) -> str:
    # The server keeps every message for late viewers and drops the oldest beyond its limit:
    # size it to hold the whole recording.
    total_mb = sum(p.stat().st_size for p in recordings) / 2**20
    return f"{max(1024, int(1.5 * total_mb) + 256)}MB"


@dataclass
class WebViewer:
    """``rerun --serve-web`` on 127.0.0.1 serving recordings; use as a context manager.

    Attributes:
        recordings: the .rrd files to serve.
        web_port: HTTP port of the viewer page (0: a free one).
        grpc_port: port of the gRPC server that streams the recordings to the page (0: a free one).
    """

    recordings: list[Path]
    web_port: int = DEFAULT_WEB_PORT
    grpc_port: int = 0
    startup_timeout_s: float = 30.0
    _proc: subprocess.Popen | None = field(default=None, init=False, repr=False)
    _log: object = field(default=None, init=False, repr=False)

    @property
    def url(self) -> str:
        return viewer_url(self.web_port, self.grpc_port)

    def start(self) -> "WebViewer":
        # 0 means "any free port"; resolved here because the page URL needs the actual numbers.
        if self.web_port == 0:
            self.web_port = free_port()
        if self.grpc_port == 0:
            self.grpc_port = free_port()
        for port, flag in ((self.web_port, "--port"), (self.grpc_port, "--grpc-port")):
            if not port_is_free(port):
                raise InputError(f"port {port} on {HOST} is in use; choose another with {flag}")
        self._log = tempfile.TemporaryFile()
        cmd = [str(rerun_executable()), "--serve-web", *map(str, self.recordings), "--bind", HOST, "--hide-welcome-screen",
               "--web-viewer-port", str(self.web_port), "--port", str(self.grpc_port),
               "--server-memory-limit", _server_memory_limit(self.recordings)]
        self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self._wait_ready()
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise EndostereoError(f"the Rerun web viewer exited (code {self._proc.returncode}):\n{self.log_text()}")
            if _http_ok(f"http://{HOST}:{self.web_port}/") and _tcp_open(self.grpc_port):
                return
            time.sleep(0.2)
        self.stop()
        raise EndostereoError(f"the Rerun web viewer did not start within {self.startup_timeout_s:.0f} s")

    def log_text(self) -> str:
        """What the viewer process printed so far."""
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def wait(self) -> int:
        """Block until the server exits (Ctrl-C stops it)."""
        return self._proc.wait()

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "WebViewer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return response.status == 200
    except OSError:
        return False


def _tcp_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1)
        return s.connect_ex((HOST, port)) == 0


def wait_for_port(port: int, timeout_s: float = 30.0) -> bool:
    """Wait until something listens on 127.0.0.1:``port``; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _tcp_open(port):
            return True
        time.sleep(0.1)
    return False


class _HoldPage(http.server.BaseHTTPRequestHandler):
    """Serves a page that frames the viewer and holds back one of its images for ``hold_s``.

    Headless Chromium takes its screenshot at the page's load event, and an image still loading
    delays that event: the viewer gets ``hold_s`` seconds of real time to load and draw.
    """

    viewer: str = ""
    hold_s: float = 0.0

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        if self.path.startswith("/hold"):
            time.sleep(self.hold_s)
            body = b"ok"
        else:
            body = (
                '<!doctype html><html><body style="margin:0;overflow:hidden">'
                f'<iframe src="{self.viewer}" style="border:0;width:100vw;height:100vh"></iframe>'
                '<img src="/hold" alt="" style="display:none"></body></html>'
            ).encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:
        pass


def chromium_command(chromium: Path, profile_dir: Path, *extra: str) -> list[str]:
    """Headless Chromium with a fresh profile and no network of its own."""
    return [str(chromium), *CHROMIUM_FLAGS, f"--user-data-dir={profile_dir}", *extra]


def screenshot(url: str, png: str | Path, *, wait_s: float = 20.0, window_size: tuple[int, int] = (1600, 1000),
               chromium: Path | None = None) -> Path:
    """Save a PNG of the page at ``url`` after giving it ``wait_s`` seconds to load and draw."""
    chromium = chromium or find_chromium()
    if chromium is None:
        raise EndostereoError("a screenshot needs Chromium: install it (Debian: apt-get install chromium)")
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    handler = type("Hold", (_HoldPage,), {"viewer": url, "hold_s": float(wait_s)})
    server = http.server.ThreadingHTTPServer((HOST, 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with tempfile.TemporaryDirectory(prefix="endostereo-chromium-") as profile:
            w, h = window_size
            cmd = chromium_command(chromium, Path(profile), f"--window-size={w},{h}", "--hide-scrollbars",
                                   f"--screenshot={png}",
                                   f"http://{HOST}:{server.server_address[1]}/")
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=wait_s + 120)
    finally:
        server.shutdown()
        server.server_close()
    if done.returncode != 0 or not png.is_file():
        raise EndostereoError(f"Chromium could not take the screenshot (exit {done.returncode}):\n{done.stderr[-2000:]}")
    return png
