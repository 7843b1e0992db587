"""`calibrate solve` on a stereo recording (two real videos through OpenCV): sharp, well-spread
views are chosen automatically; blurred frames and repeated poses are left out."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import BoardDetector
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.render import normalized_rays, render_pair
from endostereo.calibration.target import board_image
from endostereo.cli import main

BOARD = BoardSpec("chessboard", cols=7, rows=5, square_size=8.0)
SIZE = (320, 240)
RIG = StereoCalibration(
    SIZE, K1=[[280, 0, 161], [0, 279, 121], [0, 0, 1]], D1=[-0.2, 0.05, 0, 0, 0],
    K2=[[278, 0, 158], [0, 278, 119], [0, 0, 1]], D2=[-0.19, 0.04, 0, 0, 0],
    R=cv2.Rodrigues(np.array([0.0, -0.01, 0.0]))[0], T=[-5.0, 0.0, 0.0],
)
# (rx, ry deg, x, y, z mm) of the board centre; 14 distinct poses.
POSES = [(0, 0, 0, 0, 110), (20, 0, -8, 0, 105), (-20, 0, 8, 0, 105), (0, 25, 0, 6, 105),
         (0, -25, 0, -6, 105), (12, 12, -28, -18, 115), (-12, 12, 28, -18, 115), (12, -12, -28, 18, 115),
         (-12, -12, 28, 18, 115), (25, 15, 0, 0, 100), (-25, -15, 0, 0, 100), (0, 0, -30, 0, 120),
         (0, 0, 30, 0, 120), (15, -25, 0, 20, 110)]
BLURRED = {12, 13}  # these poses appear only blurred


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib_video")
    texture = board_image(BOARD, px_per_unit=5.0)
    rays = tuple(normalized_rays(K, D, "opencv", SIZE, 2) for K, D in ((RIG.K1, RIG.D1), (RIG.K2, RIG.D2)))
    centre = np.array([BOARD.square_size * (BOARD.cols - 1) / 2, BOARD.square_size * (BOARD.rows - 1) / 2, 0.0])
    frames, pose_of_frame = [], []
    rng = np.random.default_rng(3)
    for k, (rx, ry, x, y, z) in enumerate(POSES):
        Rb = cv2.Rodrigues(np.radians([rx, ry, 0.0]))[0]
        pair = render_pair(BOARD, texture, RIG, cv2.Rodrigues(Rb)[0], np.array([x, y, z]) - Rb @ centre,
                           rays, 2, noise_sigma=1.0, rng=rng)
        if k in BLURRED:
            pair = tuple(cv2.GaussianBlur(im, (0, 0), 1.6) for im in pair)
        repeats = 3 if k % 4 == 0 else 1  # the board held still for a moment
        frames += [pair] * repeats
        pose_of_frame += [k] * repeats
    writers = [cv2.VideoWriter(str(out / f"{side}.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10, SIZE)
               for side in ("left", "right")]
    for left, right in frames:
        writers[0].write(cv2.cvtColor(left, cv2.COLOR_GRAY2BGR))
        writers[1].write(cv2.cvtColor(right, cv2.COLOR_GRAY2BGR))
    for w in writers:
        w.release()
    return out, pose_of_frame, frames


def test_blurred_frames_still_show_the_board(recording):
    _, pose_of_frame, frames = recording
    detector = BoardDetector(BOARD, fast=True)
    blurred = [i for i, k in enumerate(pose_of_frame) if k in BLURRED]
    assert all(detector(frames[i][0]) is not None for i in blurred)  # so only sharpness excludes them


def test_solve_chooses_sharp_distinct_views_from_a_video(recording, tmp_path):
    video_dir, pose_of_frame, _ = recording
    out = tmp_path / "calibration.yaml"
    code = main(["calibrate", "solve", str(video_dir), "--board", "chessboard", "--cols", "7", "--rows", "5",
                 "--square-size", "8", "--max-views", "10", "--quiet", "--out", str(out)])
    assert code == 0
    report = json.loads((tmp_path / "calibration.report.json").read_text())
    sel = report["selection"]
    assert sel["source"] == "recording" and sel["layout"] == "separate"
    assert sel["examined"] == len(pose_of_frame) and sel["with_board"] == len(pose_of_frame)
    chosen_poses = [pose_of_frame[int(v["name"].removeprefix("frame"))] for v in report["views"]]
    assert len(chosen_poses) == 10
    assert len(set(chosen_poses)) == len(chosen_poses), "a pose held still was chosen twice"
    assert not set(chosen_poses) & BLURRED, "a blurred frame was chosen"
    assert report["baseline"] == pytest.approx(RIG.baseline, rel=0.01)
    assert report["rms_px"] < 0.3
