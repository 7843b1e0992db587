"""The flying shapes' photo textures: scikit-image's photographs, never the evaluation pair."""
from importlib import metadata

import cv2
import numpy as np
import pytest

import endostereo.synth.photos as photos
from endostereo.errors import InputError
from endostereo.synth.photos import EXCLUDED_PHOTOS, PHOTO_FILES, load_photos, photo_texture


def test_every_listed_photo_loads_as_rgb_in_the_unit_range():
    loaded = load_photos()
    assert len(loaded) == len(PHOTO_FILES) >= 15
    for image in loaded:
        assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.float32
        assert min(image.shape[:2]) >= 150
        assert 0.0 <= image.min() and image.max() <= 1.0 and image.std() > 0.03


def _thumbnail(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(np.ascontiguousarray(image, np.float32), cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (48, 32), interpolation=cv2.INTER_AREA)


def test_the_middlebury_motorcycle_pair_is_never_a_texture():
    folder = metadata.distribution("scikit-image").locate_file("skimage/data")
    assert not set(EXCLUDED_PHOTOS) & set(PHOTO_FILES)
    thumbnails = [_thumbnail(image) for image in load_photos()]
    for name in ("motorcycle_left.png", "motorcycle_right.png"):
        evaluation = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        assert evaluation is not None, f"{name} is where the exclusion expects it"
        evaluation = _thumbnail(cv2.cvtColor(evaluation, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)
        # Content, not names or sizes: no photo looks like the pair, even resized. The pair's
        # thumbnails differ from every photo's by 0.17 on average, the two closest photos' by 0.057;
        # a photo and a resized copy of it by less than 0.01.
        assert min(np.abs(t - evaluation).mean() for t in thumbnails) > 0.05
        assert np.abs(_thumbnail(cv2.resize(load_photos()[0], (741, 500))) - thumbnails[0]).mean() < 0.01


def test_a_changed_photo_file_is_reported(monkeypatch):
    changed = dict(PHOTO_FILES, **{"coffee.png": "0" * 16})
    monkeypatch.setattr(photos, "PHOTO_FILES", changed)
    photos.load_photos.cache_clear()
    try:
        with pytest.warns(UserWarning, match=r"coffee\.png differs from the file"):
            assert len(photos.load_photos()) == len(changed)
    finally:
        photos.load_photos.cache_clear()


def test_a_texture_is_a_view_of_a_photo_at_the_drawn_scale(monkeypatch):
    # A "photo" whose red and green channels are its own x and y coordinates / 1000: the texture's
    # gradient then measures photo pixels per texture pixel, whatever the rotation.
    y, x = np.mgrid[0:600, 0:600].astype(np.float32)
    ramp = np.stack([x / 1000, y / 1000, np.full_like(x, 0.5)], axis=-1)
    monkeypatch.setattr(photos, "load_photos", lambda: (ramp,))
    for scale in (0.5, 2.0):
        monkeypatch.setattr(photos, "SCALE_RANGE", (scale, scale))
        for seed in range(4):
            tex = photo_texture(np.random.default_rng(seed), 96, 128)
            gy, gx = np.gradient(tex, axis=(0, 1))
            magnitude = np.sqrt((gx**2 + gy**2).sum(axis=2))[8:-8, 8:-8] * 1000
            # Channel gains in [0.6, 1] give sqrt(g_r^2 + g_g^2) in [0.85, 1.42]; the mirrored
            # borders keep the magnitude, so the median is the scale.
            assert 0.8 * scale < np.median(magnitude) < 1.45 * scale


def test_textures_are_deterministic_per_generator_and_vary_between_draws():
    a = photo_texture(np.random.default_rng(3), 64, 80)
    b = photo_texture(np.random.default_rng(3), 64, 80)
    c = photo_texture(np.random.default_rng(4), 64, 80)
    assert a.shape == (64, 80, 3) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.0 <= a.min() and a.max() <= 1.0


def test_a_missing_scikit_image_names_the_install(monkeypatch):
    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(photos.metadata, "distribution", missing)
    photos.load_photos.cache_clear()
    try:
        with pytest.raises(InputError, match="pip install scikit-image"):
            photos.load_photos()
    finally:
        photos.load_photos.cache_clear()
