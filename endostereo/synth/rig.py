"""The synthetic stereo endoscope: calibration, rectification, light and per-camera photometry,
and the ray bundles of its four views (raw left/right through the lens distortion, rectified
left/right).

Every ray bundle is expressed in the raw left camera frame (calibration camera 1, mm) and its
directions are scaled so that their z component is 1 in the view's own camera frame: the ray
parameter of a hit is then exactly that view's depth (distance along its optical axis, mm).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import DEFAULT_ALPHA, Rectification

#: cv2.undistortPoints iterates until the reprojection error is below 1e-9 px (the default
#: 5 iterations leave visible errors in the corners with strong distortion).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)


@dataclass(frozen=True)
class View:
    """Rays of one view, one per pixel (pixel centres at integer coordinates, OpenCV convention).

    Attributes:
        name: "raw_left", "raw_right", "rect_left" or "rect_right".
        camera: 0 for the left camera, 1 for the right one (whose sensor the pixels come from).
        origin_mm: (3,) optical centre in the raw left camera frame.
        dirs: H x W x 3 float32 ray directions in the raw left camera frame; z = 1 in this view's
            camera frame, so a hit at ray parameter t has depth t mm.
        vignetting: H x W float32 lens fall-off of the camera's sensor at each pixel (1 = none).
    """

    name: str
    camera: int
    origin_mm: np.ndarray
    dirs: np.ndarray
    vignetting: np.ndarray


@dataclass(frozen=True)
class StereoRig:
    """A stereo endoscope.

    Attributes:
        calib: its calibration (exact: the images are rendered with these very parameters).
        rect: ``Rectification.from_calibration(calib)`` with the default alpha, what
            ``endostereo rectify`` uses; the ground truth is for these rectified views.
        light_mm: (3,) the light's position at the tip, raw left camera frame.
        spot_exponent: the light's angular fall-off ``cos(angle) ** spot_exponent``.
        gain_rgb: 2 x 3 per-camera, per-channel gain (white balance and sensitivity).
        vignetting_strength: (2,) lens fall-off per camera: 0 none, 1 ``cos^4`` plus the field stop.
    """

    calib: StereoCalibration
    rect: Rectification
    light_mm: np.ndarray
    spot_exponent: float
    gain_rgb: np.ndarray
    vignetting_strength: np.ndarray

    @property
    def right_centre_mm(self) -> np.ndarray:
        """(3,) right camera centre in the raw left camera frame: ``-R^T T``."""
        return -self.calib.R.T @ self.calib.T

    @cached_property
    def views(self) -> dict[str, View]:
        """The four views' ray bundles (raw_left, raw_right, rect_left, rect_right), built once."""
        c = self.calib
        w, h = c.image_size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
        centre_r = self.right_centre_mm
        axis = {0: np.array([0.0, 0.0, 1.0]), 1: c.R.T @ np.array([0.0, 0.0, 1.0])}
        out: dict[str, View] = {}
        for camera, (K, D, R_cam) in enumerate(((c.K1, c.D1, np.eye(3)), (c.K2, c.D2, c.R))):
            side = ("left", "right")[camera]
            origin = np.zeros(3) if camera == 0 else centre_r
            # Raw view: undistorted normalised coordinates (x, y, 1) in the camera, to camera 1.
            xy = cv2.undistortPoints(pixels, K, D, criteria=_UNDISTORT_CRITERIA).reshape(h, w, 2)
            raw_cam = np.concatenate([xy, np.ones((h, w, 1))], -1)
            raw_dirs = np.einsum("hwi,ij->hwj", raw_cam, R_cam)  # rows: R_cam^T d
            out[f"raw_{side}"] = View(f"raw_{side}", camera, origin, raw_dirs.astype(np.float32),
                                      self._vignetting(raw_dirs, axis[camera], u, v, camera))
            # Rectified view: K_rect^-1 [u v 1] in the rectified camera, rotated back to camera 1.
            R_rect, P = (self.rect.R1, self.rect.P1) if camera == 0 else (self.rect.R2, self.rect.P2)
            rect_cam = np.einsum("hwi,ji->hwj", np.stack([u, v, np.ones_like(u)], -1), np.linalg.inv(P[:3, :3]))
            rect_dirs = np.einsum("hwi,ij->hwj", rect_cam, R_rect @ R_cam)  # rows: R_cam^T R_rect^T d
            sensor_x, sensor_y = cv2.initUndistortRectifyMap(K, D, R_rect, P, (w, h), cv2.CV_32FC1)
            out[f"rect_{side}"] = View(f"rect_{side}", camera, origin, rect_dirs.astype(np.float32),
                                       self._vignetting(rect_dirs, axis[camera], sensor_x, sensor_y, camera))
        return out

    def _vignetting(self, dirs: np.ndarray, axis: np.ndarray, sensor_x: np.ndarray,
                    sensor_y: np.ndarray, camera: int) -> np.ndarray:
        """Natural ``cos^4`` fall-off of the ray angle times the field stop's darkening of the
        sensor's corners; a function of the physical ray and sensor position only, so the raw and
        the rectified views of the same camera agree."""
        cos = np.einsum("hwi,i->hw", dirs, axis) / np.linalg.norm(dirs, axis=-1)
        w, h = self.calib.image_size
        K = self.calib.K1 if camera == 0 else self.calib.K2
        r = np.hypot((sensor_x - K[0, 2]) / (w / 2), (sensor_y - K[1, 2]) / (h / 2)) / np.sqrt(2.0)
        stop = 1.0 - 0.35 * np.clip((r - 0.6) / 0.5, 0.0, 1.0) ** 2
        s = float(self.vignetting_strength[camera])
        return (cos ** (4.0 * s) * stop ** s).astype(np.float32)


def _rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation by small angles (radians) about x, y, z: Rz @ Ry @ Rx."""
    return cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0] @ cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0] \
        @ cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0]


@dataclass(frozen=True)
class RigRanges:
    """Ranges :func:`sample_rig` draws from (uniform; pairs are (low, high)).

    The defaults are the training family's rig; :data:`endostereo.synth.heldout_scene.HELDOUT_RIG`
    is the held-out family's.

    Attributes:
        focal_scale, focal_jitter: focal length ``focal_scale * width * U(focal_jitter)``, px.
        focal_match: right / left focal ratio per camera; aspect: fy / fx.
        principal_frac: principal points within this fraction of the size from the centre.
        k1, k2, k_jitter, tangential: barrel distortion (shared k1, k2, jittered per camera) and
            the tangential terms' bound.
        baseline_mm, vergence_deg, assembly_deg: lens spacing, toe-in, assembly error bound.
        light_offset_mm, spot_exponent: the light's distance from the lenses' midpoint, fall-off.
        gain, white_balance, vignetting: per-camera gain, per-channel balance, fall-off strength.
        monotonic_distortion: shrink k1 until the distortion is invertible over the whole sensor
            (needed for strong distortion with short focal lengths).
    """

    focal_scale: float = 0.8
    focal_jitter: tuple[float, float] = (0.9, 1.1)
    focal_match: tuple[float, float] = (0.99, 1.01)
    aspect: tuple[float, float] = (0.998, 1.002)
    principal_frac: float = 0.02
    k1: tuple[float, float] = (-0.22, -0.04)
    k2: tuple[float, float] = (0.0, 0.08)
    k_jitter: tuple[float, float] = (0.9, 1.1)
    tangential: float = 4e-4
    baseline_mm: tuple[float, float] = (4.0, 6.0)
    vergence_deg: tuple[float, float] = (0.3, 2.5)
    assembly_deg: float = 0.3
    light_offset_mm: tuple[float, float] = (1.5, 3.0)
    spot_exponent: tuple[float, float] = (1.5, 3.0)
    gain: tuple[float, float] = (0.92, 1.08)
    white_balance: tuple[float, float] = (0.97, 1.03)
    vignetting: tuple[float, float] = (0.3, 0.8)
    monotonic_distortion: bool = False


def _invertible_k1(k1: float, k2: float, corner: float) -> float:
    """``k1`` shrunk (by 0.8 per step) until ``r (1 + k1 r^2 + k2 r^4)`` rises monotonically until
    past ``corner`` (the largest distorted radius on the sensor, normalised): then every pixel has
    one undistorted ray."""
    r = np.linspace(0.0, 3.0, 3001)
    while True:
        r_d = r * (1.0 + k1 * r ** 2 + k2 * r ** 4)
        rising = np.concatenate([[True], np.diff(r_d) > 0])
        first_fall = np.argmin(rising) if not rising.all() else len(r) - 1
        if r_d[first_fall] > corner or k1 > -1e-3:
            return k1
        k1 *= 0.8


def sample_rig(rng: np.random.Generator, image_size: tuple[int, int], ranges: RigRanges = RigRanges()) -> StereoRig:
    """Draw a stereo endoscope for ``image_size`` (width, height) px.

    Default ranges (:class:`RigRanges`): baseline 4-6 mm; focal length 0.72-0.88 x width (the two
    cameras within 1 %); principal points within 2 % of the centre; barrel distortion k1 in
    [-0.22, -0.04] with small k2 and tangential terms; toe-in vergence 0.3-2.5 deg plus up to
    0.3 deg of assembly error about each axis; light 1.5-3 mm off the midpoint of the lenses;
    per-camera gain 0.92-1.08 with per-channel white balance within 3 %; vignetting strength 0.3-0.8.
    """
    g = ranges
    w, h = (int(v) for v in image_size)
    f = g.focal_scale * w * rng.uniform(*g.focal_jitter)

    def camera_matrix() -> np.ndarray:
        fx = f * rng.uniform(*g.focal_match)
        return np.array([[fx, 0.0, w / 2 + rng.uniform(-g.principal_frac, g.principal_frac) * w],
                         [0.0, fx * rng.uniform(*g.aspect), h / 2 + rng.uniform(-g.principal_frac, g.principal_frac) * h],
                         [0.0, 0.0, 1.0]])

    k1 = rng.uniform(*g.k1)
    k2 = rng.uniform(*g.k2)
    if g.monotonic_distortion:
        # Corner radius with margins for the principal point, jitter and the shorter focal length.
        corner = 1.15 * np.hypot(w, h) / 2 / (f * 0.98) * (1 + 2 * g.principal_frac)
        k1 = _invertible_k1(k1 * g.k_jitter[1], k2 * g.k_jitter[0], corner) / g.k_jitter[1]

    def distortion() -> np.ndarray:
        return np.array([k1 * rng.uniform(*g.k_jitter), k2 * rng.uniform(*g.k_jitter),
                         rng.uniform(-g.tangential, g.tangential), rng.uniform(-g.tangential, g.tangential), 0.0])

    baseline_mm = rng.uniform(*g.baseline_mm)
    vergence = np.deg2rad(rng.uniform(*g.vergence_deg))
    error = np.deg2rad(rng.uniform(-g.assembly_deg, g.assembly_deg, 3))
    # Toe-in: the right camera's optical axis, in camera 1, leans towards the left camera.
    # R maps camera-1 to camera-2 coordinates, so R = (world_from_cam2)^T.
    R = (_rotation_xyz(0.0, -vergence, 0.0) @ _rotation_xyz(*error)).T
    centre_r = np.array([baseline_mm, rng.uniform(-0.03, 0.03) * baseline_mm, rng.uniform(-0.03, 0.03) * baseline_mm])
    T = -R @ centre_r
    calib = StereoCalibration(
        image_size=(w, h), K1=camera_matrix(), D1=distortion(), K2=camera_matrix(), D2=distortion(),
        R=R, T=T, distortion_model="opencv", units="mm",
        metadata={"source": "endostereo synth"},
    )
    angle = rng.uniform(0, 2 * np.pi)
    offset = rng.uniform(*g.light_offset_mm)
    light = np.array([centre_r[0] / 2 + offset * np.cos(angle) * 0.5, offset * np.sin(angle), 0.0])
    gain = rng.uniform(*g.gain, (2, 1)) * rng.uniform(*g.white_balance, (2, 3))
    return StereoRig(
        calib=calib, rect=Rectification.from_calibration(calib, DEFAULT_ALPHA), light_mm=light,
        spot_exponent=float(rng.uniform(*g.spot_exponent)), gain_rgb=gain,
        vignetting_strength=rng.uniform(*g.vignetting, 2),
    )
