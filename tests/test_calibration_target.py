"""Printable targets: true scale, detectable, with their spec; board specs round-trip."""
from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import BoardDetector
from endostereo.cli import main
from endostereo.errors import InputError

CHARUCO = ["--board", "charuco", "--cols", "7", "--rows", "5", "--square-size", "4", "--marker-size", "3"]


def _square_px(det, board: BoardSpec) -> float:
    """Mean distance (px) between horizontally adjacent detected corners."""
    nx = board.corner_grid[0]
    pos = {int(i): p for i, p in zip(det.ids, det.image_points)}
    steps = [np.linalg.norm(pos[i + 1] - pos[i]) for i in pos if (i + 1) in pos and (i + 1) % nx]
    return float(np.mean(steps))


@pytest.mark.parametrize("board_flags, kind", [
    (CHARUCO, "charuco"),
    (["--board", "chessboard", "--cols", "8", "--rows", "5", "--square-size", "6"], "chessboard"),
])
def test_png_target_is_true_scale_and_detectable(tmp_path, board_flags, kind):
    out = tmp_path / "target.png"
    assert main(["calibrate", "board", *board_flags, "--out", str(out), "--dpi", "200"]) == 0
    spec = BoardSpec.load(tmp_path / "target.yaml")
    assert spec.kind == kind
    image = Image.open(out)
    dpi = image.info["dpi"][0]
    assert abs(dpi - 200) < 200 * 0.05  # squares are whole pixels: the dpi is rounded to that
    assert image.size == (round(210 / 25.4 * dpi), round(297 / 25.4 * dpi))  # A4 portrait
    pixels = np.asarray(image)
    det = BoardDetector(spec)(pixels)
    assert det is not None and det.count == spec.corner_count
    square_mm = _square_px(det, spec) / dpi * 25.4
    assert square_mm == pytest.approx(spec.square_size, rel=0.01)


def test_pdf_target_is_an_a4_page_with_its_spec(tmp_path):
    out = tmp_path / "t" / "target.pdf"
    assert main(["calibrate", "board", *CHARUCO, "--out", str(out), "--dpi", "150"]) == 0
    data = out.read_bytes()
    assert data.startswith(b"%PDF")
    box = [float(v) for v in re.search(rb"MediaBox\s*\[\s*([\d.\s]+)\]", data).group(1).split()]
    assert box[2] == pytest.approx(210 / 25.4 * 72, abs=0.01) and box[3] == pytest.approx(297 / 25.4 * 72, abs=0.01)
    assert BoardSpec.load(out.with_suffix(".yaml")) == BoardSpec("charuco", 7, 5, 4.0, 3.0)


def test_large_board_gets_a_larger_page(tmp_path):
    out = tmp_path / "big.png"
    flags = ["--board", "chessboard", "--cols", "12", "--rows", "9", "--square-size", "25"]
    assert main(["calibrate", "board", *flags, "--out", str(out), "--dpi", "30"]) == 0
    image = Image.open(out)
    width_mm = image.size[0] / image.info["dpi"][0] * 25.4
    assert width_mm >= 13 * 25 + 2 * 25  # board (13 squares) + quiet zone, wider than A4 landscape


def test_board_spec_validation_and_round_trip(tmp_path):
    spec = BoardSpec("charuco", 11, 8, 3.0, 2.25, dictionary="DICT_4X4_50", legacy_pattern=True)
    assert BoardSpec.load(spec.save(tmp_path / "b.yaml")) == spec
    with pytest.raises(InputError, match="marker size"):
        BoardSpec("charuco", 5, 5, 3.0, 3.5)
    with pytest.raises(InputError, match="needs 55 markers"):
        BoardSpec("charuco", 11, 10, 3.0, 2.0, dictionary="DICT_4X4_50")
    with pytest.raises(InputError, match="unknown ArUco dictionary"):
        BoardSpec("charuco", 5, 5, 3.0, 2.0, dictionary="DICT_NOPE")
    with pytest.raises(InputError, match="inner corners"):
        BoardSpec("chessboard", 1, 5, 3.0)
    (tmp_path / "x.yaml").write_text("kind: chessboard\n")
    with pytest.raises(InputError, match="not a board spec"):
        BoardSpec.load(tmp_path / "x.yaml")


def test_bad_target_name(tmp_path, capsys):
    assert main(["calibrate", "board", *CHARUCO, "--out", str(tmp_path / "t.jpg")]) == 2
    assert "must end in .png or .pdf" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
