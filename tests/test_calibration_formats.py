"""Calibration files: SCARED's two files agree, every format round-trips bit-exactly, bad files
give CalibrationError naming the file."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endostereo.calibration import StereoCalibration, find_in_dir, formats, load, save
from endostereo.errors import CalibrationError
from tests.conftest import REPO, shared_path

SCARED_SIZE = (1280, 1024)


def _rig(model: str = "opencv") -> StereoCalibration:
    rng = np.random.default_rng(3)
    n = {"opencv": 5, "rational": 8, "fisheye": 4}[model]
    R, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.003]))
    return StereoCalibration(
        image_size=(640, 480),
        K1=[[812.123456789, 0, 321.987654321], [0, 811.5, 239.25], [0, 0, 1]],
        D1=rng.normal(0, 0.1, n) / 3.0, K2=[[809.0, 0, 318.1], [0, 808.7, 242.3], [0, 0, 1]],
        D2=rng.normal(0, 0.1, n) / 7.0, R=R, T=[-4.1 / 3.0, 0.0213, -0.00191], distortion_model=model,
        metadata={"rms_px": np.float64(0.25)},
    )


def _bitwise_equal(a: StereoCalibration, b: StereoCalibration) -> bool:
    return (a.image_size == b.image_size and a.distortion_model == b.distortion_model and a.units == b.units
            and all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("K1", "D1", "K2", "D2", "R", "T")))


def test_scared_yaml_and_json_read_to_the_same_numbers():
    folder = shared_path("data", "scared_d1_keyframe1_raw")
    from_yaml = load(folder / "endoscope_calibration.yaml", image_size=SCARED_SIZE)
    from_json = load(folder / "calibration.json")
    assert from_json.image_size == SCARED_SIZE  # stored as [height, width]
    assert _bitwise_equal(from_yaml, from_json)
    assert from_yaml.K1[0, 0] == pytest.approx(1035.30811)
    assert from_yaml.baseline == pytest.approx(4.1435, abs=1e-3)
    assert from_yaml.distortion_model == "opencv" and from_yaml.D1.size == 5


def test_scared_yaml_without_image_size_needs_one():
    path = shared_path("data", "scared_d1_keyframe1_raw", "endoscope_calibration.yaml")
    with pytest.raises(CalibrationError, match="endoscope_calibration.yaml.*image_size"):
        load(path)
    with pytest.raises(CalibrationError, match="1280x1024"):
        load(shared_path("data", "scared_d1_keyframe1_raw", "calibration.json"), image_size=(640, 512))


def test_yaml_1_2_header_reads_like_opencv_header(tmp_path):
    src = shared_path("data", "scared_d1_keyframe1_raw", "endoscope_calibration.yaml").read_text()
    assert src.startswith("%YAML:1.0")
    (tmp_path / "endoscope_calibration.yaml").write_text(src.replace("%YAML:1.0", "%YAML 1.2", 1))
    a = load(tmp_path / "endoscope_calibration.yaml", image_size=SCARED_SIZE)
    b = load(shared_path("data", "scared_d1_keyframe1_raw", "endoscope_calibration.yaml"), image_size=SCARED_SIZE)
    assert _bitwise_equal(a, b)


@pytest.mark.parametrize("model", ["opencv", "rational", "fisheye"])
@pytest.mark.parametrize("fmt", formats.FORMATS)
def test_every_format_round_trips_exactly(tmp_path, fmt, model):
    calib = _rig(model)
    written = save(calib, tmp_path / "out" / ("cal.json" if fmt == "json" else "cal.yaml"), format=fmt)
    back = load(written)
    assert _bitwise_equal(calib, back)
    # ... and a second trip through the file just written changes nothing either.
    again = load(save(back, tmp_path / "again" / written.name, format=fmt))
    assert _bitwise_equal(calib, again)


def test_opencv_pair_loads_from_either_file_or_the_folder(tmp_path):
    calib = _rig()
    save(calib, tmp_path, format="opencv")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["extrinsics.yml", "intrinsics.yml"]
    for path in (tmp_path, tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml"):
        assert _bitwise_equal(load(path), calib)


@pytest.mark.parametrize("fmt", ["scared", "json", "opencv"])
def test_written_files_are_readable_by_opencv_filestorage(tmp_path, fmt):
    calib = _rig()
    path = save(calib, tmp_path / ("c.json" if fmt == "json" else "c.yml"), format=fmt)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    k1 = fs.getNode("K1" if fmt == "json" else "M1").mat()
    np.testing.assert_array_equal(k1, calib.K1)
    np.testing.assert_array_equal(fs.getNode("D2").mat().ravel(), calib.D2)
    if fmt != "opencv":
        np.testing.assert_array_equal(fs.getNode("T").mat().ravel(), calib.T)
    fs.release()


def test_find_in_dir_order(tmp_path):
    calib = _rig()
    assert find_in_dir(tmp_path) is None
    save(calib, tmp_path, format="opencv")
    assert find_in_dir(tmp_path) == tmp_path / "intrinsics.yml"
    save(calib, tmp_path / "calibration.json", format="json")
    assert find_in_dir(tmp_path) == tmp_path / "calibration.json"
    save(calib, tmp_path / "endoscope_calibration.yaml", format="scared")
    assert find_in_dir(tmp_path) == tmp_path / "endoscope_calibration.yaml"
    (tmp_path / "calibration.yaml").write_text("something: else\n")  # not ours: ignored
    assert find_in_dir(tmp_path) == tmp_path / "endoscope_calibration.yaml"
    save(calib, tmp_path / "calibration.yaml")
    assert find_in_dir(tmp_path) == tmp_path / "calibration.yaml"
    assert _bitwise_equal(load(tmp_path), calib)


def test_own_format_keeps_metadata_and_marks_units(tmp_path):
    text = save(_rig(), tmp_path / "calibration.yaml").read_text()
    assert "format: endostereo-calibration" in text and "units: mm" in text and "version: 1" in text
    assert load(tmp_path / "calibration.yaml").metadata["rms_px"] == 0.25


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, message", [
    ("%YAML:1.0\n---\nM1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1,0,0,0,1,0,0,0,1]\n"
     "D1: [0,0,0,0,0]\nM2: [1,0,0,0,1,0,0,0,1]\nD2: [0,0,0,0,0]\nR: [1,0,0,0,1,0,0,0,1]\n", "lacks the key T"),
    ("M1: [1, 2]\nD1: [0]\nM2: [1]\nD2: [0]\nR: [1]\nT: [1, 2, 3]\n", "M1 has 2 values"),
    ("{ not json", "not valid YAML/JSON"),
    ("- just\n- a list\n", "no key/value mapping"),
    ("format: endostereo-calibration\nversion: 99\n", "version 99"),
    ("hello: world\n", "not a stereo calibration"),
])
def test_bad_files_raise_calibration_error_naming_the_file(tmp_path, text, message):
    path = _write(tmp_path / "broken_calib.yaml", text)
    with pytest.raises(CalibrationError, match=message) as info:
        load(path, image_size=(640, 480))
    assert "broken_calib.yaml" in str(info.value)


def test_missing_file_and_empty_folder(tmp_path):
    with pytest.raises(CalibrationError, match="nope.yaml does not exist"):
        load(tmp_path / "nope.yaml")
    with pytest.raises(CalibrationError, match="no calibration in"):
        load(tmp_path)
    _write(tmp_path / "intrinsics.yml", "M1: [1,0,0,0,1,0,0,0,1]\nD1: [0,0,0,0,0]\nM2: [1,0,0,0,1,0,0,0,1]\nD2: [0,0,0,0,0]\n")
    with pytest.raises(CalibrationError, match="no extrinsics.yml"):
        load(tmp_path / "intrinsics.yml", image_size=(640, 480))


def test_four_coefficients_read_as_opencv_or_fisheye_on_request(tmp_path):
    text = ("M1: [800,0,320,0,800,240,0,0,1]\nD1: [0.1,0.01,0.001,0.002]\nM2: [800,0,320,0,800,240,0,0,1]\n"
            "D2: [0.1,0.01,0.001,0.002]\nR: [1,0,0,0,1,0,0,0,1]\nT: [-4,0,0]\nimage_size: [640, 480]\n")
    path = _write(tmp_path / "c.yaml", text)
    pin = load(path)
    assert pin.image_size == (640, 480) and pin.distortion_model == "opencv"
    np.testing.assert_array_equal(pin.D1, [0.1, 0.01, 0.001, 0.002, 0.0])
    fish = load(path, distortion_model="fisheye")
    assert fish.distortion_model == "fisheye" and fish.D1.size == 4


def test_example_rig_files_agree():
    folder = REPO / "calib" / "examples" / "synthetic_rig"
    ours = load(folder / "calibration.yaml")
    assert ours.image_size == (640, 480) and ours.baseline == pytest.approx(5.0015, abs=1e-3)
    for name in ("endoscope_calibration.yaml", "calibration.json", "intrinsics.yml", "extrinsics.yml"):
        assert _bitwise_equal(load(folder / name), ours), name


def test_board_specs_in_calib_load_and_have_their_targets():
    from endostereo.calibration.boards import BoardSpec

    specs = sorted((REPO / "calib" / "boards").glob("*.yaml"))
    assert len(specs) >= 3
    for path in specs:
        spec = BoardSpec.load(path)
        if spec.units == "mm":  # printable
            assert path.with_suffix(".pdf").read_bytes().startswith(b"%PDF"), path.name


@pytest.mark.parametrize("fmt, name", [("endostereo", "calibration.yaml"), ("scared", "endoscope_calibration.yaml"),
                                       ("json", "calibration.json"), ("opencv", "intrinsics.yml")])
def test_save_into_a_folder_uses_the_usual_name(tmp_path, fmt, name):
    written = save(_rig(), tmp_path / "rig", format=fmt)
    assert written == tmp_path / "rig" / name
    assert find_in_dir(tmp_path / "rig") == written
    assert _bitwise_equal(load(tmp_path / "rig"), _rig())
