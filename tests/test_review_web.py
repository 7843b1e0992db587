"""``endostereo review``: finding recordings, the web viewer on localhost, headless Chromium."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from endostereo.cli import main
from endostereo.errors import InputError
from endostereo.review import (
    WebViewer, chromium_command, find_chromium, find_recording, free_port, viewer_url, wait_for_port,
)
from tests.test_rerun_sink import record_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A video folder whose run went to the default endostereo/ folder."""
    video_dir = tmp_path_factory.mktemp("video")
    record_run(video_dir / "endostereo" / "recording.rrd", 4, size=(320, 256))
    return video_dir / "endostereo"


def chromium_or_skip() -> Path:
    chromium = find_chromium()
    if chromium is None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail("Chromium is missing (CI=true: scripts/setup.sh installs it with ENDOSTEREO_WITH_BROWSER=1)")
        pytest.skip("Chromium is not installed (apt-get install chromium)")
    return chromium


def review(*args: str, env: dict | None = None, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "endostereo", "review", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def test_find_recording_accepts_files_runs_and_video_dirs(run_dir, tmp_path):
    rrd = run_dir / "recording.rrd"
    assert find_recording(rrd) == rrd
    assert find_recording(run_dir) == rrd
    assert find_recording(run_dir.parent) == rrd
    with pytest.raises(InputError, match="does not exist"):
        find_recording(tmp_path / "nowhere")
    with pytest.raises(InputError, match="no Rerun recording found"):
        find_recording(tmp_path)
    fake = tmp_path / "fake.rrd"
    fake.write_bytes(b"not a recording")
    with pytest.raises(InputError, match="not a Rerun recording"):
        find_recording(fake)


def test_without_display_it_says_how_to_view(run_dir, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["review", str(run_dir)]) == 1
    err = capsys.readouterr().err
    assert "No display found" in err and "--web" in err and "--screenshot" in err


def test_missing_recording_is_a_clear_error(tmp_path, capsys):
    assert main(["review", str(tmp_path)]) == 2
    assert "no Rerun recording found" in capsys.readouterr().err


def test_a_busy_port_is_named(run_dir):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port} .* in use.*--port"):
            WebViewer([run_dir / "recording.rrd"], web_port=port).start()


def test_web_serves_the_viewer_with_the_recording(run_dir):
    web_port, grpc_port = free_port(), free_port()
    proc = review(run_dir, "--web", "--port", web_port, "--grpc-port", grpc_port)
    try:
        line = proc.stdout.readline()  # "Serving ..." once both servers listen
        assert line.startswith("Serving"), line + proc.stderr.read()
        url = proc.stdout.readline().split("open", 1)[1].strip()
        assert url == viewer_url(web_port, grpc_port) and url.startswith(f"http://127.0.0.1:{web_port}/")
        with urllib.request.urlopen(url, timeout=10) as response:
            assert response.status == 200
            page = response.read().decode()
        assert "Rerun Viewer" in page and "re_viewer" in page
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/re_viewer_bg.wasm", timeout=10) as response:
            assert response.status == 200 and response.read(4) == b"\0asm"
        chromium = chromium_or_skip()
        with tempfile.TemporaryDirectory() as profile:
            dom = subprocess.run(chromium_command(chromium, Path(profile), "--dump-dom", url),
                                 capture_output=True, text=True, timeout=90)
        assert dom.returncode == 0, dom.stderr[-2000:]
        assert "<canvas" in dom.stdout and "re_viewer" in dom.stdout
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    # SIGTERM stops the viewer server too: both ports are released.
    assert proc.returncode == 0
    assert not wait_for_port(web_port, timeout_s=0.5) and not wait_for_port(grpc_port, timeout_s=0.5)


def test_screenshot_shows_the_recording(run_dir, tmp_path):
    chromium_or_skip()
    png = tmp_path / "review.png"
    proc = review(run_dir, "--screenshot", png, "--wait", "20", "--window-size", "1000x700")
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    image = cv2.imread(str(png))
    assert image.shape == (700, 1000, 3)
    # The viewer's own chrome is grey; the recording's images and depth colours are not. An empty
    # viewer has almost no saturated pixels.
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    colourful = np.mean((hsv[..., 1] > 100) & (hsv[..., 2] > 60))
    assert colourful > 0.05, colourful
