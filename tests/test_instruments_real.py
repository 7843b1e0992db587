"""benchmarks/instruments_real.py: hand-drawn instrument polygons become masks, masks are scored
against them pixel by pixel, the saturation priors keep what they should, and labelled frames missing
from the folder are named. Small synthetic images only; the real frames are never needed."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from endostereo.errors import InputError
from tests.conftest import benchmark_script


def _bench():
    return benchmark_script("instruments_real")


def test_a_rectangle_covers_its_outline_and_inside():
    mask = _bench().rasterise([[[2, 1], [5, 1], [5, 3], [2, 3]]], (8, 6))
    assert mask.shape == (6, 8) and mask.dtype == bool
    assert mask.sum() == 12  # x 2..5 by y 1..3, vertices at pixel centres
    assert mask[1, 2] and mask[3, 5] and not mask[0, 2] and not mask[1, 6]


def test_polygons_add_up_and_a_slit_cuts_a_jaws_opening():
    bench = _bench()
    two = bench.rasterise([[[0, 0], [3, 0], [3, 3], [0, 3]], [[2, 2], [5, 2], [5, 5], [2, 5]]], (8, 8))
    assert two.sum() == 16 + 16 - 4  # two 4 x 4 squares sharing a 2 x 2 corner
    # a 9 x 9 square with a keyhole slit to a 3 x 3 opening in its middle: 81 - 9 + the slit's own pixels
    ring = bench.rasterise([[[0, 0], [8, 0], [8, 8], [0, 8], [0, 4], [3, 4], [3, 5], [5, 5], [5, 3], [3, 3],
                             [3, 4], [0, 4]]], (9, 9))
    assert not ring[4, 4]
    assert ring[0, 0] and ring[8, 8] and ring[4, 1]
    assert ring.sum() == 81 - 1  # vertices on the opening's outline stay filled: only its centre is out


def test_scores_of_a_mask_shifted_against_its_label():
    bench = _bench()
    truth = np.zeros((10, 10), bool)
    truth[2:6, 2:6] = True  # 16 instrument pixels
    mask = np.zeros((10, 10), bool)
    mask[4:8, 2:6] = True  # 8 of them, and 8 tissue pixels
    counts = bench.score(mask, truth)
    assert (counts.hit, counts.missed, counts.wrong, counts.tissue) == (8, 8, 8, 84)
    assert counts.iou == pytest.approx(8 / 24)
    assert counts.recall == pytest.approx(0.5)
    assert counts.tissue_wrong == pytest.approx(8 / 84)


def test_ignored_pixels_count_neither_way():
    bench = _bench()
    truth = np.zeros((10, 10), bool)
    truth[2:6, 2:6] = True
    mask = np.zeros((10, 10), bool)
    mask[4:8, 2:6] = True
    ignore = np.zeros((10, 10), bool)
    ignore[7, 2:6] = True  # 4 masked tissue pixels
    ignore[2, 2:6] = True  # 4 unmasked instrument pixels
    counts = bench.score(mask, truth, ignore)
    assert (counts.hit, counts.missed, counts.wrong, counts.tissue) == (8, 4, 4, 80)
    assert counts.iou == pytest.approx(0.5)
    assert counts.recall == pytest.approx(8 / 12)
    assert counts.tissue_wrong == pytest.approx(0.05)


def test_totals_pool_pixels_not_frame_scores():
    bench = _bench()
    total = bench.Counts(10, 0, 0, 90) + bench.Counts(0, 10, 30, 60)
    assert (total.hit, total.missed, total.wrong, total.tissue) == (10, 10, 30, 150)
    assert total.iou == pytest.approx(10 / 50)  # the mean of the two frames' IoU would be 0.5
    assert total.recall == pytest.approx(0.5)
    assert total.tissue_wrong == pytest.approx(0.2)
    assert bench.Counts().iou is None and bench.Counts().tissue_wrong is None


def test_saturation_prior_keeps_grey_regions_and_the_border_rule_drops_an_island():
    bench = _bench()
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[:] = (180, 40, 40)  # saturated red tissue: S = 255 * 140 / 180 = 198
    rgb[0:5, 0:6] = (120, 120, 120)  # grey shaft entering at the corner: S = 0
    rgb[10:14, 12:16] = (200, 190, 195)  # pale island in the middle: S = 255 * 10 / 200 = 12.75
    saturation = bench.saturation(rgb)
    assert saturation[2, 2] == 0 and saturation[11, 13] == 13 and saturation[18, 25] == 198
    segmented = np.zeros((20, 30), bool)
    segmented[1:3, 1:3] = True  # the segmenter found a bit of the shaft
    masks = bench.prior_masks(saturation, segmented, threshold=64)
    assert masks["saturation < t"].sum() == 30 + 16
    border = masks["saturation < t, border regions"]
    assert border.sum() == 30 and border[0:5, 0:6].all()
    assert masks["segmenter restricted to L"].sum() == 4
    assert masks["segmenter grown by the regions of L it touches"].sum() == 30
    nothing = bench.prior_masks(saturation, np.zeros((20, 30), bool), threshold=64)
    assert not nothing["regions of L the segmenter touches"].any()


def test_tuning_half_is_every_second_frame_by_name():
    assert _bench().tuning_half(["c.jpg", "a.jpg", "d.jpg", "b.jpg", "e.jpg"]) == {"a.jpg", "c.jpg", "e.jpg"}


def _labels(tmp_path, frames: dict, size=(64, 48)):
    path = tmp_path / "labels.json"
    path.write_text(json.dumps({"source": "test frames", "image_size": list(size), "frames": frames}))
    return path


def test_a_missing_frame_is_named_and_the_others_scored(tmp_path, capsys):
    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    image = np.full((48, 64, 3), (40, 40, 180), np.uint8)
    image[:, :20] = (128, 128, 128)
    assert cv2.imwrite(str(frames_dir / "000100.jpg"), image)
    box = [[0, 0], [19, 0], [19, 47], [0, 47]]
    labels = _labels(tmp_path, {"000100.jpg": {"instruments": [box]}, "000200.jpg": {"instruments": [box]}})
    _bench().main([str(frames_dir), "--labels", str(labels), "--results-name", ""])
    out = capsys.readouterr()
    assert "000200.jpg" in out.err and "missing" in out.err
    assert "| 000100.jpg |" in out.out and "| 000200.jpg |" not in out.out
    assert "1 real frames (1 missing)" in out.out


def test_a_folder_without_any_labelled_frame_is_refused(tmp_path):
    labels = _labels(tmp_path, {"000100.jpg": {"instruments": [[[0, 0], [5, 0], [5, 5]]]}})
    with pytest.raises(InputError, match="none of the 1 labelled frames"):
        _bench().main([str(tmp_path), "--labels", str(labels), "--results-name", ""])


def test_bad_labels_name_the_file_and_the_frame(tmp_path):
    bench = _bench()
    outside = _labels(tmp_path, {"000100.jpg": {"instruments": [[[0, 0], [70, 0], [5, 5]]]}})
    with pytest.raises(InputError, match=r"000100\.jpg.*outside the 64 x 48 image"):
        bench.load_labels(outside)
    short = _labels(tmp_path, {"000100.jpg": {"instruments": [[[0, 0], [5, 0]]]}})
    with pytest.raises(InputError, match="3 or more"):
        bench.load_labels(short)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="broken.json"):
        bench.load_labels(tmp_path / "broken.json")


def test_the_shipped_labels_are_valid_and_cover_the_picture_frames():
    bench = _bench()
    labels = bench.load_labels(bench.DEFAULT_LABELS)
    assert labels["image_size"] == [1280, 960]
    assert len(labels["frames"]) >= 20
    assert set(bench.PICTURE_FRAMES) <= set(labels["frames"])
    for entry in labels["frames"].values():
        assert entry["instruments"]


def test_picture_has_three_panels_per_frame_and_stays_small(tmp_path):
    bench = _bench()
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)  # noise: the hardest case for JPEG size
    mask = np.zeros((96, 128), bool)
    mask[10:50, 10:60] = True
    out = bench.picture([("a.jpg", rgb, mask, mask, 1.0), ("b.jpg", rgb, ~mask, mask, 0.0)], tmp_path / "p.jpg")
    image = cv2.imread(str(out))
    assert image.shape == (2 * bench.PANEL[1], 3 * bench.PANEL[0], 3)
    assert out.stat().st_size < 300_000


def test_the_segmenters_priors_are_tuned_to_join_an_unsure_grey_shaft():
    bench = _bench()
    rgb = np.full((24, 32, 3), (190, 70, 60), np.uint8)
    rgb[10:14, 0:20] = 110  # a grey shaft from the left border
    truth = np.zeros((24, 32), bool)
    truth[10:14, 0:20] = True
    probability = np.zeros((24, 32), np.float32)
    probability[10:14, 0:20] = 0.15  # unsure on the shaft: alone the segmenter misses it
    frame = {"rgb": rgb, "probability": probability, "truth": truth, "ignore": np.zeros_like(truth)}
    params = bench.tune_segmenter_priors([frame])
    assert set(params) == {"none", "saturation", "saturation+regions", "saturation+regions+colour"}
    assert params["saturation"].unsure_probability <= 0.1  # 0.2 and 0.3 leave the shaft out
    whole = bench.score(bench.segmenter_mask(frame, "saturation", params["saturation"]), truth)
    assert whole.iou == 1.0
    assert bench.score(bench.segmenter_mask(frame, "none", params["none"]), truth).iou == 0.0


def test_labelled_frames_are_read_by_half(tmp_path):
    from endostereo.instruments.real_labels import read_labelled_frames

    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    for name in ("000100.jpg", "000200.jpg", "000300.jpg"):
        assert cv2.imwrite(str(frames_dir / name), np.zeros((48, 64, 3), np.uint8))
    box = [[0, 0], [9, 0], [9, 9], [0, 9]]
    labels = _labels(tmp_path, {n: {"instruments": [box]} for n in ("000100.jpg", "000200.jpg", "000300.jpg")})
    tuning = read_labelled_frames(frames_dir, labels, only="tuning")
    held = read_labelled_frames(frames_dir, labels, only="held out")
    assert [f.name for f in tuning] == ["000100.jpg", "000300.jpg"] and [f.name for f in held] == ["000200.jpg"]
    assert tuning[0].truth.sum() == 100 and not tuning[0].ignore.any()
    with pytest.raises(InputError, match="none of the 3 frames"):
        read_labelled_frames(tmp_path, labels)


def test_right_views_pair_by_name_or_with_an_r_suffix(tmp_path):
    bench = _bench()
    for name in ("000100.jpg", "000200_r.jpg"):
        (tmp_path / name).write_bytes(b"")
    assert bench.right_frame(tmp_path, "000100.jpg") == tmp_path / "000100.jpg"
    assert bench.right_frame(tmp_path, "000200.jpg") == tmp_path / "000200_r.jpg"
    assert bench.right_frame(tmp_path, "000300.jpg") is None
    with pytest.raises(InputError, match=r"no right view of 000300\.jpg \(looked for 000300\.jpg and 000300_r\.jpg\)"):
        bench.read_disparity(np.zeros((4, 4, 3), np.uint8), tmp_path, "000300.jpg")


def test_the_pairs_disparity_comes_back_at_the_frames_size_and_pixels():
    bench = _bench()
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (192, 360, 3)).astype(np.uint8), (0, 0), 1.5)
    left, right = texture[:, 20:340].copy(), texture[:, 32:352].copy()  # the right view 12 px to the left
    disparity = bench.pair_disparity(left, right)
    assert disparity.shape == (192, 320) and disparity.dtype == np.float32
    assert np.isfinite(disparity).mean() > 0.2
    assert np.nanmedian(disparity) == pytest.approx(12.0, abs=0.5)  # matched at half size, in full-size px


def test_the_depth_priors_are_tuned_to_take_a_near_grey_bar(monkeypatch):
    bench = _bench()
    rgb = np.full((60, 80, 3), (190, 70, 60), np.uint8)
    rgb[20:30, 30:] = 110  # a grey bar from the right border
    truth = np.zeros((60, 80), bool)
    truth[20:30, 30:] = True
    disparity = np.full((60, 80), 10.0, np.float32)
    disparity[truth] += 30  # 30 px nearer than the tissue
    frame = {"rgb": rgb, "saturation": bench.saturation(rgb), "probability": np.zeros((60, 80), np.float32),
             "truth": truth, "ignore": np.zeros_like(truth), "disparity": disparity}
    # 40 px is more than the bar stands out; 0 lets no near region join
    monkeypatch.setattr(bench, "DEPTH_GRID", {**bench.DEPTH_GRID, "unsure_probability": (0.3,), "saturation_max": (64,),
                                              "region_saturation_max": (32,), "near_disparity_px": (15, 40),
                                              "near_saturation_max": (0, 64), "tissue_window": (0.5,),
                                              "tissue_percentile": (10,)})
    tuned = bench.tune_depth_priors([frame], max_tissue_wrong=0.02)
    assert set(tuned) == {"depth", "saturation+regions+depth"}
    assert (tuned["depth"].near_disparity_px, tuned["depth"].near_saturation_max) == (15, 64)
    assert bench.score(bench.segmenter_mask(frame, "depth", tuned["depth"]), truth).iou == 1.0
    assert bench.score(bench.segmenter_mask(frame, "saturation+regions", bench.PriorParameters()), truth).iou == 0.0


def test_a_depth_prior_without_right_frames_is_refused(tmp_path):
    with pytest.raises(InputError, match="--segmenter-prior depth needs each frame's disparity: give --right-frames"):
        _bench().main([str(tmp_path), "--segmenter-prior", "depth", "--results-name", ""])


def test_right_frames_add_the_depth_priors_rows(tmp_path, capsys):
    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (192, 360, 3)).astype(np.uint8), (0, 0), 1.5)
    left_dir, right_dir = tmp_path / "left", tmp_path / "right"
    left_dir.mkdir()
    right_dir.mkdir()
    assert cv2.imwrite(str(left_dir / "000100.png"), texture[:, 20:340])
    assert cv2.imwrite(str(right_dir / "000100_r.png"), texture[:, 32:352])
    labels = _labels(tmp_path, {"000100.png": {"instruments": [[[0, 0], [19, 0], [19, 47], [0, 47]]]}}, size=(320, 192))
    _bench().main([str(left_dir), "--right-frames", str(right_dir), "--labels", str(labels), "--results-name", ""])
    out = capsys.readouterr().out
    for prior in ("depth", "saturation+regions+depth"):
        assert f"| {prior} | best IoU, tissue wrong <= 2 % " in out
    assert "(the defaults) | near_disparity_px 15" in out or "| depth | the defaults | near_disparity_px 15.0" in out


def test_the_saturation_split_takes_the_greyest_tissue_and_the_most_saturated_instrument_part():
    rgb = np.zeros((40, 50, 3), np.uint8)
    rgb[:] = (200, 100, 100)  # tissue: saturation 127
    rgb[:, 40:] = (200, 150, 150)  # paler tissue: saturation 64, a fifth of the frame
    truth = np.zeros((40, 50), bool)
    truth[0:10, 0:10] = True
    rgb[0:10, 0:10] = (100, 90, 90)  # a grey part: saturation 26 (255 x 10 / 100, rounded)
    truth[20:30, 0:10] = True
    rgb[20:30, 0:10] = (120, 120, 120)  # saturation 0
    sat = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 1]
    frame = {"saturation": sat, "truth": truth, "ignore": np.zeros((40, 50), bool)}
    split = _bench().saturation_split([frame])
    assert split["instrument parts, largest median"] == int(sat[0, 0]) == 26
    assert split["tissue, smallest median"] == int(sat[0, 20]) == 127  # the frame's median, not its palest part
    assert split["midpoint"] == (26 + 127) // 2
