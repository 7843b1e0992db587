"""Instrument masks: folders of masks as users bring them, mask growth, the segmenter network and
its checkpoints, and training that learns."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endostereo.errors import InputError
from endostereo.instruments import MaskFolder, grow
from endostereo.instruments.network import InstrumentNet
from endostereo.instruments.segmenter import InstrumentSegmenter, network_size, save_segmenter


def _write(path, image) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def test_mask_folder_reads_frame_numbers_as_endovis_names_them(tmp_path):
    size = (40, 30)
    masks = tmp_path / "masks"
    binary = np.zeros((30, 40), np.uint8)
    binary[5:10, 5:15] = 255
    labels = np.zeros((30, 40), np.uint8)
    labels[20:25, 0:4] = 3  # a part label: any non-zero value is instrument
    colour = np.zeros((30, 40, 3), np.uint8)
    colour[0:2, 30:40, 1] = 200  # a colour mask
    rgba = np.zeros((30, 40, 4), np.uint8)
    rgba[..., 3] = 255  # opaque everywhere: alpha is not instrument
    rgba[10:12, 0:5, 2] = 255
    _write(masks / "000000.png", binary)
    _write(masks / "frame001.png", labels)
    _write(masks / "2.png", colour)
    _write(masks / "img_3.png", rgba)
    _write(masks / "4.jpg", binary)  # lossy: not a mask format, ignored
    (masks / "notes.txt.bak").write_text("000004")  # not an image suffix: ignored
    folder = MaskFolder(masks)
    assert sorted(folder.files) == [0, 1, 2, 3]
    assert folder.read_raw(0, size).sum() == 50
    assert folder.read_raw(1, size).sum() == 20
    assert folder.read_raw(2, size).sum() == 20
    assert folder.read_raw(3, size).sum() == 10
    folder.check_covers([0, 1, 2, 3])


def test_mask_folder_errors_name_the_file_and_the_fix(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        MaskFolder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no mask images"):
        MaskFolder(tmp_path / "empty")
    masks = tmp_path / "masks"
    _write(masks / "000003.png", np.zeros((30, 40), np.uint8))
    _write(masks / "frame3.png", np.zeros((30, 40), np.uint8))
    with pytest.raises(InputError, match="both the mask of frame 3"):
        MaskFolder(masks)
    (masks / "frame3.png").unlink()
    folder = MaskFolder(masks)
    with pytest.raises(InputError, match=r"no instrument mask for 2 of the 3 frames selected \(frames 0, 1\)"):
        folder.check_covers([0, 1, 3])
    with pytest.raises(InputError, match=r"000003.png is 40x30 px but the raw frames are 64x48 px"):
        folder.read_raw(3, (64, 48))


def test_grow_adds_a_disc_of_the_margin():
    mask = np.zeros((41, 41), bool)
    mask[20, 20] = True
    for radius in (1, 3, 6):
        grown = grow(mask, radius)
        ys, xs = np.nonzero(grown)
        assert np.abs(ys - 20).max() == radius and np.abs(xs - 20).max() == radius
        assert np.pi * (radius - 0.5) ** 2 < grown.sum() < np.pi * (radius + 0.5) ** 2 + 4
    assert np.array_equal(grow(mask, 0), mask) and grow(mask, 0) is not mask


def test_network_keeps_any_frame_size():
    net = InstrumentNet().eval()
    with torch.inference_mode():
        out = net(torch.rand(2, 3, 101, 133))
    assert out.shape == (2, 1, 101, 133)
    assert network_size((640, 512)) == (320, 256) and network_size((1280, 1024)) == (320, 256)
    assert network_size((1920, 1080)) == (320, 180)


def test_segmenter_checkpoint_round_trip_and_errors(tmp_path):
    net = InstrumentNet()
    path = save_segmenter(net, tmp_path / "w.pt", {"validation": {"iou": 0.5}})
    seg = InstrumentSegmenter.load(path)
    image = (np.random.default_rng(0).random((96, 120, 3)) * 255).astype(np.uint8)
    with torch.inference_mode():
        x = torch.from_numpy(cv2.resize(image, (320, 256))).permute(2, 0, 1)[None].float() / 255.0
        expected = torch.sigmoid(net.eval()(x))[0, 0].numpy()
    prob = seg.probability(image)
    assert prob.shape == (96, 120)
    # The segmenter resizes in and out: its probabilities are the network's, resampled.
    assert abs(float(prob.mean()) - float(expected.mean())) < 0.02
    assert seg.describe()["validation"] == {"iou": 0.5}
    with pytest.raises(InputError, match="no instrument segmenter weights"):
        InstrumentSegmenter.load(tmp_path / "nothing.pt")
    torch.save({"model": {}}, tmp_path / "sttr.pt")
    with pytest.raises(InputError, match="STTR weights go to --model"):
        InstrumentSegmenter.load(tmp_path / "sttr.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable"):
        InstrumentSegmenter.load(tmp_path / "junk.pt")


def test_training_learns_instruments_from_rendered_frames(tmp_path):
    from endostereo.train.instruments import SegmenterTraining, render_frames, train_segmenter, validation_iou

    frames = render_frames(11, 2, 4, (320, 256), progress=False)
    assert frames.images.shape == (8, 256, 320, 3) and 0.01 < frames.masks.mean() < 0.6
    torch.manual_seed(0)
    before = validation_iou(InstrumentNet(), frames)
    # Enough for every CPU kind: 60 steps reached IoU 0.45 on an AVX-512 Xeon (over 0.5 on AVX2), 100 reach 0.69.
    config = SegmenterTraining(crop=(160, 128), steps=100, batch_size=4, lr=3e-3, surgical=0.0)
    result = train_segmenter(tmp_path / "w.pt", config, frames=frames, val=frames, progress=False)
    # Fitting its own frames: an untrained net scores about what a constant guess does.
    assert result["best_iou"] > max(0.5, before + 0.2), (before, result)
    seg = InstrumentSegmenter.load(tmp_path / "w.pt")
    assert seg.describe()["validation"]["iou"] == pytest.approx(result["best_iou"], abs=1e-4)


def test_training_settings_are_checked_before_any_rendering(tmp_path):
    from endostereo.train.instruments import SegmenterTraining, train_segmenter

    with pytest.raises(InputError, match="--steps must be at least 1"):
        SegmenterTraining(steps=0)
    with pytest.raises(InputError, match="--size must be 320 px wide"):
        SegmenterTraining(size=(640, 512))
    with pytest.raises(InputError, match="--crop 400x192 is larger"):
        SegmenterTraining(crop=(400, 192))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot write there"):
        train_segmenter(blocker / "w.pt", SegmenterTraining(), progress=False)


def test_priors_turn_only_unsure_unsaturated_pixels():
    from endostereo.instruments.priors import PriorParameters, apply_prior

    image = np.zeros((4, 6, 3), np.uint8)
    image[:, :3] = (120, 120, 118)  # grey: saturation 4
    image[:, 3:] = (200, 60, 50)  # tissue red: saturation 191
    prob = np.array([[0.9, 0.3, 0.05, 0.9, 0.3, 0.05]] * 4, np.float32)
    params = PriorParameters(unsure_probability=0.1, saturation_max=64, tissue_saturation_min=256)
    assert np.array_equal(apply_prior("none", prob, image, 0.5, params), prob > 0.5)
    mask = apply_prior("saturation", prob, image, 0.5, params)
    # confident pixels stay, the unsure grey one joins, the unsure red one and the sure-not grey one do not
    assert mask[0].tolist() == [True, True, False, True, False, False]
    # With the tissue rule, the confident red column is a region of tissue's saturation and leaves.
    mask = apply_prior("saturation", prob, image, 0.5, PriorParameters(unsure_probability=0.1, saturation_max=64))
    assert mask[0].tolist() == [True, True, False, False, False, False]
    with pytest.raises(ValueError, match="unknown instrument prior 'colour'; choose one of none, saturation"):
        apply_prior("colour", prob, image, 0.5, params)


def test_the_regions_prior_adds_grey_border_regions_the_mask_touches():
    from endostereo.instruments.priors import PriorParameters, apply_prior

    image = np.full((20, 20, 3), (200, 60, 50), np.uint8)
    image[0:10, 0:3] = 100  # grey, from the border, touched by the mask below
    image[12:20, 17:20] = 100  # grey, from the border, not touched
    image[8:12, 8:12] = 100  # grey, inside, touched
    prob = np.zeros((20, 20), np.float32)
    prob[5, 2] = prob[9, 9] = 0.9
    mask = apply_prior("saturation+regions", prob, image, 0.5, PriorParameters(region_saturation_max=48))
    assert mask[0:10, 0:3].all() and not mask[12:20, 17:20].any()
    assert mask[9, 9] and mask.sum() == 30 + 1  # the inside grey square is not a border region


def _shaft_over_pink_tissue():
    """A 120 x 160 frame of noisy pink tissue (HSV saturation about 107: under the saturation prior's
    128, over the tissue rule's 76) with a grey shaft from the left border (rows 50-69, columns
    0-99, saturation about 23). Returns (rgb, shaft)."""
    rng = np.random.default_rng(0)
    rgb = np.empty((120, 160, 3), np.float32)
    rgb[:] = (215, 135, 125)
    shaft = np.zeros((120, 160), bool)
    shaft[50:70, 0:100] = True
    rgb[shaft] = (70, 72, 76)
    return np.clip(rgb + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8), shaft


def test_the_colour_prior_keeps_the_shaft_and_drops_the_unsure_tissue_around_it():
    from dataclasses import replace

    from endostereo.instruments.priors import apply_prior, default_parameters

    rgb, shaft = _shaft_over_pink_tissue()
    prob = np.zeros((120, 160), np.float32)
    prob[40:80, 60:100] = 0.4  # unsure over the shaft's end and the tissue beside it
    prob[55:65, 80:100] = 0.9  # sure on the end's core
    # Without the spot rule, which also drops that tissue: the colour step's own part.
    params = replace(default_parameters("saturation+regions+colour"), tissue_spot_share=1.0)
    regions = apply_prior("saturation+regions", prob, rgb, 0.5, params)
    # The saturation prior takes the unsure pink tissue (saturation under 128) with the shaft.
    assert regions[40:50, 60:100].all() and regions[70:80, 60:100].all()
    colour = apply_prior("saturation+regions+colour", prob, rgb, 0.5, params)
    # Its colours are the rest of the tissue's: the colour model gives it back, and keeps the whole shaft.
    assert np.array_equal(colour, shaft)
    assert np.array_equal(apply_prior("saturation+regions+colour", prob, rgb, 0.5, params), colour)  # repeatable


def test_the_colour_prior_finds_a_grey_shaft_from_the_border_the_network_missed():
    from endostereo.instruments.priors import apply_prior, default_parameters
    from endostereo.instruments.view import FieldStop

    rgb, shaft = _shaft_over_pink_tissue()
    nothing = np.zeros((120, 160), np.float32)
    params = default_parameters("saturation+regions+colour")
    assert not apply_prior("saturation+regions", nothing, rgb, 0.5, params).any()
    assert np.array_equal(apply_prior("saturation+regions+colour", nothing, rgb, 0.5, params), shaft)
    # A field stop's outside is never masked, and its edge is the border the shaft must reach.
    outside = np.zeros((120, 160), bool)
    outside[:, :10] = True
    edge = np.zeros((120, 160), bool)
    edge[:, 10] = True
    rgb[outside] = 0
    mask = apply_prior("saturation+regions+colour", nothing, rgb, 0.5, params, stop=FieldStop(outside, edge))
    assert np.array_equal(mask, shaft & ~outside)
    # Without any unsaturated region from the border the mask stays empty.
    assert not apply_prior("saturation+regions+colour", nothing, np.full_like(rgb, (215, 135, 125)), 0.5,
                           params).any()


def test_a_wrist_joined_to_the_border_through_an_unsure_grey_shaft_is_kept(monkeypatch):
    image = np.full((48, 64, 3), (190, 70, 60), np.uint8)
    image[20:26, 0:40] = 90  # the grey shaft from the left border
    image[18:28, 36:46] = 130  # its metal wrist
    prob = np.zeros((48, 64), np.float32)
    prob[20:26, 0:40] = 0.3  # unsure on the shaft
    prob[18:28, 36:46] = 0.95  # sure on the wrist
    for prior, kept in (("none", False), ("saturation", True)):
        seg = InstrumentSegmenter(InstrumentNet(), prior=prior)
        monkeypatch.setattr(seg, "probability", lambda _: prob)
        mask = seg.segment(image)
        assert bool(mask[22, 40]) is kept and bool(mask[22, 5]) is kept
        assert seg.describe()["prior"] == prior
    with pytest.raises(InputError, match="unknown instrument prior 'colour'"):
        InstrumentSegmenter(InstrumentNet(), prior="colour")


def test_the_prior_setting_names_its_flag_and_keeps_old_fingerprints():
    from endostereo.instruments.settings import InstrumentSettings

    assert InstrumentSettings().relevant()["instrument_prior"] == "saturation+regions"
    assert "instrument_prior" not in InstrumentSettings(instrument_prior="none").relevant()
    assert InstrumentSettings(instrument_prior="saturation").relevant()["instrument_prior"] == "saturation"
    InstrumentSettings(instrument_prior="saturation+regions+colour").validate()  # offered: needs the frame alone
    assert "instrument_prior" not in InstrumentSettings(instrument_masks="off", instrument_prior="saturation").relevant()
    with pytest.raises(InputError, match="--instrument-prior must be one of none, saturation"):
        InstrumentSettings(instrument_prior="colour").validate()
    # reconstruct has no disparity before the masks: the depth priors are refused, saying why
    with pytest.raises(InputError, match="got 'depth' .a depth prior: its disparity threshold holds for one rig"):
        InstrumentSettings(instrument_prior="depth").validate()


def _near_bar_scene():
    """A 120 x 160 frame: textured red tissue on a sloping far plane (disparity 10-18 px), a grey bar
    from the right border 40 px nearer (rows 50-65), a red tissue bump from the top border as near
    (rows 0-19, columns 20-43) and a pale patch from the bottom border at tissue depth (rows 96-119,
    columns 10-49). Returns (rgb, disparity_px, bar, bump, patch)."""
    rng = np.random.default_rng(3)
    shade = rng.uniform(0.7, 1.0, (120, 160, 1))
    rgb = (np.array([200, 70, 60]) * shade).astype(np.uint8)  # saturation about 180 everywhere
    disparity = np.tile(10 + 0.05 * np.arange(160, dtype=np.float32), (120, 1))
    bar, bump, patch = (np.zeros((120, 160), bool) for _ in range(3))
    bar[50:66, 70:] = True
    bump[0:20, 20:44] = True
    patch[96:, 10:50] = True
    rgb[bar] = 110
    rgb[patch] = (200, 195, 198)
    disparity[bar | bump] += 40
    disparity[56:59, 100:103] = np.nan  # a specular hole on the bar
    return rgb, disparity, bar, bump, patch


def test_relative_disparity_is_zero_on_sloping_tissue_and_high_on_what_is_nearer():
    from endostereo.instruments.depth_prior import relative_disparity

    _, disparity, bar, bump, _ = _near_bar_scene()
    relative = relative_disparity(disparity, window_width=0.25, percentile=10)
    assert relative.shape == (120, 160) and relative.dtype == np.float32
    tissue = ~(bar | bump)
    assert np.abs(relative[tissue]).max() < 3  # the window's tissue level follows the slope
    assert relative[bar].min() > 30 and relative[bump].min() > 30
    assert np.isfinite(relative[56:59, 100:103]).all()  # the hole takes its cell's median
    assert np.isnan(relative_disparity(np.full((20, 40), np.nan, np.float32), 0.25, 10)).all()


def test_the_depth_prior_takes_a_near_grey_bar_not_a_near_tissue_bump():
    from endostereo.instruments.priors import apply_prior, border_regions

    rgb, disparity, bar, bump, _ = _near_bar_scene()
    prob = np.zeros((120, 160), np.float32)  # the network sees nothing
    mask = border_regions(apply_prior("depth", prob, rgb, 0.5, disparity_px=disparity))
    assert np.array_equal(mask, bar)  # the hole too; the bump is tissue-coloured, the far tissue far
    assert not apply_prior("saturation+regions", prob, rgb, 0.5).any()  # colour alone sees none of it


def test_depth_removes_pale_tissue_the_saturation_prior_took_and_keeps_the_bar():
    from endostereo.instruments.priors import PriorParameters, apply_prior, border_regions

    rgb, disparity, bar, _, patch = _near_bar_scene()
    prob = np.zeros((120, 160), np.float32)
    prob[110, 20] = prob[58, 140] = 0.9  # the network is sure of a pixel of the patch and of the bar
    params = PriorParameters(region_saturation_max=48)
    pale = border_regions(apply_prior("saturation+regions", prob, rgb, 0.5, params))
    assert pale[patch].all() and pale[bar].all()
    both = border_regions(apply_prior("saturation+regions+depth", prob, rgb, 0.5, params, disparity_px=disparity))
    assert np.array_equal(both, bar)  # the patch lies at tissue depth: it goes, sure pixel and all
    # without any disparity (SGBM found nothing) the depth part leaves the mask as colour made it
    unknown = np.full((120, 160), np.nan, np.float32)
    assert np.array_equal(border_regions(apply_prior("saturation+regions+depth", prob, rgb, 0.5, params,
                                                     disparity_px=unknown)), pale)


def test_depth_priors_need_a_disparity_of_the_frames_size(monkeypatch):
    from endostereo.instruments.priors import apply_prior

    rgb, disparity, bar, _, _ = _near_bar_scene()
    prob = np.zeros((120, 160), np.float32)
    with pytest.raises(ValueError, match="'depth' needs the frame's disparity .* without one use 'none'"):
        apply_prior("depth", prob, rgb, 0.5)
    with pytest.raises(ValueError, match="disparity_px is 80 x 60 px but the frame is 160 x 120 px"):
        apply_prior("saturation+regions+depth", prob, rgb, 0.5, disparity_px=disparity[:60, :80])
    # the image priors ignore a disparity
    assert np.array_equal(apply_prior("saturation", prob, rgb, 0.5, disparity_px=disparity),
                          apply_prior("saturation", prob, rgb, 0.5))
    seg = InstrumentSegmenter(InstrumentNet(), prior="depth")
    monkeypatch.setattr(seg, "probability", lambda _: prob)
    assert seg.needs_disparity and not InstrumentSegmenter(InstrumentNet()).needs_disparity
    with pytest.raises(ValueError, match="call segment.rgb, disparity_px=...."):
        seg.segment(rgb)
    assert np.array_equal(seg.segment(rgb, disparity_px=disparity), bar)


def test_prior_parameters_name_what_is_wrong():
    from endostereo.instruments.priors import PriorParameters, default_parameters

    for field, value, message in (("near_disparity_px", 0, "near_disparity_px must be a finite number of px > 0"),
                                  ("near_disparity_px", float("nan"), "near_disparity_px"),
                                  ("tissue_window", 1.5, r"tissue_window must be a fraction .* \(0, 1\], got 1.5"),
                                  ("tissue_percentile", -1, r"tissue_percentile must be a number in \[0.0, 100.0\]"),
                                  ("unsure_probability", 2, "unsure_probability"),
                                  ("near_saturation_max", "64", "near_saturation_max .* got '64'"),
                                  ("colour_seed_saturation_max", 300, r"colour_seed_saturation_max must be a number "
                                                                      r"in \[0, 256\], got 300"),
                                  ("colour_tissue_saturation_min", -1, "colour_tissue_saturation_min"),
                                  ("tissue_spot_share", 1.5, r"tissue_spot_share must be a number in \[0.0, 1.0\]")):
        with pytest.raises(ValueError, match=message):
            PriorParameters(**{field: value})
    # each depth prior has its own defaults; the image priors share PriorParameters'
    assert default_parameters("saturation+regions") == PriorParameters()
    assert default_parameters("saturation+regions+depth").region_saturation_max == 48
    assert default_parameters("depth").near_disparity_px == 15
    assert default_parameters("saturation+regions+colour") == PriorParameters(region_saturation_max=48)


def test_surgical_augmentation_adds_glints_and_red_but_keeps_the_size():
    from endostereo.train.instrument_augment import _photometric

    grey = np.full((48, 64, 3), 110, np.uint8)
    outs = [_photometric(np.random.default_rng(k), grey, surgical=2.0) for k in range(40)]
    assert all(o.shape == grey.shape and o.dtype == np.uint8 for o in outs)
    plain = [_photometric(np.random.default_rng(k), grey, surgical=0.0) for k in range(40)]
    # Saturating glints: a few pixels far above the frame's median.
    glints = lambda o: int((o.mean(axis=2) > np.median(o) + 80).sum())  # noqa: E731
    assert sum(glints(o) > 0 for o in outs) >= 5 and sum(glints(o) > 0 for o in plain) == 0
    assert max(float(o[..., 0].mean() - o[..., 1].mean()) for o in outs) > 30


def test_new_training_options_are_checked(tmp_path):
    from endostereo.train.instruments import SegmenterTraining

    with pytest.raises(InputError, match="--instrument-style must be one of grasper, endowrist, mixed"):
        SegmenterTraining(instrument_style="robot")
    with pytest.raises(InputError, match="--surgical must be in"):
        SegmenterTraining(surgical=-1)
    with pytest.raises(InputError, match="--init .*no such weights file"):
        SegmenterTraining(init=str(tmp_path / "none.pt"))
    with pytest.raises(InputError, match="--real-frames .*not a folder"):
        SegmenterTraining(real_frames=str(tmp_path / "none"))


def test_ignored_pixels_leave_the_loss_unchanged():
    from endostereo.train.instruments import segmentation_loss

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 1, 8, 8, generator=g)
    target = (torch.rand(2, 1, 8, 8, generator=g) > 0.5).float()
    weight = torch.ones_like(target)
    weight[..., :, :3] = 0.0
    other = logits.clone()
    other[..., :, :3] = 40.0  # anything at all where nothing is labelled
    assert segmentation_loss(other, target, weight) == pytest.approx(float(segmentation_loss(logits, target, weight)))
    # With no weight every pixel counts: the same as weight 1 everywhere, and the ignored columns matter.
    assert segmentation_loss(logits, target) == pytest.approx(float(segmentation_loss(logits, target, torch.ones_like(target))))
    assert float(segmentation_loss(other, target)) != pytest.approx(float(segmentation_loss(logits, target)))


def test_a_real_share_of_one_draws_every_sample_from_the_real_frames():
    from endostereo.train.instrument_augment import augmented_batch
    from endostereo.train.instruments import FrameSet

    synthetic = FrameSet(np.full((3, 48, 64, 3), 90, np.uint8), np.zeros((3, 48, 64), bool))
    # A real frame labelled nowhere (all of it ignored): its samples carry weight 0 everywhere.
    real = FrameSet(np.full((1, 48, 64, 3), 90, np.uint8), np.zeros((1, 48, 64), bool), np.ones((1, 48, 64), bool))
    rng = np.random.default_rng(0)
    x, y, w = augmented_batch(synthetic, np.arange(3), rng, (32, 24), real=real, real_share=1.0)
    assert x.shape == (3, 3, 24, 32) and y.shape == w.shape == (3, 1, 24, 32)
    assert float(w.max()) == 0.0
    x, y, w = augmented_batch(synthetic, np.arange(3), rng, (32, 24))
    assert float(w.min()) == 1.0
    # Instruments under an ignore region: no target there, and the rest of the frame still weighs.
    labelled = np.zeros((1, 48, 64), bool)
    labelled[:, :, :32] = True
    half = FrameSet(np.full((1, 48, 64, 3), 90, np.uint8), labelled, labelled.copy())
    x, y, w = augmented_batch(synthetic, np.arange(8), rng, (32, 24), real=half, real_share=1.0)
    assert float(y.max()) == 0.0 and float(w.min()) == 0.0 and float(w.max()) == 1.0


def _labelled_folder(tmp_path):
    import json

    frames = tmp_path / "frames"
    for name in ("a.png", "b.png", "c.png"):
        _write(frames / name, np.full((48, 64, 3), 120, np.uint8))
    left_half = [[0, 0], [31, 0], [31, 47], [0, 47]]
    top_right = [[32, 0], [63, 0], [63, 15], [32, 15]]
    labels = {"source": "test", "image_size": [64, 48], "about": "test",
              "frames": {name: {"instruments": [left_half], "ignore": [top_right]} for name in ("a.png", "b.png", "c.png")}}
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    return frames, tmp_path / "labels.json"


def test_real_training_frames_come_at_the_networks_width_with_their_labels(tmp_path):
    from endostereo.train.instruments import real_training_frames

    frames, labels = _labelled_folder(tmp_path)
    tuning = real_training_frames(frames, labels, "tuning")
    assert tuning.images.shape == (2, 240, 320, 3)  # a.png and c.png; 320 px wide, the frames' 4:3 kept
    # 5 x up: the labels' edges at x = 32 and y = 16 of the 64 x 48 frame land at 160 and 80.
    assert tuning.masks[:, :, :160].all() and not tuning.masks[:, :, 160:].any()
    assert tuning.ignore[:, :80, 160:].all() and not tuning.ignore[:, 80:].any() and not tuning.ignore[:, :, :160].any()
    assert len(real_training_frames(frames, labels, "all").images) == 3


def test_real_training_options_are_checked(tmp_path):
    from endostereo.train.instruments import SegmenterTraining

    frames, labels = _labelled_folder(tmp_path)
    with pytest.raises(InputError, match="--real-train .*not a folder"):
        SegmenterTraining(real_train=str(tmp_path / "none"))
    with pytest.raises(InputError, match="--real-train-split must be tuning or all"):
        SegmenterTraining(real_train=str(frames), real_train_split="half")
    with pytest.raises(InputError, match=r"--real-share must be in \(0, 1\]"):
        SegmenterTraining(real_train=str(frames), real_share=0.0)
    with pytest.raises(InputError, match="would choose the step on the frames --real-train trains on"):
        SegmenterTraining(real_train=str(frames), real_train_labels=str(labels), real_frames=str(frames),
                          real_labels=str(labels))
    SegmenterTraining(real_train=str(frames), real_train_labels=str(labels))  # the step chosen on synthetic frames
    SegmenterTraining(real_share=0.0)  # without --real-train the share means nothing


def test_training_with_real_frames_uses_their_tuning_half(tmp_path):
    from endostereo.train.instruments import FrameSet, SegmenterTraining, train_segmenter

    frames, labels = _labelled_folder(tmp_path)
    synthetic = FrameSet(np.full((2, 256, 320, 3), 90, np.uint8), np.zeros((2, 256, 320), bool))
    config = SegmenterTraining(crop=(160, 128), steps=2, batch_size=2, real_train=str(frames),
                               real_train_labels=str(labels), real_share=0.5)
    result = train_segmenter(tmp_path / "w.pt", config, frames=synthetic, val=synthetic, progress=False)
    assert result["real_training_frames"] == 2 and result["selected_on"] == "synthetic validation IoU"
    assert InstrumentSegmenter.load(tmp_path / "w.pt").describe()["trained"]["real_train"] == str(frames)


def test_a_masked_region_of_tissues_saturation_leaves_whole_and_a_grey_one_with_red_glints_stays():
    from endostereo.instruments.priors import drop_saturated_regions

    sat = np.zeros((12, 12), np.uint8)
    mask = np.zeros((12, 12), bool)
    # Two vertical stripes share every row, so a region's pixels are not contiguous in raster order.
    mask[:, 0:4] = True  # a grey shaft with a few red reflections: median 0
    sat[0:3, 0:4] = 200
    mask[:, 7:12] = True  # smooth pink tissue the network took: median 120
    sat[:, 7:12] = 120
    sat[0:2, 7:12] = 10
    kept = drop_saturated_regions(mask, sat, 76)
    assert kept[:, 0:4].all() and not kept[:, 7:12].any()
    assert np.array_equal(drop_saturated_regions(mask, sat, 121), mask)  # 120 < 121: tissue's median not reached
    assert np.array_equal(drop_saturated_regions(mask, sat, 256), mask)


def test_a_spot_of_tissues_saturation_leaves_the_shafts_mask_and_a_glint_stays():
    from dataclasses import replace

    from endostereo.instruments.priors import PriorParameters, apply_prior, default_parameters, drop_saturated_spots

    # A grey shaft from the left border and, joined to it, a strip of dark shadowed tissue the network
    # took for the shaft: one region, whose median is the shaft's, so the region rule keeps it whole.
    rgb = np.full((120, 160, 3), (200, 70, 60), np.uint8)
    rgb[40:70, 0:120] = (90, 92, 95)  # the shaft: saturation about 13
    rgb[70:85, 0:120] = (60, 22, 18)  # the dark strip: saturation 178, 1800 px (9.4 % of the frame)
    rgb[50:53, 60:63] = (220, 80, 70)  # a red glint on the shaft: 9 px (0.05 %)
    prob = np.zeros((120, 160), np.float32)
    prob[40:85, 0:120] = 0.9
    shaft = np.zeros((120, 160), bool)
    shaft[40:70, 0:120] = True
    mask = apply_prior("saturation+regions", prob, rgb, 0.5, PriorParameters())
    assert np.array_equal(mask, shaft)  # the strip leaves, the glint stays
    kept = apply_prior("saturation+regions", prob, rgb, 0.5, PriorParameters(tissue_spot_share=1.0))
    assert kept[70:85, 0:120].all() and np.array_equal(kept & ~shaft, np.pad(np.ones((15, 120), bool), ((70, 35), (0, 40))))
    # The share is of the frame's pixels: the glint's 9 px leave once spots of 9 / 19200 of the frame do.
    sat = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 1]
    assert not drop_saturated_spots(shaft, sat, 76, 9 / shaft.size)[50:53, 60:63].any()
    assert drop_saturated_spots(shaft, sat, 76, 10 / shaft.size)[50:53, 60:63].all()
    assert np.array_equal(drop_saturated_spots(shaft, sat, 256, 0.0), shaft)
    assert np.array_equal(apply_prior("none", prob, rgb, 0.5, PriorParameters()), prob > 0.5)  # no tissue rule
    # The colour prior's image part drops the strip too, and its colour model does not take it back; without
    # the rule the network's sure strip stays, as the colour model keeps what the network is sure of.
    colour = default_parameters("saturation+regions+colour")
    assert not apply_prior("saturation+regions+colour", prob, rgb, 0.5, colour)[70:85].any()
    assert apply_prior("saturation+regions+colour", prob, rgb, 0.5, replace(colour, tissue_spot_share=1.0))[70:85, 0:120].all()
    # Spots are 8-connected: a diagonal line of 20 saturated pixels is one spot of 20 px.
    line = np.zeros((40, 40), bool)
    line[np.arange(20), np.arange(20)] = True
    hot = np.where(line, np.uint8(200), np.uint8(0))
    assert not drop_saturated_spots(line, hot, 76, 20 / line.size).any()
    assert np.array_equal(drop_saturated_spots(line, hot, 76, 21 / line.size), line)


def _disc_frame(size=(96, 160), radius=60, tissue=(190, 70, 60)):
    """A laparoscope's view: a tissue-coloured disc wider than the frame is high, so the black of the
    field stop falls apart into a left and a right piece, each holding two corners, with a ramp of
    dim pixels (13 - 40) between the black (0 - 5, compression noise) and the tissue."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(yy - h / 2, xx - w / 2)
    rng = np.random.default_rng(0)
    image = np.where((r <= radius)[..., None], np.array(tissue, np.uint8), rng.integers(0, 6, (h, w, 3))).astype(np.uint8)
    ramp = (r > radius) & (r <= radius + 3)
    image[ramp] = rng.integers(13, 41, (int(ramp.sum()), 3))
    return image, r <= radius + 3  # the view: the disc and its ramp


def test_a_field_stop_is_the_black_joined_to_black_corners():
    from endostereo.instruments.view import field_stop

    image, view = _disc_frame()
    image[40:56, 50:70] = 8  # a black shaft in the view's middle is not the outside
    stop = field_stop(image)
    assert np.array_equal(stop.outside, ~view)
    assert not stop.edge[stop.outside].any() and stop.edge[0][view[0]].all()  # the frame's border is edge too
    ring = (stop.edge & view)[1:-1, 1:-1]  # and the band of the view along the outside
    assert ring.any() and not ring[40:56, 50:70].any()
    assert field_stop(np.full((20, 30, 3), (190, 70, 60), np.uint8)) is None  # no black corner
    corner = np.full((40, 60, 3), (190, 70, 60), np.uint8)
    corner[:12, :12] = 3  # a dark shaft or shadow in one corner is not a field stop
    assert field_stop(corner) is None
    for bad in (np.zeros((20, 30), np.uint8), np.zeros((20, 30, 3), np.float32)):
        with pytest.raises(ValueError, match="H x W x 3 uint8"):
            field_stop(bad)


def test_a_shaft_from_the_edge_of_the_field_stop_is_kept_and_the_outside_never_masked(monkeypatch):
    from endostereo.instruments.priors import PriorParameters, apply_prior
    from endostereo.instruments.view import field_stop

    image, view = _disc_frame()
    h, w = view.shape
    first = int(np.argmax(view[48]))  # where the ramp begins on the middle row
    shaft = np.zeros((h, w), bool)
    shaft[44:52, first:first + 30] = True
    shaft &= view  # enters through the disc's left edge
    floating = np.zeros((h, w), bool)
    floating[20:26, 55:70] = True  # a grey patch inside the view, touching no edge
    image[shaft | floating] = 90
    prob = np.where(shaft | floating, 0.95, 0.0).astype(np.float32)
    missed = shaft.copy()
    missed[:, first + 6:] = False  # the network misses the shaft's first pixels inside the disc
    prob[missed] = 0.0
    prob[44:52, :first] = 0.95  # the network's shaft spills into the black beyond the disc
    prob[:, :2] = 0.95  # and it calls a strip of the black frame instrument
    for prior in ("none", "saturation+regions"):
        seg = InstrumentSegmenter(InstrumentNet(), prior=prior)
        monkeypatch.setattr(seg, "probability", lambda _: prob)
        mask = seg.segment(image)
        # The regions prior joins the missed grey pixels, so the shaft reaches the disc's edge and
        # stays; without it the rest of the shaft touches no edge and the border rule drops it.
        assert bool(mask[shaft].all()) is (prior == "saturation+regions") and not mask[floating].any(), prior
        assert mask[shaft].any() is np.bool_(prior == "saturation+regions"), prior
        assert not mask[~view].any(), prior  # black beyond the field stop is neither tissue nor instrument
        # The prior alone, before the border rule, never masks the outside either.
        alone = apply_prior(prior, prob, image, 0.5, PriorParameters(), stop=field_stop(image))
        assert not alone[~view].any(), prior
        # Only the regions prior restores those: a grey region from the disc's edge that the mask touches.
        assert alone[shaft & ~missed].all() and bool(alone[missed].all()) is (prior == "saturation+regions"), prior
    # With the frame's border alone the shaft, which never reaches it, is dropped; the black strip stays.
    unspilt = prob.copy()
    unspilt[44:52, 2:first] = 0.0
    seg = InstrumentSegmenter(InstrumentNet(), prior="none", field_stop=False)
    monkeypatch.setattr(seg, "probability", lambda _: unspilt)
    mask = seg.segment(image)
    assert not mask[shaft].any() and mask[:, :2].all() and seg.describe()["field_stop"] is False
