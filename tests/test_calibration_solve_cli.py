"""`endostereo calibrate solve` on OpenCV's real 9 x 6 stereo set, and its bad-input errors."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from endostereo.calibration import load
from endostereo.cli import main
from tests.conftest import shared_path

CHESSBOARD = ["--board", "chessboard", "--cols", "9", "--rows", "6", "--square-size", "1", "--units", "square"]


def _opencv_set() -> Path:
    return shared_path("data", "opencv_stereo_chessboard_9x6")


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    out = tmp_path_factory.mktemp("solve")
    code = main(["calibrate", "solve", str(_opencv_set()), *CHESSBOARD, "--quiet",
                 "--out", str(out / "rig" / "calibration.yaml"), "--report", str(out / "report.json")])
    assert code == 0
    return out


def test_solve_beats_the_plain_opencv_pipeline(solved):
    report = json.loads((solved / "report.json").read_text())
    # The plain pipeline (shared/data/README.md): RMS 0.44 px, vertical 0.13 px, baseline 3.34 squares.
    assert report["rms_px"] <= 0.45
    assert report["rectification"]["vertical_error_px"]["mean"] <= 0.13
    assert report["baseline"] == pytest.approx(3.34, rel=0.01)
    assert report["baseline_squares"] == pytest.approx(report["baseline"])
    assert report["views_used"] == 13 and all(v["used"] for v in report["views"])
    assert {"name", "rms_px", "used"} <= set(report["views"][0])
    for side in ("left", "right"):
        intr = report["intrinsics"][side]
        assert 500 < intr["fx"] < 570 and 0 < intr["std"]["fx"] < 2 and len(intr["std"]["distortion"]) == 5
    assert report["rectification"]["vertical_error_px"]["max"] >= report["rectification"]["vertical_error_px"]["mean"]
    assert isinstance(report["warnings"], list)


def test_solve_writes_a_loadable_calibration_and_a_picture(solved):
    calib = load(solved / "rig" / "calibration.yaml")
    report = json.loads((solved / "report.json").read_text())
    assert calib.image_size == (640, 480) and calib.units == "square"
    assert calib.baseline == pytest.approx(report["baseline"])
    assert calib.metadata["rms_px"] == pytest.approx(report["rms_px"])
    picture = cv2.imread(str(solved / "report.png"))
    assert picture is not None and picture.shape[0] > 400 and picture.std() > 10


def test_every_output_format(tmp_path):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    for name in ("left01.jpg", "right01.jpg", "left03.jpg", "right03.jpg", "left04.jpg", "right04.jpg",
                 "left06.jpg", "right06.jpg", "left09.jpg", "right09.jpg", "left12.jpg", "right12.jpg"):
        shutil.copy(_opencv_set() / name, pairs / name)
    code = main(["calibrate", "solve", str(pairs), *CHESSBOARD, "--quiet", "--format", "scared",
                 "--out", str(tmp_path / "endoscope_calibration.yaml")])
    assert code == 0
    report = json.loads((tmp_path / "endoscope_calibration.report.json").read_text())
    assert report["views_used"] == 6
    assert any("few views" in w for w in report["warnings"])
    assert load(tmp_path / "endoscope_calibration.yaml").baseline == pytest.approx(report["baseline"])


def _copy_pairs(dst: Path, names: list[str]) -> Path:
    dst.mkdir(parents=True)
    for n in names:
        shutil.copy(_opencv_set() / f"left{n}.jpg", dst / f"left{n}.jpg")
        shutil.copy(_opencv_set() / f"right{n}.jpg", dst / f"right{n}.jpg")
    return dst


def _solve_fails(tmp_path: Path, source: Path, capsys, *extra: str) -> str:
    out = tmp_path / "out"
    code = main(["calibrate", "solve", str(source), *CHESSBOARD, "--quiet", "--out", str(out / "c.yaml"), *extra])
    assert code == 2
    assert not out.exists(), "a failed solve must not write anything"
    return capsys.readouterr().err


def test_no_board_in_any_view(tmp_path, capsys):
    src = tmp_path / "blank"
    src.mkdir()
    for k in range(5):
        for side in ("left", "right"):
            cv2.imwrite(str(src / f"{side}{k:02d}.png"), np.full((240, 320), 128, np.uint8))
    err = _solve_fails(tmp_path, src, capsys)
    assert "no board found in any of the 5 views" in err and "INNER corners" in err


def test_wrong_board_size_finds_no_board(tmp_path, capsys):
    src = _copy_pairs(tmp_path / "src", ["01", "02", "03", "04"])
    out = tmp_path / "out"
    code = main(["calibrate", "solve", str(src), "--board", "chessboard", "--cols", "10", "--rows", "7",
                 "--square-size", "1", "--quiet", "--out", str(out / "c.yaml")])
    assert code == 2 and not out.exists()
    assert "no board found" in capsys.readouterr().err


def test_too_few_usable_views(tmp_path, capsys):
    src = _copy_pairs(tmp_path / "src", ["01", "02", "03"])
    err = _solve_fails(tmp_path, src, capsys)
    assert "too few usable views" in err and "3 of 3" in err


def test_unequal_left_right_counts(tmp_path, capsys):
    src = _copy_pairs(tmp_path / "src", ["01", "02", "03", "04", "05"])
    (src / "right04.jpg").unlink()
    err = _solve_fails(tmp_path, src, capsys)
    assert "5 left and 4 right" in err and "left04.jpg" in err


def test_differing_image_sizes(tmp_path, capsys):
    src = _copy_pairs(tmp_path / "src", ["01", "02", "03", "04", "05"])
    img = cv2.imread(str(src / "right03.jpg"))
    cv2.imwrite(str(src / "right03.jpg"), cv2.resize(img, (320, 240)))
    err = _solve_fails(tmp_path, src, capsys)
    assert "right03.jpg is 320x240 px" in err and "640x480" in err


def test_unreadable_image(tmp_path, capsys):
    src = _copy_pairs(tmp_path / "src", ["01", "02", "03", "04", "05"])
    (src / "left02.jpg").write_bytes(b"this is not a jpeg")
    err = _solve_fails(tmp_path, src, capsys)
    assert "left02.jpg" in err and "cannot be decoded" in err


def test_missing_source_and_incomplete_board(tmp_path, capsys):
    err = _solve_fails(tmp_path, tmp_path / "nothing_here", capsys)
    assert "nothing_here" in err
    code = main(["calibrate", "solve", str(_opencv_set()), "--board", "chessboard", "--cols", "9",
                 "--out", str(tmp_path / "out" / "c.yaml")])
    assert code == 2 and "--rows, --square-size" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_help_has_examples(capsys):
    for sub in ("solve", "board", "check", "export"):
        with pytest.raises(SystemExit) as info:
            main(["calibrate", sub, "--help"])
        assert info.value.code == 0
        text = capsys.readouterr().out
        assert "Examples:" in text and f"endostereo calibrate {sub}" in text
