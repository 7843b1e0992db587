"""Opening a VIDEO_DIR for reconstruction: its calibration found, parsed and checked against the frames."""
from __future__ import annotations

import numpy as np
import pytest

from endostereo.calibration import writing
from endostereo.calibration.model import StereoCalibration
from endostereo.cli import main
from endostereo.errors import CalibrationError, InputError
from endostereo.pipeline.recording import load_calibration, open_recording
from tests.test_io_video_dir import H, W, make_separate, save_calibration


def _rig() -> StereoCalibration:
    K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])
    return StereoCalibration((W, H), K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0]))


def test_calibration_without_size_takes_the_frame_size(tmp_path):
    folder = make_separate(tmp_path / "c")
    calib = load_calibration(folder, (W, H), "left.avi")
    assert calib.image_size == (W, H)


def test_calibration_for_another_size_is_an_input_error(tmp_path):
    folder = make_separate(tmp_path / "c")
    (folder / "endoscope_calibration.yaml").unlink()
    save_calibration(folder, size=(2 * W, 2 * H), fmt="endostereo")
    with pytest.raises(InputError, match=rf"left.avi frames are {W}x{H} px but the calibration .* is for {2 * W}x{2 * H} px"):
        load_calibration(folder, (W, H), "left.avi")


def test_missing_calibration_says_what_was_looked_for(tmp_path):
    folder = make_separate(tmp_path / "c")
    (folder / "endoscope_calibration.yaml").unlink()
    with pytest.raises(CalibrationError, match=r"no calibration in .*endoscope_calibration.yaml.*--calibration"):
        load_calibration(folder, (W, H), "left.avi")


def test_a_foreign_calibration_yaml_is_named_when_nothing_else_is_found(tmp_path):
    folder = make_separate(tmp_path / "c")
    (folder / "endoscope_calibration.yaml").unlink()
    (folder / "calibration.yaml").write_text("camera: somebody else's\n")
    with pytest.raises(CalibrationError, match=r"no calibration in .*calibration.yaml has no 'format: endostereo-calibration' key"):
        load_calibration(folder, (W, H), "left.avi")


def _break_own(folder):
    text = writing.save(_rig(), folder / "calibration.yaml").read_text()
    (folder / "calibration.yaml").write_text(text.replace("  D: [0.0", "  D: [[0.0", 1))
    return folder / "calibration.yaml", "not valid YAML/JSON"


def _break_scared(folder):
    (folder / "endoscope_calibration.yaml").write_text("%YAML:1.0\nM1: !!opencv-matrix\n  rows: 3\n  cols: [3\n")
    return folder / "endoscope_calibration.yaml", "not valid YAML/JSON"


def _break_json(folder):
    text = writing.save(_rig(), folder / "calibration.json", "json").read_text()
    (folder / "calibration.json").write_text(text[: len(text) // 2])
    return folder / "calibration.json", "not valid YAML/JSON"


def _break_extrinsics(folder):
    writing.save(_rig(), folder, "opencv")
    (folder / "extrinsics.yml").write_text("%YAML:1.0\nR: [[1, 0\nT: ]\n")
    return folder / "extrinsics.yml", "not valid YAML/JSON"


def _break_intrinsics_values(folder):
    writing.save(_rig(), folder, "opencv")
    text = (folder / "intrinsics.yml").read_text()
    (folder / "intrinsics.yml").write_text(text.replace("rows: 3", "rows: 2", 1))
    return folder / "intrinsics.yml", "opencv-matrix has 9 values for 2 x 3"


@pytest.mark.parametrize("break_file", [_break_own, _break_scared, _break_json, _break_extrinsics,
                                        _break_intrinsics_values])
def test_a_calibration_that_does_not_parse_names_the_file_and_the_error(tmp_path, break_file):
    folder = make_separate(tmp_path / "c")
    (folder / "endoscope_calibration.yaml").unlink()
    path, reason = break_file(folder)
    with pytest.raises(CalibrationError) as info:
        open_recording(folder)
    message = str(info.value)
    assert str(path) in message and reason in message
    assert "no calibration in" not in message


def test_reconstruct_reports_a_broken_calibration_yaml_by_name(tmp_path, capsys):
    folder = make_separate(tmp_path / "c")
    (folder / "endoscope_calibration.yaml").unlink()
    path, _ = _break_own(folder)
    code = main(["reconstruct", str(folder), "--matcher", "sgbm", "--quiet", "--rerun", "off"])
    err = capsys.readouterr().err
    assert code == 2
    assert str(path) in err and "not valid YAML/JSON" in err and "line" in err
    assert not (folder / "endostereo" / "report.json").exists()


def test_a_broken_calibration_yaml_does_not_hide_another_format_beside_it(tmp_path):
    folder = make_separate(tmp_path / "c")  # holds a valid endoscope_calibration.yaml
    (folder / "calibration.yaml").write_text("%YAML:1.0\nK: !!opencv-nd-matrix\n  sizes: [3\n")
    calib = load_calibration(folder, (W, H), "left.avi")
    assert calib.image_size == (W, H) and calib.K1[0, 0] == pytest.approx(0.9 * W)
    (folder / "endoscope_calibration.yaml").unlink()
    with pytest.raises(CalibrationError, match="calibration.yaml is not valid YAML/JSON"):
        load_calibration(folder, (W, H), "left.avi")
