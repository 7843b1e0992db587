"""Real EXR files written and read back through the OpenEXR package."""
from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from endostereo.errors import InputError
from endostereo.io.exr import read_exr, write_exr


def test_round_trip_keeps_values_and_nan(tmp_path):
    rng = np.random.default_rng(0)
    depth_mm = (rng.random((13, 21)) * 200.0).astype(np.float32)
    depth_mm[3, 4] = np.nan
    depth_mm[0, :] = np.inf
    path = write_exr(tmp_path / "sub" / "000000.exr", depth_mm)
    back = read_exr(path)
    assert back.dtype == np.float32 and back.shape == (13, 21)
    assert np.array_equal(back, depth_mm, equal_nan=True)
    assert np.isnan(back[3, 4])


def test_float64_input_and_named_channel(tmp_path):
    disp = np.linspace(0.0, 64.0, 6 * 5).reshape(6, 5)
    path = write_exr(tmp_path / "d.exr", disp, channel="Z")
    assert np.allclose(read_exr(path, channel="Z"), disp, atol=1e-5)
    with pytest.raises(InputError, match="no channel"):
        read_exr(path, channel="Y")


def test_multichannel_file_prefers_y(tmp_path):
    y = np.full((4, 3), 7.0, np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"A": np.zeros_like(y), "Y": y}) as exr:
        exr.write(str(tmp_path / "m.exr"))
    assert np.array_equal(read_exr(tmp_path / "m.exr"), y)


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError):
        write_exr(tmp_path / "x.exr", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(InputError, match="no such"):
        read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError, match="cannot read"):
        read_exr(tmp_path / "junk.exr")
