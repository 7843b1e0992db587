"""Natural-photo textures for the flying shapes: the photographs that ship inside scikit-image.

Procedural textures (noise, gratings, dead leaves) lack what natural scenes have: objects' own
structure, text, fur, gravel, repeated patterns, smooth gradients beside fine detail. The
evaluation scenes (Middlebury, FlyingThings3D, whose objects carry Flickr photos) have exactly
that. scikit-image's wheel carries about thirty public-domain or freely licensed images
(``skimage/data``); 17 of its photographs are read from the installed distribution with OpenCV,
so the package itself is never imported.

``motorcycle_left.png`` / ``motorcycle_right.png`` in that folder are the Middlebury 2014
Motorcycle pair, one of the evaluation samples: they are never used (:data:`EXCLUDED_PHOTOS`).
"""
from __future__ import annotations

import functools
import hashlib
import warnings
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError

#: The photographs used, under ``skimage/data`` of the scikit-image distribution, with the first
#: 16 hex digits of each file's SHA-256 (as in scikit-image 0.26): the training data is a function
#: of these files, so a changed file is reported (a warning: the run still works, but does not
#: repeat one made with the original files). The order is part of the data too.
PHOTO_FILES = {
    "astronaut.png": "88431cd9653ccd53", "brick.png": "7966caf324f6ba84", "camera.png": "b0793d2adda0fa6a",
    "cell.png": "8d23a7fb81f7cc87", "chelsea.png": "596aa1e7cb875eb7", "clock_motion.png": "f029226b28b642e8",
    "coffee.png": "cc02f8ca188b167c", "coins.png": "f8d773fc9cfa6f4d", "grass.png": "b6b6022426b38936",
    "gravel.png": "c48615b451bf1e60", "hubble_deep_field.jpg": "3a19c5dd8a927a93", "ihc.png": "f8dd1aa387ddd1f4",
    "moon.png": "78739619d11f7eb9", "page.png": "341a6f0a61557662", "retina.jpg": "38a07f36f27f095e",
    "rocket.jpg": "c2dd0de7c538df8d", "text.png": "bd84aa3a6e3c9887",
}
#: Files of that folder that must never be added to :data:`PHOTO_FILES` (an allow-list): an
#: evaluation sample.
EXCLUDED_PHOTOS = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")

#: Range of photo pixels per texture pixel (log-uniform): from a zoomed-in crop to a reduced view.
SCALE_RANGE = (0.35, 2.5)


@functools.lru_cache(maxsize=1)
def load_photos() -> tuple[np.ndarray, ...]:
    """The photographs of :data:`PHOTO_FILES`, each H x W x 3 float32 RGB in [0, 1].

    Raises:
        InputError: scikit-image is not installed, or one of its photos cannot be read.
    """
    try:
        dist = metadata.distribution("scikit-image")
    except metadata.PackageNotFoundError:
        raise InputError("the flying shapes' photo textures come from scikit-image's sample photos, "
                         "which are not installed: pip install scikit-image (or pip install 'endostereo[train]')") from None
    photos = []
    for name, digest in PHOTO_FILES.items():
        path = Path(dist.locate_file(f"skimage/data/{name}"))
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(f"{path}: cannot read this photo of scikit-image {dist.version} ({exc.strerror}); "
                             "reinstall it: pip install --force-reinstall scikit-image") from None
        if hashlib.sha256(data).hexdigest()[:16] != digest:
            warnings.warn(f"{path} differs from the file endostereo's training data was made with "
                          f"(scikit-image {dist.version}); runs will not repeat earlier ones exactly", stacklevel=2)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{path}: not a readable image; reinstall scikit-image: pip install --force-reinstall scikit-image")
        photo = cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        photo.flags.writeable = False  # shared by every texture of the process
        photos.append(photo)
    return tuple(photos)


def photo_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random view of a random photograph, H x W x 3 float32 in [0, 1].

    The photo is scaled (:data:`SCALE_RANGE`), rotated by any angle, maybe mirrored, and mirrored
    at its borders where the view runs past them; its colours are remixed (channels maybe
    permuted, each scaled by its own gain, which also tints grey photos) so that no texture is the
    photo's own colours every time.
    """
    photos = load_photos()
    photo = photos[int(rng.integers(len(photos)))]
    ph, pw = photo.shape[:2]
    scale = float(np.exp(rng.uniform(*np.log(SCALE_RANGE))))
    angle = float(rng.uniform(0.0, 2.0 * np.pi))
    flip = -1.0 if rng.random() < 0.5 else 1.0
    # Texture pixel (x, y) -> photo pixel: rotate and scale about the view's centre, which lands
    # on a random point of the photo.
    cos, sin = scale * np.cos(angle), scale * np.sin(angle)
    centre = np.array([rng.uniform(0, pw), rng.uniform(0, ph)])
    m = np.array([[flip * cos, -sin, 0.0], [flip * sin, cos, 0.0]])
    m[:, 2] = centre - m[:, :2] @ np.array([w / 2.0, h / 2.0])
    tex = cv2.warpAffine(photo, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT_101)
    gains = rng.uniform(0.6, 1.0, 3).astype(np.float32)
    if rng.random() < 0.5:
        tex = tex[..., rng.permutation(3)]
    return np.clip(tex * gains, 0.0, 1.0)
