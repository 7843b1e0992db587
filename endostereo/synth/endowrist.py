"""EndoWrist-like robotic instruments: a printed shaft, a wrist that bends, two (fenestrated) jaws.

The tool moves as :class:`~endostereo.synth.instruments.Instrument` does (its shaft through the
trocar, the same hover and work cycles) and keeps its local frame: origin at the jaw hinge of the
straight tool, +z back along the shaft to the trocar, jaws opening in +-y. What differs is the
look of real robotic tools:

* the shaft is black matte plastic, charcoal or grey plastic or brushed metal, with printed bands
  and rows of short marks (text seen from afar);
* a wrist joint ``wrist_mm`` behind the hinge bends the distal part (wrist link, clevis, jaws) by
  up to about 60 deg, so the jaws no longer point along the shaft;
* some tools have a cream insulation sleeve over the shaft's end and the wrist;
* jaws and wrist are polished metal (sharp highlights), often fenestrated (two rails and a tip);
* blood smears on jaws, wrist or sleeve.

All sizes in mm, angles in rad.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from endostereo.synth.instruments import Instrument, sample_instrument
from endostereo.synth.materials import (BLOOD, BRUSHED, PLASTIC_DARK, PLASTIC_GREY, POLISHED, PRINT, SLEEVE)
from endostereo.synth.meshes import Mesh, cylinder, hexahedron, uv_sphere

#: How a scene's instruments look: "grasper" (the original clevis-and-jaws tools), "endowrist"
#: (this module's) or "mixed" (each tool either, endowrist with probability :data:`MIXED_ENDOWRIST`).
INSTRUMENT_STYLES: tuple[str, ...] = ("grasper", "endowrist", "mixed")
MIXED_ENDOWRIST = 0.7
SHAFT_MATERIALS = (PLASTIC_DARK, PLASTIC_GREY, BRUSHED)
#: Printed marks and smears stand this far off the surface they lie on, mm (above float error of
#: the cast, far below a pixel's footprint).
_LIFT_MM = 0.04


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """3 x 3 rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _rot_x(angle: float) -> np.ndarray:
    return _rotation(np.array([1.0, 0.0, 0.0]), angle)


def _patch_corners(radius_mm: float, z0_mm: float, length_mm: float, angle: float, width_mm: float) -> np.ndarray:
    """8 x 3 corners (hexahedron order) of a thin patch lying on a cylinder of ``radius_mm`` about
    the local z axis, centred at ``angle`` and spanning z0 .. z0 + length."""
    u = np.array([np.cos(angle), np.sin(angle), 0.0])
    t = np.array([-np.sin(angle), np.cos(angle), 0.0])
    corners = []
    for z in (z0_mm, z0_mm + length_mm):
        for side in (-0.5, 0.5):
            for lift in (0.0, _LIFT_MM):
                corners.append((radius_mm + lift) * u + side * width_mm * t + [0.0, 0.0, z])
    return np.asarray(corners)


def _trilinear(corners: np.ndarray, n: tuple[int, int, int]) -> np.ndarray:
    """Points filling a hexahedron (8 x 3 corners, x fastest) on an n[0] x n[1] x n[2] grid."""
    a, b, c = np.meshgrid(*(np.linspace(0, 1, k) for k in n), indexing="ij")
    a, b, c = a.ravel()[:, None], b.ravel()[:, None], c.ravel()[:, None]
    k = corners
    bottom = (1 - b) * ((1 - a) * k[0] + a * k[1]) + b * ((1 - a) * k[2] + a * k[3])
    top = (1 - b) * ((1 - a) * k[4] + a * k[5]) + b * ((1 - a) * k[6] + a * k[7])
    return (1 - c) * bottom + c * top


@dataclass(frozen=True)
class EndoWrist(Instrument):
    """An articulated robotic tool; the fields of :class:`Instrument` plus its look.

    Attributes:
        wrist_mm: distance from the wrist joint back along the shaft to the jaw hinge (straight).
        bend_rad: how far the wrist bends the distal part.
        bend_dir_rad: direction of the bend about the shaft (0: towards local +x).
        sleeve_mm: length of the cream sleeve over the shaft's end (0: none; then the wrist link is
            polished metal, else it is sleeved too).
        shaft_material: one of :data:`SHAFT_MATERIALS`.
        fenestrated: jaws made of two rails and a tip with an opening between them.
        bands_mm: K x 2 printed rings on the shaft, (start, length), z measured from the wrist joint.
        marks_mm: K x 4 printed marks (z start, angle, length, width) on the shaft.
        smears_mm: K x 4 blood smears (z start from the joint, angle, length, width) on sleeve or shaft.
        bloody_jaw: the first jaw's tip is covered in blood.
    """

    wrist_mm: float = 5.0
    bend_rad: float = 0.0
    bend_dir_rad: float = 0.0
    sleeve_mm: float = 0.0
    shaft_material: int = PLASTIC_DARK
    fenestrated: bool = False
    bands_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    marks_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    smears_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    bloody_jaw: bool = False

    # -- geometry in the local frame ----------------------------------------------------------
    def _bend(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotation, pivot): the distal part turns about the wrist joint at (0, 0, wrist_mm)."""
        axis = np.array([-np.sin(self.bend_dir_rad), np.cos(self.bend_dir_rad), 0.0])
        return _rotation(axis, self.bend_rad), np.array([0.0, 0.0, self.wrist_mm])

    def _jaw_blocks(self, sign: float, opening: float) -> list[tuple[np.ndarray, int]]:
        """(8 x 3 corners, material) of one jaw's blocks, straight-tool local frame, turned open."""
        r, length = self.radius_mm, self.jaw_length_mm
        half_w, thick = 0.5 * r, 0.42 * r
        if self.fenestrated:
            rail = 0.17 * r
            spans = [(-half_w, half_w, 0.0, 0.18), (-half_w, -half_w + rail, 0.18, 0.78),
                     (half_w - rail, half_w, 0.18, 0.78), (-half_w, half_w, 0.78, 1.0)]
        else:
            spans = [(-half_w, half_w, 0.0, 0.55), (-half_w, half_w, 0.55, 1.0)]
        turn = _rot_x(sign * 0.5 * opening)
        blocks = []
        for k, (x0, x1, s0, s1) in enumerate(spans):
            corners = []
            for s in (s0, s1):
                taper = 1.0 - 0.55 * s  # jaws narrow and thin towards the tip
                for y in (0.0, sign * thick * (1.0 - 0.45 * s)):
                    corners += [[x0 * taper, y, -s * length], [x1 * taper, y, -s * length]]
            tip = k == len(spans) - 1
            material = BLOOD if (self.bloody_jaw and sign > 0 and tip) else POLISHED
            blocks.append((np.asarray(corners) @ turn.T, material))
        return blocks

    def local_mesh(self, hinge: np.ndarray, opening: float) -> Mesh:
        """The tool in its local frame (see the module docstring) with the hinge at ``hinge``."""
        r, w = self.radius_mm, self.wrist_mm
        shaft_mm = float(np.linalg.norm(self.fulcrum_mm - hinge)) + 60.0 - w  # on past the trocar
        shift = np.array([0.0, 0.0, w])
        parts = [cylinder(r, shaft_mm, self.shaft_material).transformed(np.eye(3), shift)]
        if self.sleeve_mm > 0:
            parts.append(cylinder(1.03 * r, self.sleeve_mm, SLEEVE).transformed(np.eye(3), shift))
        for z0, length in self.bands_mm:
            parts.append(cylinder(1.01 * r, length, PRINT).transformed(np.eye(3), shift + [0.0, 0.0, z0]))
        for z0, angle, length, width in self.marks_mm:
            parts.append(hexahedron(_patch_corners(1.01 * r, w + z0, length, angle, width), PRINT))
        for z0, angle, length, width in self.smears_mm:
            on = 1.03 * r if (self.sleeve_mm > 0 and z0 + length <= self.sleeve_mm) else 1.01 * r
            parts.append(hexahedron(_patch_corners(on + _LIFT_MM, w + z0, length, angle, width), BLOOD))
        # The distal part, built straight (hinge at the origin), then bent about the joint.
        link = SLEEVE if self.sleeve_mm > 0 else POLISHED
        unit, tris = uv_sphere(8, 16)
        distal = [cylinder(0.85 * r, w, link), Mesh.build(unit * 0.85 * r + shift, tris, link, smooth=True),
                  cylinder(0.6 * r, 0.35 * r, POLISHED).transformed(np.eye(3), [0.0, 0.0, -0.15 * r])]
        for sign in (1.0, -1.0):
            distal += [hexahedron(corners, material) for corners, material in self._jaw_blocks(sign, opening)]
        rot, pivot = self._bend()
        distal_mesh = Mesh.concatenate(distal).transformed(rot, pivot - rot @ pivot)
        return Mesh.concatenate(parts + [distal_mesh])

    def mesh_at(self, hinge: np.ndarray, opening: float, roll_rad: float | None = None) -> Mesh:
        """The tool in the world frame, ``hinge`` (3,) where the straight tool's jaw hinge would be."""
        return self.local_mesh(hinge, opening).transformed(self.frame_at(hinge, roll_rad), hinge)

    def jaw_tip_at(self, hinge: np.ndarray, opening: float, roll_rad: float | None = None,
                   along: float = 1.0) -> np.ndarray:
        """(3,) world point between the two jaws, ``along`` x the jaw length from the hinge (1: the
        tips), with the wrist bent."""
        rot, pivot = self._bend()
        z = -along * self.jaw_length_mm * np.cos(0.5 * opening)
        local = rot @ (np.array([0.0, 0.0, z]) - pivot) + pivot
        return self.frame_at(hinge, roll_rad) @ local + hinge

    def contact_points_at(self, hinge: np.ndarray, opening: float, roll_rad: float | None = None) -> np.ndarray:
        """K x 3 points (world, mm) filling the jaws and circling the wrist and the first 30 mm of
        shaft: where the tool can touch the tissue."""
        n_len = int(np.ceil(self.jaw_length_mm / 2.0)) + 1
        rot, pivot = self._bend()
        r, w = self.radius_mm, self.wrist_mm
        phi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = lambda radius, z: np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(12, z)], 1)  # noqa: E731
        distal = [_trilinear(c, (3, 2, n_len)) for sign in (1.0, -1.0) for c, _ in self._jaw_blocks(sign, opening)]
        distal += [ring(0.85 * r, z) for z in np.linspace(0.0, w, 4)]
        distal = (np.concatenate(distal) - pivot) @ rot.T + pivot
        shaft = [ring(1.03 * r, z) for z in np.arange(w, w + 30.0, 1.5)]
        return np.concatenate([distal, *shaft]) @ self.frame_at(hinge, roll_rad).T + hinge


def sample_endowrist(rng: np.random.Generator, target_mm: np.ndarray, scene_depth_mm: float,
                     inserted: bool) -> EndoWrist:
    """An EndoWrist-like tool whose straight hinge settles at ``target_mm`` (placement, motion and
    jaws as :func:`~endostereo.synth.instruments.sample_instrument` draws them)."""
    base = sample_instrument(rng, target_mm, scene_depth_mm, inserted)
    r = float(rng.uniform(2.8, 4.4))  # 5-8 mm robotic shafts
    sleeve = float(rng.uniform(1.0, 3.0) * r) if rng.random() < 0.45 else 0.0
    n_bands = int(rng.integers(0, 4))
    bands = np.stack([sleeve + rng.uniform(2.0, 40.0, n_bands), rng.uniform(0.5, 3.0, n_bands)], 1)
    marks = []
    if rng.random() < 0.7:  # a row of marks, as a line of print reads from afar
        z, angle = sleeve + rng.uniform(3.0, 30.0), rng.uniform(0, 2 * np.pi)
        height = rng.uniform(0.4, 1.2)
        for _ in range(int(rng.integers(3, 14))):
            length = rng.uniform(0.5, 2.5)
            marks.append([z, angle, length, height])
            z += length + rng.uniform(0.3, 1.0)
    smears = []
    if rng.random() < 0.4:
        for _ in range(int(rng.integers(1, 4))):
            smears.append([rng.uniform(0.0, max(sleeve, 6.0)), rng.uniform(0, 2 * np.pi), rng.uniform(1.0, 5.0),
                           rng.uniform(0.3, 0.7) * r])  # flat patches: narrow enough to hug the cylinder
    values = {f.name: getattr(base, f.name) for f in fields(Instrument)}
    values.update(radius_mm=r, jaw_length_mm=float(rng.uniform(7.0, 14.0)))
    return EndoWrist(
        **values, wrist_mm=float(rng.uniform(1.2, 2.0) * r),
        bend_rad=0.0 if rng.random() < 0.25 else float(rng.uniform(0.1, 1.05)),
        bend_dir_rad=float(rng.uniform(0, 2 * np.pi)), sleeve_mm=sleeve,
        shaft_material=int(rng.choice(SHAFT_MATERIALS, p=[0.45, 0.4, 0.15])),
        fenestrated=bool(rng.random() < 0.5), bands_mm=bands.reshape(-1, 2),
        marks_mm=np.asarray(marks, float).reshape(-1, 4), smears_mm=np.asarray(smears, float).reshape(-1, 4),
        bloody_jaw=bool(rng.random() < 0.25),
    )
