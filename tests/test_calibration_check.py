"""`calibrate check`: a good calibration keeps feature matches on one row, a drifted one does not;
`calibrate export` converts between formats."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from endostereo.calibration import load, save
from endostereo.cli import main
from tests.conftest import shared_path


@pytest.fixture(scope="module")
def scared_half(tmp_path_factory):
    """SCARED's raw keyframe at half size (640 x 512) with its calibration scaled to match."""
    raw = shared_path("data", "scared_d1_keyframe1_raw")
    out = tmp_path_factory.mktemp("scared_half")
    for side in ("left", "right"):
        img = cv2.imread(str(raw / f"{side}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / f"{side}.png"), cv2.resize(img, (640, 512), interpolation=cv2.INTER_AREA))
    calib = load(raw / "endoscope_calibration.yaml", image_size=(1280, 1024)).scaled(0.5)
    save(calib, out / "good.yaml")
    # Drift: the right camera tilted by 0.2 degrees about the baseline axis.
    tilted = cv2.Rodrigues(np.array([np.radians(0.2), 0.0, 0.0]))[0] @ calib.R
    save(dataclasses.replace(calib, R=tilted), out / "drifted.yaml")
    return out


def test_good_calibration_keeps_matches_on_one_row(scared_half, capsys, tmp_path):
    code = main(["calibrate", "check", str(scared_half / "good.yaml"), str(scared_half), "--quiet",
                 "--report", str(tmp_path / "check.json")])
    assert code == 0
    result = json.loads((tmp_path / "check.json").read_text())
    assert result["matches"] > 200
    assert result["vertical_offset_px"]["median"] < 0.5
    assert not result["drifted"]
    assert "ok" in capsys.readouterr().out


def test_drifted_calibration_is_flagged(scared_half, capsys, tmp_path):
    code = main(["calibrate", "check", str(scared_half / "drifted.yaml"), str(scared_half), "--quiet",
                 "--report", str(tmp_path / "check.json")])
    assert code == 1
    result = json.loads((tmp_path / "check.json").read_text())
    # 0.2 deg at f ~ 600 px (rectified, half size) moves rows by about 2 px.
    assert result["vertical_offset_px"]["median"] > 1.5 and result["drifted"]
    assert "DRIFTED" in capsys.readouterr().out


def test_check_rejects_a_calibration_for_another_size(scared_half, capsys):
    raw = shared_path("data", "scared_d1_keyframe1_raw", "calibration.json")  # 1280 x 1024
    assert main(["calibrate", "check", str(raw), str(scared_half), "--quiet"]) == 2
    assert "1280x1024" in capsys.readouterr().err


def test_export_scared_to_every_format_and_back(tmp_path):
    src = shared_path("data", "scared_d1_keyframe1_raw", "endoscope_calibration.yaml")
    original = load(src, image_size=(1280, 1024))
    assert main(["calibrate", "export", str(src), "--format", "json", "--out", str(tmp_path / "x.json")]) == 2
    outs = {"endostereo": tmp_path / "calibration.yaml", "json": tmp_path / "calibration.json",
            "opencv": tmp_path / "ocv", "scared": tmp_path / "again" / "endoscope_calibration.yaml"}
    for fmt, out in outs.items():
        assert main(["calibrate", "export", str(src), "--image-size", "1280x1024", "--format", fmt, "--out", str(out)]) == 0
        back = load(out)
        assert back.allclose(original, rtol=0, atol=0) and back.image_size == (1280, 1024)
    with pytest.raises(SystemExit):
        main(["calibrate", "export", str(src), "--format", "xml", "--out", str(tmp_path / "y")])
