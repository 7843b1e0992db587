"""Laparoscopic instruments: a shaft through a trocar (fulcrum), a metal clevis and two jaws.

An instrument moves as in laparoscopy: its shaft always passes through the fixed fulcrum (the
trocar in the abdominal wall, outside the view), its tip enters the view along the shaft, then
hovers around a target near the tissue while the jaws open and close.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endostereo.synth.materials import METAL, SHAFT
from endostereo.synth.meshes import Mesh, cylinder, hexahedron


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Instrument:
    """One grasper. Positions in the world frame (mm), times in s.

    Attributes:
        fulcrum_mm: (3,) trocar point the shaft passes through.
        target_mm: (3,) where the jaw hinge settles once inserted.
        enter_start_s, enter_duration_s: when the insertion starts and how long it takes.
        retract_mm: how far behind the target (along the shaft) the hinge starts.
        wobble_mm, wobble_hz, wobble_phase: (2,) sideways hand tremor/motion of the hinge.
        radius_mm: shaft radius.
        jaw_length_mm: length of the jaws from the hinge.
        open_max_rad, open_hz, open_phase: jaw opening angle over time.
        roll_rad: rotation of the jaws about the shaft.
    """

    fulcrum_mm: np.ndarray
    target_mm: np.ndarray
    enter_start_s: float
    enter_duration_s: float
    retract_mm: float
    wobble_mm: np.ndarray
    wobble_hz: np.ndarray
    wobble_phase: np.ndarray
    radius_mm: float
    jaw_length_mm: float
    open_max_rad: float
    open_hz: float
    open_phase: float
    roll_rad: float

    def hinge_at(self, time_s: float) -> np.ndarray:
        """(3,) jaw hinge position at ``time_s``."""
        back = _unit(self.fulcrum_mm - self.target_mm)
        inserted = _smoothstep((time_s - self.enter_start_s) / self.enter_duration_s)
        side1 = _unit(np.cross(back, [0.0, 1.0, 0.0]))
        side2 = np.cross(back, side1)
        wobble = self.wobble_mm * np.sin(2 * np.pi * self.wobble_hz * time_s + self.wobble_phase)
        return self.target_mm + (1.0 - inserted) * self.retract_mm * back + wobble[0] * side1 + wobble[1] * side2

    def opening_at(self, time_s: float) -> float:
        """Jaw opening angle (rad, both jaws together) at ``time_s``."""
        return 0.5 * self.open_max_rad * (1.0 + np.sin(2 * np.pi * self.open_hz * time_s + self.open_phase))

    def frame_at(self, hinge: np.ndarray, roll_rad: float | None = None) -> np.ndarray:
        """3 x 3 local -> world rotation of the tool with its hinge at ``hinge`` (local +z points
        back along the shaft to the trocar); ``roll_rad`` None: the tool's own roll."""
        back = _unit(self.fulcrum_mm - hinge)
        e1 = _unit(np.cross(back, [0.0, 1.0, 0.0]))
        e2 = np.cross(back, e1)
        roll = self.roll_rad if roll_rad is None else roll_rad
        c, s = np.cos(roll), np.sin(roll)
        return np.stack([c * e1 + s * e2, -s * e1 + c * e2, back], 1)

    def _jaw_corners(self, sign: float) -> np.ndarray:
        """8 x 3 local corners of one closed jaw (x fastest, then y, then z, as hexahedron wants);
        it turns about the local x axis by ``sign * opening / 2``."""
        # Local +z points back along the shaft, so the jaws reach towards -z; each jaw is a
        # tapered block hinged at the origin, turned by half the opening angle.
        r = self.radius_mm
        half_w, thick, length = 0.75 * r, 0.55 * r, self.jaw_length_mm
        corners = []
        for z in (0.0, -length):
            taper = 1.0 if z == 0.0 else 0.45
            for y in (0.0, sign * thick * (1.0 if z == 0.0 else 0.6)):
                corners += [[-half_w * taper, y, z], [half_w * taper, y, z]]
        return np.asarray(corners)

    def mesh(self, time_s: float) -> Mesh:
        """The instrument at ``time_s`` in the world frame."""
        return self.mesh_at(self.hinge_at(time_s), self.opening_at(time_s))

    def mesh_at(self, hinge: np.ndarray, opening: float, roll_rad: float | None = None) -> Mesh:
        """The instrument with its jaw hinge at ``hinge`` (3,), jaws ``opening`` rad apart."""
        frame = self.frame_at(hinge, roll_rad)
        r = self.radius_mm
        clevis_mm = 1.2 * r
        shaft_mm = float(np.linalg.norm(self.fulcrum_mm - hinge)) + 60.0  # on past the trocar
        parts = [
            cylinder(r, shaft_mm, SHAFT).transformed(np.eye(3), [0.0, 0.0, clevis_mm]),
            cylinder(0.8 * r, clevis_mm, METAL),
        ]
        for sign in (1.0, -1.0):
            jaw = hexahedron(self._jaw_corners(sign), METAL)
            parts.append(jaw.transformed(_rot_x(sign * 0.5 * opening), np.zeros(3)))
        return Mesh.concatenate(parts).transformed(frame, hinge)

    def contact_points(self, time_s: float) -> np.ndarray:
        """Points on the instrument's front (jaws, clevis, first 30 mm of shaft) at ``time_s``."""
        return self.contact_points_at(self.hinge_at(time_s), self.opening_at(time_s))

    def contact_points_at(self, hinge: np.ndarray, opening: float, roll_rad: float | None = None) -> np.ndarray:
        """K x 3 points (world, mm) filling the jaws (about 1 mm apart) and circling the clevis and
        the front of the shaft, with the hinge at ``hinge``: where the tool can touch the tissue."""
        n_len = int(np.ceil(self.jaw_length_mm)) + 1
        a, b, c = np.meshgrid(np.linspace(0, 1, 3), np.linspace(0, 1, 3), np.linspace(0, 1, n_len), indexing="ij")
        a, b, c = a.ravel()[:, None], b.ravel()[:, None], c.ravel()[:, None]
        points = []
        for sign in (1.0, -1.0):
            k = self._jaw_corners(sign) @ _rot_x(sign * 0.5 * opening).T
            # Trilinear blend of the corners (x fastest, then y, then z).
            bottom = (1 - b) * ((1 - a) * k[0] + a * k[1]) + b * ((1 - a) * k[2] + a * k[3])
            top = (1 - b) * ((1 - a) * k[4] + a * k[5]) + b * ((1 - a) * k[6] + a * k[7])
            points.append((1 - c) * bottom + c * top)
        r = self.radius_mm
        phi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        for z in np.arange(0.0, 1.2 * r + 30.0, 1.5):
            radius = 0.8 * r if z < 1.2 * r else r
            points.append(np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(12, z)], 1))
        return np.concatenate(points) @ self.frame_at(hinge, roll_rad).T + hinge


def _distance_to_segment(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    s = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(a + s * (b - a) - point))


def sample_instrument(rng: np.random.Generator, target_mm: np.ndarray, scene_depth_mm: float,
                      inserted: bool) -> Instrument:
    """An instrument whose hinge settles at ``target_mm``, its trocar off to one side of the view.

    ``inserted``: in place at time 0; otherwise it enters within the first second (taking 0.5-1.5 s).
    The trocar is placed so that the shaft passes at least 15 mm (and 0.35 x the scene depth) from
    the camera.
    """
    target_mm = np.asarray(target_mm, float)
    for _ in range(50):
        angle = rng.uniform(0, 2 * np.pi)
        lateral = rng.uniform(1.2, 2.0) * scene_depth_mm
        fulcrum = np.array([lateral * np.cos(angle), lateral * np.sin(angle), rng.uniform(0.0, 0.5) * scene_depth_mm])
        if _distance_to_segment(np.zeros(3), target_mm, fulcrum) > max(15.0, 0.35 * scene_depth_mm):
            break
    return Instrument(
        fulcrum_mm=fulcrum, target_mm=target_mm,
        enter_start_s=-10.0 if inserted else float(rng.uniform(0.0, 1.0)),
        enter_duration_s=float(rng.uniform(0.5, 1.5)), retract_mm=float(rng.uniform(0.6, 1.0) * scene_depth_mm),
        wobble_mm=rng.uniform(1.0, 5.0, 2), wobble_hz=rng.uniform(0.1, 0.5, 2), wobble_phase=rng.uniform(0, 2 * np.pi, 2),
        radius_mm=float(rng.uniform(2.4, 4.0)), jaw_length_mm=float(rng.uniform(8.0, 16.0)),
        open_max_rad=float(rng.uniform(0.3, 0.9)), open_hz=float(rng.uniform(0.2, 0.8)),
        open_phase=float(rng.uniform(0, 2 * np.pi)), roll_rad=float(rng.uniform(0, 2 * np.pi)),
    )
